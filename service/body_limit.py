"""Limit request bodies while they stream in: size by kind of body, and time to arrive.

Uploads (multipart forms) may be as large as the upload limit; any other body (JSON)
has its own, smaller limit. A declared Content-Length over the limit is answered 413 at
once; a streamed body is counted and stops with PayloadTooLargeError (the problem
handler answers 413). A body still arriving `timeout_seconds` after the request started
stops with BodyTimeoutError (408), so a slow client cannot hold a worker for ever.
"""

from __future__ import annotations

import time

import anyio
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.errors import BodyTimeoutError, PayloadTooLargeError
from service.problems import problem


class BodyLimitMiddleware:
    def __init__(
        self,
        app: ASGIApp,
        max_form_bytes: int,
        max_other_bytes: int,
        timeout_seconds: float,
    ) -> None:
        self.app = app
        self.max_form_bytes = max_form_bytes
        self.max_other_bytes = max_other_bytes
        self.timeout_seconds = timeout_seconds

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope["headers"])
        is_form = headers.get(b"content-type", b"").lower().startswith(b"multipart/form-data")
        limit = self.max_form_bytes if is_form else self.max_other_bytes
        declared = headers.get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > limit:
            response = problem(
                413,
                "payload_too_large",
                f"request body is {int(declared)} bytes, the limit is {limit}",
                instance=scope.get("path"),
            )
            await response(scope, receive, send)
            return
        received = 0
        deadline = time.monotonic() + self.timeout_seconds

        async def limited_receive() -> Message:
            nonlocal received
            with anyio.move_on_after(max(deadline - time.monotonic(), 0)) as scope_timer:
                message = await receive()
            if scope_timer.cancelled_caught:
                raise BodyTimeoutError(
                    f"the request body did not arrive within {self.timeout_seconds:g} s"
                )
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise PayloadTooLargeError(f"request body exceeds the limit of {limit} bytes")
            return message

        await self.app(scope, limited_receive, send)
