"""Two real `immp serve` replicas and their executors on one PostgreSQL database.

Ten merge jobs; replica B starts while A runs one (its start-up recovery must not take
it), then A is killed with SIGKILL mid-job. Every job must end exactly once, succeeded,
with exactly one model: A's job is retaken once its lease runs out, by B.
"""

from __future__ import annotations

import time

import httpx
import pytest
from conftest import POSTGRES_URL, eth_table_bytes, fresh_database, migrated_settings
from sqlalchemy import func, select

from service.auth import create_token
from service.stores.metadata import metadata_store_for_url
from service.stores.orm import ModelRow
from service.stores.records import JobStatus, Role

JOBS = 10
LEASE_SECONDS = 8  # many heartbeats (2 s) long, even on a loaded machine


def owned_by(job: dict, server) -> bool:
    return f":{server.process.pid}:" in (job["owner"] or "")


@pytest.mark.skipif(POSTGRES_URL is None, reason="IMMP_TEST_POSTGRES_URL is unset")
def test_a_replica_killed_mid_job_loses_no_job_and_doubles_none(
    tmp_path, spawn_server, tiny_models, upload_parts
) -> None:
    with fresh_database("postgresql") as database_url:
        assert database_url is not None
        data_dir = tmp_path / "immp"  # both replicas share its blob folder
        settings = migrated_settings(data_dir, database_url)
        store = metadata_store_for_url(settings.db_url)
        token, _ = create_token(store, "replicas", Role.CONTRIBUTOR)  # it registers the pool
        auth = {"Authorization": f"Bearer {token}"}
        env = {
            "IMMP_DATABASE_URL": database_url,
            "IMMP_JOB_LEASE_SECONDS": str(LEASE_SECONDS),
            "IMMP_MAX_ACTIVE_JOBS_PER_TOKEN": str(JOBS),  # one token submits every job
        }

        a = spawn_server(data_dir, env=env)
        ids = []
        for ckpt in (tiny_models.theta0, tiny_models.member("eth"), tiny_models.member("zara1")):
            r = httpx.post(f"{a.url}/checkpoints", headers=auth, **upload_parts(ckpt), timeout=60)
            assert r.status_code == 201, r.text
            ids.append(r.json()["id"])
        r = httpx.post(
            f"{a.url}/datasets",
            headers=auth,
            files={"file": ("hotel.csv", eth_table_bytes(2000))},
            data={"name": "hotel", "fps": "25"},
            timeout=60,
        )
        assert r.status_code == 201, r.text
        body = {
            "architecture": "gametheoretic",
            "target_dataset_id": r.json()["id"],
            "checkpoint_ids": ids[1:],
            # Long enough (~12 s here) that A alone cannot drain the queue while B starts,
            # even where B's torch import is slow, and that A's job outlives the kill.
            "epochs": 20,
            "finetune_epochs": 0,  # the default budget fine-tunes; the merge alone suffices
        }
        job_ids = []
        for _ in range(JOBS):
            r = httpx.post(f"{a.url}/merge-jobs", headers=auth, json=body, timeout=60)
            assert r.status_code == 202, r.text
            job_ids.append(r.json()["id"])

        def rows() -> list[dict]:
            return [store.get_job(job_id).model_dump(mode="json") for job_id in job_ids]

        def wait(condition, timeout: float = 300) -> list[dict]:
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                jobs = rows()
                if condition(jobs):
                    return jobs
                time.sleep(0.2)
            raise AssertionError(f"never reached: {[(j['status'], j['owner']) for j in jobs]}")

        # A runs a job; B starts beside it and its start-up recovery leaves that job alone.
        (live,) = (
            j
            for j in wait(lambda jobs: any(j["status"] == "running" for j in jobs))
            if j["status"] == "running"
        )
        b = spawn_server(data_dir, env=env, wait=False)
        b.wait_ready(timeout=240)  # it imports torch beside a running merge on a busy machine
        after = store.get_job(live["id"])
        assert after.attempts == 1 and (
            after.owner == live["owner"] or after.status is JobStatus.SUCCEEDED
        )

        # Both executors busy, A's job under way: kill A.
        jobs = wait(
            lambda jobs: (
                any(owned_by(j, a) and j["progress"] > 0 for j in jobs)
                and any(owned_by(j, b) for j in jobs)
            )
        )
        (killed,) = (j["id"] for j in jobs if owned_by(j, a))
        a.kill()

        # Generous: ten spawned workers one after another on a busy 2-core machine.
        jobs = wait(
            lambda jobs: all(j["status"] not in ("queued", "running") for j in jobs), timeout=900
        )
        assert [j["status"] for j in jobs] == ["succeeded"] * JOBS, [j["error"] for j in jobs]
        with store.engine.connect() as conn:  # type: ignore[attr-defined]
            per_job = dict(
                conn.execute(select(ModelRow.job_id, func.count()).group_by(ModelRow.job_id)).all()
            )
        assert per_job == {job_id: 1 for job_id in job_ids}
        assert all(j["model_id"] is not None and j["error"] is None for j in jobs)
        retaken = store.get_job(killed)
        assert retaken.attempts == 2 and "lease ran out" in retaken.log
        assert all(j["attempts"] == 1 for j in jobs if j["id"] != killed)
        b.stop()
