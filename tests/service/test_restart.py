"""Crashes: SIGKILL the server during a merge job and during an upload, then restart it.

After each restart: no blob without its row, no row without its blob, and the job is
re-run (first crash) or failed with the reason (second crash of the same job) once its
lease has run out.
"""

from __future__ import annotations

import contextlib
import sqlite3
import threading
import time
from pathlib import Path

import httpx
from conftest import migrated_settings

from immp_core.data.domains import data_root
from service.auth import create_token
from service.demo import THOR_FPS, thor_table
from service.stores.metadata import metadata_store_for_url
from service.stores.records import Role

THOR3 = data_root() / "thor" / "thor3" / "exp-3-run-2.csv"
# A short lease, so the restarted server retakes the dead one's job soon; no sweep grace,
# so the crash's leftovers are swept at the restart (one server owns this data dir).
CRASH_ENV = {"IMMP_JOB_LEASE_SECONDS": "3", "IMMP_BLOB_SWEEP_GRACE_SECONDS": "0"}


def blob_consistency(data_dir: Path) -> tuple[set[str], set[str]]:
    """(blob files no row references, referenced keys with no blob file)."""
    with sqlite3.connect(data_dir / "immp.db") as conn:
        referenced = {k for (k,) in conn.execute("SELECT blob_key FROM checkpoints")}
        referenced |= {k for (k,) in conn.execute("SELECT sha256 FROM datasets")}
    conn.close()
    blob_root = data_dir / "blobs"
    files = {p.name for p in blob_root.rglob("*") if p.is_file()} if blob_root.exists() else set()
    return files - referenced, referenced - files


def job(http: httpx.Client, url: str, job_id: str, auth: dict) -> dict:
    return http.get(f"{url}/merge-jobs/{job_id}", headers=auth).json()


def wait_job(http, url, job_id, auth, done, timeout=300) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        state = job(http, url, job_id, auth)
        if done(state):
            return state
        time.sleep(0.2)
    raise AssertionError(f"job stuck: {state}")


def test_kill_during_job_and_upload(tmp_path, spawn_server, tiny_models, upload_parts) -> None:
    data_dir = tmp_path / "immp"
    settings = migrated_settings(data_dir)
    token, _ = create_token(metadata_store_for_url(settings.db_url), "restart", Role.CONTRIBUTOR)
    auth = {"Authorization": f"Bearer {token}"}
    http = httpx.Client(timeout=60)

    server = spawn_server(data_dir, env=CRASH_ENV)
    ids = []
    members = [tiny_models.member(d) for d in ("eth", "hotel")]
    for ckpt in (tiny_models.theta0, *members):
        r = http.post(f"{server.url}/checkpoints", headers=auth, **upload_parts(ckpt))
        assert r.status_code == 201, r.text
        ids.append(r.json()["id"])
    r = http.post(
        f"{server.url}/datasets",
        headers=auth,
        files={"file": ("thor1.csv", thor_table())},
        data={"name": "thor1", "fps": str(THOR_FPS)},
    )
    dataset_id = r.json()["id"]
    body = {
        "architecture": "gametheoretic",
        "target_dataset_id": dataset_id,
        "checkpoint_ids": ids[1:],
        "epochs": 500,
    }
    job_id = http.post(f"{server.url}/merge-jobs", headers=auth, json=body).json()["id"]

    # Crash 1, mid-merge: the job is re-queued and runs again (attempt 2).
    wait_job(
        http, server.url, job_id, auth, lambda j: j["status"] == "running" and j["progress"] > 0
    )
    server.kill()
    time.sleep(1.0)  # the orphaned worker notices its parent is gone and exits
    server = spawn_server(data_dir, env=CRASH_ENV)
    state = wait_job(
        http, server.url, job_id, auth, lambda j: j["attempts"] == 2 and j["progress"] > 0
    )
    assert state["status"] == "running"
    assert any("re-queued for attempt 2" in line for line in state["log_tail"])
    assert blob_consistency(data_dir) == (set(), set())

    # Crash 2, mid-upload (the body is still streaming) and during the job's 2nd attempt.
    uploading = threading.Event()

    request = httpx.Request(
        "POST",
        f"{server.url}/datasets",
        headers=auth,
        files={"file": ("thor3.csv", thor_table(THOR3))},
        data={"name": "thor3", "fps": str(THOR_FPS)},
    )
    encoded = request.read()

    def slow_body():
        for start in range(0, len(encoded), 4096):
            yield encoded[start : start + 4096]
            uploading.set()
            time.sleep(0.1)

    def upload() -> None:
        # The server dies under it, as intended.
        with contextlib.suppress(httpx.HTTPError):
            httpx.post(
                request.url,
                headers={**auth, "Content-Type": request.headers["Content-Type"]},
                content=slow_body(),
                timeout=30,
            )

    uploader = threading.Thread(target=upload)
    uploader.start()
    assert uploading.wait(10)
    time.sleep(0.3)
    server.kill()
    uploader.join(timeout=30)
    time.sleep(1.0)
    server = spawn_server(data_dir, env=CRASH_ENV)
    # Two attempts died with their server: the job is failed, with the reason.
    state = wait_job(http, server.url, job_id, auth, lambda j: j["status"] != "running")
    assert state["status"] == "failed"
    assert state["error"].startswith("worker_died:") and "attempt 2 of 2" in state["error"]
    assert state["model_id"] is None
    assert blob_consistency(data_dir) == (set(), set())
    # The service still works after both crashes.
    r = http.get(f"{server.url}/datasets/{dataset_id}", headers=auth)
    assert r.status_code == 200
