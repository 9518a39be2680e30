"""Bearer tokens: 401 (with WWW-Authenticate) without a live token, 403 for the wrong role."""

from __future__ import annotations

import hashlib
import sqlite3
import subprocess
import sys

from service import schema
from service.settings import Settings
from service.stores.sql import create_sql_engine

PROBLEM = "application/problem+json"


def test_missing_and_unknown_tokens_are_401_with_a_bearer_challenge(service_env) -> None:
    for headers, code in (
        ({}, "missing_token"),
        ({"Authorization": "Basic dXNlcjpwYXNz"}, "missing_token"),
        ({"Authorization": "Bearer immp_not-a-real-token"}, "invalid_token"),
    ):
        r = service_env.http.get("/datasets/ds_x", headers=headers)
        assert r.status_code == 401, headers
        assert r.headers["content-type"] == PROBLEM
        assert r.headers["www-authenticate"].startswith("Bearer")
        assert r.json()["code"] == code


def test_user_token_is_403_on_admin_routes_and_admin_token_passes(service_env) -> None:
    user = service_env.http.get("/admin/pool", headers=service_env.auth())
    assert user.status_code == 403 and user.json()["code"] == "forbidden"
    assert "www-authenticate" not in user.headers
    admin = service_env.http.get("/admin/pool", headers=service_env.admin)
    assert admin.status_code == 200 and admin.json() == {"items": [], "next_cursor": None}


def test_revoked_token_is_refused(service_env) -> None:
    store = service_env.app.state.metadata_store
    token = store.find_token(hashlib.sha256(service_env.user_token.encode()).hexdigest())
    assert service_env.http.get("/datasets/ds_x", headers=service_env.auth()).status_code == 404
    store.revoke_token(token.id)
    r = service_env.http.get("/datasets/ds_x", headers=service_env.auth())
    assert r.status_code == 401 and r.json()["code"] == "invalid_token"


def test_token_create_prints_only_the_token_and_stores_only_its_hash(tmp_path) -> None:
    data_dir = tmp_path / "immp"
    schema.upgrade(create_sql_engine(Settings(state_dir=data_dir).db_url))
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "immp_core.cli",
            "token",
            "create",
            "--admin",
            "--data-dir",
            str(data_dir),
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    lines = out.stdout.splitlines()
    assert len(lines) == 1 and lines[0].startswith("immp_") and len(lines[0]) > 40
    with sqlite3.connect(data_dir / "immp.db") as conn:
        rows = conn.execute("SELECT role, secret_sha256 FROM tokens").fetchall()
    conn.close()
    assert rows == [("admin", hashlib.sha256(lines[0].encode()).hexdigest())]
    assert lines[0] not in (data_dir / "immp.db").read_bytes().decode("latin-1")
