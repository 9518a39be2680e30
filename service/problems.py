"""RFC 9457 problem details: every error the service answers, in one shape, by one handler."""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from immp_core.errors import ImmpError
from service.errors import status_for

PROBLEM_MEDIA_TYPE = "application/problem+json"
log = logging.getLogger("immp.service")

TITLES: dict[int, str] = {
    400: "Bad request",
    401: "Authentication required",
    403: "Not allowed",
    404: "Not found",
    405: "Method not allowed",
    408: "Request timeout",
    409: "Conflict",
    413: "Upload too large",
    415: "Unsupported file type",
    422: "Invalid input",
    429: "Too many requests",
    500: "Internal server error",
    503: "Service unavailable",
}
# Codes for errors that Starlette or FastAPI raise as plain HTTP exceptions.
HTTP_STATUS_CODES: dict[int, str] = {
    400: "malformed_body",
    404: "route_not_found",
    405: "method_not_allowed",
    413: "payload_too_large",
}


def problem(
    status: int,
    code: str,
    detail: str,
    *,
    instance: str | None = None,
    headers: dict[str, str] | None = None,
    **extra: Any,
) -> JSONResponse:
    body: dict[str, Any] = {
        "type": f"urn:immp:error:{code}",
        "title": TITLES.get(status, "Error"),
        "status": status,
        "detail": detail,
        "code": code,
    }
    if instance is not None:
        body["instance"] = instance
    body.update(extra)
    if status == 401:
        headers = {**(headers or {}), "WWW-Authenticate": 'Bearer realm="immp"'}
    return JSONResponse(body, status_code=status, headers=headers, media_type=PROBLEM_MEDIA_TYPE)


def domain_problem(exc: ImmpError, instance: str) -> JSONResponse:
    """The problem response of a domain error raised while answering `instance`."""
    # Errors about one field of the request (or of an uploaded file) name it.
    field = getattr(exc, "field", None)
    extra = {} if field is None else {"field": field}
    return problem(status_for(exc.code), exc.code, exc.message, instance=instance, **extra)


def unexpected_problem(method: str, path: str, exc: Exception) -> JSONResponse:
    """A bare 500 for an error nobody expected; the error itself goes to the log only."""
    log.error("unhandled error on %s %s", method, path, exc_info=exc)
    return problem(
        500,
        "internal_error",
        "the server failed to answer this request; the error has been logged",
        instance=path,
    )


def _on_domain_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, ImmpError)
    return domain_problem(exc, request.url.path)


def _on_validation_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    # Only where and what: echoing `input` back could reflect uploaded bytes or secrets.
    errors = [
        {"loc": [str(part) for part in error.get("loc", ())], "msg": str(error.get("msg", ""))}
        for error in exc.errors()
    ]
    summary = "; ".join(f"{'.'.join(e['loc'])}: {e['msg']}" for e in errors[:5])
    # A single field at fault is named, as a domain error names it (`epochs`, `limit`).
    extra: dict[str, Any] = {}
    if len(errors) == 1 and len(errors[0]["loc"]) > 1:
        extra["field"] = ".".join(errors[0]["loc"][1:])
    return problem(
        422,
        "validation_error",
        summary or "invalid request",
        instance=request.url.path,
        errors=errors,
        **extra,
    )


def _on_http_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    # FastAPI wraps errors raised while reading a body; the cause may be one of ours.
    if isinstance(exc.__cause__, ImmpError):
        return _on_domain_error(request, exc.__cause__)
    code = HTTP_STATUS_CODES.get(exc.status_code, "http_error")
    detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
    headers = dict(exc.headers or {})
    headers.pop("WWW-Authenticate", None)
    return problem(exc.status_code, code, detail, instance=request.url.path, headers=headers)


def _on_unexpected(request: Request, exc: Exception) -> JSONResponse:
    return unexpected_problem(request.method, request.url.path, exc)


def install_problem_handlers(app: FastAPI) -> None:
    """Route every failure, expected or not, through problem+json responses."""
    app.add_exception_handler(ImmpError, _on_domain_error)
    app.add_exception_handler(RequestValidationError, _on_validation_error)
    app.add_exception_handler(StarletteHTTPException, _on_http_error)
    app.add_exception_handler(Exception, _on_unexpected)
