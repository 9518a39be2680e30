"""The HTTP stack alone: an ASGI app that reads each request's body and answers it with
one fixed JSON body, for `bench_plan.py`'s ceiling row.

Served by the same uvicorn, parser and event loop as `immp serve`, with the access log
on as there, it costs what the stack costs per request and nothing more: no routing,
no token check, no validation, no forward. Its answer is a real `/plan` answer read
from the file named by IMMP_FIXED_ANSWER, so the bytes on the wire match.
"""

from __future__ import annotations

import os
from pathlib import Path

from starlette.types import Receive, Scope, Send

ANSWER = Path(os.environ["IMMP_FIXED_ANSWER"]).read_bytes()
HEADERS = [
    (b"content-type", b"application/json"),
    (b"content-length", str(len(ANSWER)).encode()),
]


async def app(scope: Scope, receive: Receive, send: Send) -> None:
    if scope["type"] != "http":  # lifespan: nothing to start or stop
        return
    more = True
    while more:
        message = await receive()
        if message["type"] != "http.request":
            return
        more = message.get("more_body", False)
    await send({"type": "http.response.start", "status": 200, "headers": HEADERS})
    await send({"type": "http.response.body", "body": ANSWER})
