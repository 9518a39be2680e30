"""Check the bearer token of a request that carries a body before any of it is read.

Every route that takes a body needs a token, so a request without a live one is
answered 401 from its headers alone: an unauthenticated client cannot make the server
receive, buffer or parse megabytes. The token found is handed on in the ASGI scope's
state, so the route's own dependency does not look it up a second time. A token found
recently (auth.KnownTokens) is checked on the event loop without a query.
"""

from __future__ import annotations

from anyio import to_thread
from starlette.types import ASGIApp, Receive, Scope, Send

from service.auth import KnownTokens, authenticate, is_known
from service.errors import AuthError
from service.problems import problem
from service.stores.metadata import MetadataStore

# Methods whose requests carry no body; their routes check the token as a dependency.
BODILESS_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
TOKEN_STATE_KEY = "token"


def bearer_secret(scope: Scope) -> str | None:
    """The secret of an `Authorization: Bearer ...` header, if any."""
    for name, value in scope["headers"]:
        if name == b"authorization":
            scheme, _, secret = value.decode("latin-1").partition(" ")
            return secret.strip() if scheme.lower() == "bearer" else None
    return None


class AuthGateMiddleware:
    def __init__(self, app: ASGIApp, store: MetadataStore, known: KnownTokens) -> None:
        self.app = app
        self.store = store
        self.known = known

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] in BODILESS_METHODS:
            await self.app(scope, receive, send)
            return
        secret = bearer_secret(scope)
        try:
            if is_known(self.known, secret):
                token = authenticate(self.store, secret, self.known)
            else:
                # The lookup is a database query: off the event loop, like the routes' own.
                token = await to_thread.run_sync(authenticate, self.store, secret, self.known)
        except AuthError as error:
            response = problem(401, error.code, error.message, instance=scope.get("path"))
            await response(scope, receive, send)
            return
        scope.setdefault("state", {})[TOKEN_STATE_KEY] = token
        await self.app(scope, receive, send)
