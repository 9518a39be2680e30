"""Refuse request bodies over the upload limit before they are read, as problem+json."""

from __future__ import annotations

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.errors import PayloadTooLargeError
from service.problems import problem


class BodyLimitMiddleware:
    """A declared Content-Length over the limit is answered 413 at once; a streamed body is
    counted and stops with PayloadTooLargeError (the problem handler answers 413)."""

    def __init__(self, app: ASGIApp, max_body_bytes: int) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope["headers"]).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_body_bytes:
            response = problem(
                413,
                "payload_too_large",
                f"request body is {int(declared)} bytes, the limit is {self.max_body_bytes}",
                instance=scope.get("path"),
            )
            await response(scope, receive, send)
            return
        received = 0

        async def counting_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_body_bytes:
                    raise PayloadTooLargeError(
                        f"request body exceeds the limit of {self.max_body_bytes} bytes"
                    )
            return message

        await self.app(scope, counting_receive, send)
