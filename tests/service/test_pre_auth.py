"""Nothing unauthenticated costs more than reading headers; bodies are limited as they stream.

Raw sockets send the request headers and hold the body back: the server must answer from
the headers alone (401 for a missing or unknown token, 413 for a declared size over the
limit) instead of waiting for a body it would then buffer and parse. A body that stalls
is answered 408 once the body timeout has passed. Storage never changes.
"""

from __future__ import annotations

import json
import socket
from typing import Any
from urllib.parse import urlsplit

import pytest

WAIT_SECONDS = 20  # far above any answer from headers; the old server waited for ever
BODY_ROUTES = [
    ("POST", "/plan", "application/json"),
    ("POST", "/merge-jobs", "application/json"),
    ("POST", "/merge-jobs/job_x/cancel", "application/json"),
    ("POST", "/datasets", "multipart/form-data; boundary=x"),
    ("POST", "/checkpoints", "multipart/form-data; boundary=x"),
    ("DELETE", "/admin/checkpoints/ck_x", "application/json"),
]


def raw_request(
    url: str, method: str, path: str, headers: dict[str, str], body: bytes = b""
) -> tuple[int, dict[str, Any]]:
    """Send the head (and `body`, maybe less than declared); the status and JSON answer."""
    address = urlsplit(url)
    head = f"{method} {path} HTTP/1.1\r\nHost: {address.hostname}\r\n"
    head += "".join(f"{name}: {value}\r\n" for name, value in headers.items()) + "\r\n"
    with socket.create_connection((address.hostname, address.port), timeout=WAIT_SECONDS) as sock:
        sock.sendall(head.encode() + body)
        answer = b""
        while b"\r\n\r\n" not in answer or not answer.rstrip().endswith(b"}"):
            chunk = sock.recv(65536)
            if not chunk:
                break
            answer += chunk
    status = int(answer.split(b" ", 2)[1])
    return status, json.loads(answer.split(b"\r\n\r\n", 1)[1])


@pytest.mark.parametrize(("method", "path", "content_type"), BODY_ROUTES)
@pytest.mark.parametrize(
    ("authorization", "code"),
    [
        (None, "missing_token"),
        ("Bearer immp_forged", "invalid_token"),
        ("Basic eDp5", "missing_token"),
    ],
)
def test_a_body_without_a_live_token_is_refused_from_the_headers(
    module_service_env, method, path, content_type, authorization, code
) -> None:
    env = module_service_env
    before = env.snapshot()
    headers = {"Content-Type": content_type, "Content-Length": str(4 * 1024 * 1024)}
    if authorization is not None:
        headers["Authorization"] = authorization
    status, body = raw_request(env.url, method, path, headers)
    assert (status, body["code"]) == (401, code)
    assert env.snapshot() == before


@pytest.mark.parametrize(
    ("path", "content_type", "size_over"),
    [
        ("/plan", "application/json", "max_json_body_bytes"),
        ("/datasets", "multipart/form-data; boundary=x", "max_upload_bytes"),
    ],
)
def test_a_declared_size_over_the_limit_is_refused_from_the_headers(
    module_service_env, path, content_type, size_over
) -> None:
    env = module_service_env
    before = env.snapshot()
    declared = getattr(env.settings, size_over) + 2 * 1024 * 1024
    headers = {
        "Content-Type": content_type,
        "Content-Length": str(declared),
        "Authorization": f"Bearer {env.user_token}",
    }
    status, body = raw_request(env.url, "POST", path, headers)
    assert (status, body["code"]) == (413, "payload_too_large")
    assert env.snapshot() == before


def test_a_stalled_body_times_out(service_with) -> None:
    with service_with(body_timeout_seconds=1.0) as env:
        before = env.snapshot()
        headers = {
            "Content-Type": "application/json",
            "Content-Length": "1000",
            "Authorization": f"Bearer {env.user_token}",
        }
        status, body = raw_request(env.url, "POST", "/plan", headers, b'{"model_id": ')
        assert (status, body["code"]) == (408, "body_timeout")
        assert env.snapshot() == before


def test_a_token_checked_at_the_gate_still_reaches_the_route(module_service_env) -> None:
    env = module_service_env
    r = env.http.post("/plan", headers=env.auth(), json={"model_id": "mdl_nope", "scenes": []})
    assert (r.status_code, r.json()["code"]) == (422, "validation_error")
