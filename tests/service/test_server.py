"""The server process: refuses an old schema, sweeps old crash leftovers at startup, runs
as several worker processes, health, metrics, OpenAPI, and a problem+json 500 without
internals for an unexpected error."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from fastapi import APIRouter
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings
from service.stores.blobs import sha256_hex


def test_serve_refuses_an_empty_schema_and_names_the_command(tmp_path: Path) -> None:
    data_dir = tmp_path / "immp"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "immp_core.cli",
            "serve",
            "--port",
            "9",
            "--data-dir",
            str(data_dir),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2
    assert "schema_out_of_date" in result.stderr
    assert f"immp db upgrade --state-dir {data_dir.absolute()}" in result.stderr


def test_app_startup_refuses_an_empty_schema(tmp_path: Path) -> None:
    app = create_app(Settings(state_dir=tmp_path / "immp"))
    with pytest.raises(Exception, match="immp db upgrade"), TestClient(app):
        pass


def contributor_token(state_dir: Path) -> str:
    """A contributor token made as an operator makes one: `immp token create`."""
    command = [sys.executable, "-m", "immp_core.cli", "token", "create", "--role", "contributor"]
    command += ["--data-dir", str(state_dir)]
    return subprocess.run(command, capture_output=True, text=True, check=True).stdout.strip()


def test_restart_sweeps_orphan_blobs_and_temp_files_but_keeps_registered_ones(
    migrated, spawn_server, tiny_models, upload_parts
) -> None:
    settings = migrated
    token = contributor_token(settings.state_dir)
    server = spawn_server(settings.state_dir)
    r = httpx.post(
        f"{server.url}/checkpoints",
        headers={"Authorization": f"Bearer {token}"},
        **upload_parts(tiny_models.theta0),
        timeout=60,
    )
    assert r.status_code == 201, r.text
    kept = r.json()["sha256"]
    server.kill()  # a crash: what an upload in flight would leave behind is faked below

    blobs = settings.state_dir / "blobs"
    orphan = b"bytes whose row was never written"
    orphan_path = blobs / sha256_hex(orphan)[:2] / sha256_hex(orphan)
    orphan_path.parent.mkdir(parents=True, exist_ok=True)
    orphan_path.write_bytes(orphan)
    temp_path = blobs / kept[:2] / ".tmp-0123456789abcdef"
    temp_path.write_bytes(b"half a checkpoint")
    # Left by the crash two hours ago (past the grace period of the default settings).
    two_hours_ago = time.time() - 7200
    for path in (orphan_path, temp_path):
        os.utime(path, (two_hours_ago, two_hours_ago))
    # Written a moment ago by another replica whose row is not in yet: it must survive.
    in_flight = b"another replica's upload between blob and row"
    in_flight_path = blobs / sha256_hex(in_flight)[:2] / sha256_hex(in_flight)
    in_flight_path.parent.mkdir(parents=True, exist_ok=True)
    in_flight_path.write_bytes(in_flight)

    server = spawn_server(settings.state_dir)
    assert not orphan_path.exists() and not temp_path.exists()
    assert in_flight_path.is_file()
    assert (blobs / kept[:2] / kept).is_file()
    download = httpx.get(
        f"{server.url}/checkpoints/{r.json()['id']}/file",
        headers={"Authorization": f"Bearer {token}"},
    )
    assert sha256_hex(download.content) == kept
    assert "orphan blob" in server.log()


def test_workers_are_replicas_of_the_state_dir_given(
    migrated, spawn_server, tiny_models, upload_parts
) -> None:
    settings = migrated
    token = contributor_token(settings.state_dir)
    server = spawn_server(settings.state_dir, workers=2)
    children = [
        child
        for task in Path(f"/proc/{server.process.pid}/task").iterdir()
        for child in (task / "children").read_text().split()
    ]
    # uvicorn's supervisor spawns the workers (multiprocessing's resource tracker is another
    # child).
    workers = [c for c in children if b"spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes()]
    assert len(workers) == 2
    headers = {"Authorization": f"Bearer {token}"}
    r = httpx.post(
        f"{server.url}/checkpoints", headers=headers, **upload_parts(tiny_models.theta0), timeout=60
    )
    assert r.status_code == 201, r.text
    # A fresh connection each time, so both workers answer some of them; every one of them
    # reads the same database.
    for _ in range(12):
        listed = httpx.get(f"{server.url}/checkpoints", headers=headers, timeout=30)
        assert listed.status_code == 200
        assert [item["id"] for item in listed.json()["items"]] == [r.json()["id"]]


def test_health_metrics_and_openapi(service_env) -> None:
    http = service_env.http
    assert http.get("/livez").json() == {"status": "ok", "checks": {}}
    ready = http.get("/readyz").json()
    assert ready == {"status": "ready", "checks": {"database": "ok", "schema": "ok", "blobs": "ok"}}
    http.get("/datasets/ds_none", headers=service_env.auth())
    text = http.get("/metrics").text
    assert (
        'immp_http_requests_total{method="GET",route="/datasets/{dataset_id}",status="404"} 1.0'
        in text
    )
    assert 'immp_http_request_duration_seconds_count{method="GET",route="/readyz"} 1.0' in text
    spec = http.get("/openapi.json").json()
    for path in (
        "/checkpoints",
        "/checkpoints/{checkpoint_id}/file",
        "/datasets",
        "/admin/pool",
        "/admin/checkpoints/{checkpoint_id}",
    ):
        assert path in spec["paths"], path
    assert http.get("/docs").status_code == 200


def test_readyz_is_503_when_the_blob_dir_cannot_be_written(service_env) -> None:
    blobs = Path(service_env.settings.blobs_url.removeprefix("file://"))
    blobs.mkdir(parents=True, exist_ok=True)
    blobs.rename(blobs.with_name("moved"))
    blobs.write_bytes(b"a file where the blob folder should be")
    try:
        r = service_env.http.get("/readyz")
        assert r.status_code == 503 and r.json()["code"] == "not_ready"
        assert "blob store not writable" in r.json()["detail"]
    finally:
        blobs.unlink()
        blobs.with_name("moved").rename(blobs)


def test_unexpected_error_is_a_bare_problem_500(migrated) -> None:
    app = create_app(migrated)
    router = APIRouter()

    @router.get("/boom")
    def boom() -> None:
        raise RuntimeError("secret internal detail /etc/shadow")

    app.include_router(router)
    with TestClient(app, raise_server_exceptions=False) as client:
        r = client.get("/boom")
    assert r.status_code == 500
    assert r.headers["content-type"] == "application/problem+json"
    assert r.json()["code"] == "internal_error"
    assert "secret" not in r.text and "Traceback" not in r.text
