"""`POST /plan` answered in front of the framework's layers, for a well-formed request.

A robot plans several times a second, so the hot path skips what a well-formed request
does not need: Starlette's exception layers, routing, FastAPI's request object and
dependency solving. A request qualifies when its token was already checked (auth_gate.py)
and it says it is JSON; its body is parsed and validated in one pass of pydantic-core.
Anything else, and a body that fails validation (a 422 with its field path) or could not
be read (too large, too slow), goes to the declared route, the body replayed, so those
refusals are word for word the declared route's. A request that fails while it is
answered (an unknown model, a scene that cannot be planned) gets the problem response the
app's handlers give (service/problems.py), once.
"""

from __future__ import annotations

from fastapi.routing import APIRoute
from pydantic import ValidationError
from starlette.datastructures import Headers
from starlette.responses import Response
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from immp_core.errors import ImmpError
from service.auth_gate import TOKEN_STATE_KEY
from service.planning import PlanService
from service.problems import domain_problem, unexpected_problem
from service.routes.plan import PLAN_PATH, PlanIn, answer, router
from service.stores.records import TokenRecord


def _replay(body: bytes) -> Receive:
    """A receive channel that hands `body` over once, as one message."""
    sent = False

    async def receive() -> Message:
        nonlocal sent
        if sent:
            return {"type": "http.disconnect"}
        sent = True
        return {"type": "http.request", "body": body, "more_body": False}

    return receive


def _raising(error: Exception) -> Receive:
    """A receive channel that fails as the real one did (the declared route reports it)."""

    async def receive() -> Message:
        raise error

    return receive


class PlanFastPath:
    def __init__(self, app: ASGIApp, service: PlanService) -> None:
        self.app = app
        self.service = service
        # The declared route, set in the scope as routing would set it (the metrics' label).
        self.route = next(
            route
            for route in router.routes
            if isinstance(route, APIRoute) and route.path == PLAN_PATH
        )

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        token = scope.get("state", {}).get(TOKEN_STATE_KEY)
        if not (
            scope["type"] == "http"
            and scope["method"] == "POST"
            and scope["path"] == PLAN_PATH
            and isinstance(token, TokenRecord)
            and Headers(scope=scope).get("content-type", "").startswith("application/json")
        ):
            await self.app(scope, receive, send)
            return
        scope["route"] = self.route
        chunks = []
        more = True
        while more:
            try:
                message = await receive()
            except Exception as error:  # too large, too slow: the declared route's problem
                await self.app(scope, _raising(error), send)
                return
            if message["type"] != "http.request":  # the client went away
                return
            chunks.append(message.get("body", b""))
            more = message.get("more_body", False)
        body = b"".join(chunks)
        try:
            parsed = PlanIn.model_validate_json(body)
        except ValidationError:  # the declared route names the field
            await self.app(scope, _replay(body), send)
            return
        try:
            out = await answer(parsed, self.service)
        except ImmpError as error:
            await domain_problem(error, PLAN_PATH)(scope, receive, send)
            return
        except Exception as error:
            await unexpected_problem("POST", PLAN_PATH, error)(scope, receive, send)
            return
        await Response(out.model_dump_json(), media_type="application/json")(scope, receive, send)
