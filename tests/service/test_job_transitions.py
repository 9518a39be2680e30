"""Job state changes are conditional writes: of two racing callers exactly one wins.

Run on SQLite and on PostgreSQL, with real threads racing on real connections.
"""

from __future__ import annotations

import threading
from datetime import timedelta
from typing import Any

import pytest
from conftest import BACKENDS
from sqlalchemy import func, select

from service.errors import ConflictError
from service.jobs.recovery import recover_expired
from service.jobs.reporter import now
from service.stores.metadata import metadata_store_for_url
from service.stores.orm import ModelRow
from service.stores.records import JobResult, JobStatus, NewCheckpoint

# Every test here runs on SQLite and on PostgreSQL.
pytestmark = pytest.mark.parametrize("backend", BACKENDS, indirect=True)

LEASE = timedelta(minutes=5)
RACES = 20


def result(tag: str) -> JobResult:
    sha = f"{tag:0>64}"[-64:]
    checkpoint = NewCheckpoint(
        sha256=sha,
        architecture="gametheoretic",
        component="planner",
        domain="thor",
        selection="merged",
        epoch=None,
        metrics={"ade": 1.0},
        theta0_sha256="0" * 64,
        size=10,
        blob_key=sha,
    )
    return JobResult(
        checkpoint=checkpoint,
        lineage={"members": []},
        weights=None,
        model_metrics={"merged": {"ade": 1.0}},
        job_metrics={"target_test": {}},
    )


def models_of(store: Any, job_id: str) -> int:
    with store.engine.connect() as conn:
        return int(conn.scalar(select(func.count()).where(ModelRow.job_id == job_id)))


def test_a_queued_job_is_claimed_by_one_owner_only(migrated) -> None:
    store = metadata_store_for_url(migrated.db_url)
    jobs = [store.add_job({"n": i}) for i in range(8)]
    claims: dict[str, list[str]] = {}
    barrier = threading.Barrier(3)

    def claim(owner: str) -> None:
        barrier.wait()
        claims[owner] = [job.id for job in store.claim_jobs(owner, 2, LEASE)]

    threads = [threading.Thread(target=claim, args=(f"replica-{i}",)) for i in range(3)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    # Never more than asked for, never one job twice.
    assert all(len(ids) <= 2 for ids in claims.values())
    claims["late"] = [job.id for job in store.claim_jobs("late", 8, LEASE)]
    claimed = [job_id for ids in claims.values() for job_id in ids]
    assert sorted(claimed) == sorted(job.id for job in jobs)
    for owner, ids in claims.items():
        for job_id in ids:
            job = store.get_job(job_id)
            assert (job.status, job.owner, job.attempts) == (JobStatus.RUNNING, owner, 1)
            assert job.lease_expires_at is not None and job.lease_expires_at > now()
    assert store.claim_jobs("later", 8, LEASE) == []


def test_only_the_owner_writes_and_a_live_lease_is_not_retaken(migrated) -> None:
    store = metadata_store_for_url(migrated.db_url)
    job_id = store.add_job({}).id
    assert [job.id for job in store.claim_jobs("a", 1, LEASE)] == [job_id]
    assert store.renew_job(job_id, "a", LEASE, progress=0.5)
    assert not store.renew_job(job_id, "b", LEASE, progress=0.9)
    assert store.end_job(job_id, "b", JobStatus.FAILED, error="not mine") is None
    # The lease is live: recovery (from any replica, at start-up or later) leaves it alone.
    assert recover_expired(store) == []
    job = store.get_job(job_id)
    assert (job.status, job.owner, job.progress, job.attempts) == (JobStatus.RUNNING, "a", 0.5, 1)

    # The owner died: its lease runs out, one recovery re-queues it, a second finds nothing.
    assert store.renew_job(job_id, "a", timedelta(seconds=-1))
    (retaken,) = recover_expired(store)
    assert (retaken.status, retaken.owner, retaken.lease_expires_at) == (
        JobStatus.QUEUED,
        None,
        None,
    )
    assert "re-queued for attempt 2" in retaken.log
    assert recover_expired(store) == []
    # The dead owner's late writes no longer land; the next claim is attempt 2.
    assert not store.renew_job(job_id, "a", LEASE, progress=1.0)
    (again,) = store.claim_jobs("b", 1, LEASE)
    assert (again.id, again.owner, again.attempts) == (job_id, "b", 2)


def test_recovery_of_one_dead_job_by_many_replicas_happens_once(migrated) -> None:
    store = metadata_store_for_url(migrated.db_url)
    job_ids = [store.add_job({}).id for _ in range(4)]
    store.claim_jobs("dead", 4, timedelta(seconds=-1))
    retaken: list[str] = []
    barrier = threading.Barrier(4)

    def recover() -> None:
        barrier.wait()
        retaken.extend(job.id for job in recover_expired(store))

    threads = [threading.Thread(target=recover) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert sorted(retaken) == sorted(job_ids)
    assert all(store.get_job(job_id).log.count("re-queued") == 1 for job_id in job_ids)


def finish_and_cancel_at_once(store: Any, job_id: str, tag: str) -> dict[str, Any]:
    """The worker's completion and a user's cancel, released together on two connections."""
    barrier = threading.Barrier(2)
    seen: dict[str, Any] = {}

    def finish() -> None:
        barrier.wait()
        seen["model"] = store.complete_job(job_id, "worker", result(tag), progress=1.0)

    def cancel() -> None:
        barrier.wait()
        try:
            seen["cancelled"] = store.cancel_job(job_id, "cancelled on request")
        except ConflictError as refused:
            seen["refused"] = refused

    threads = [threading.Thread(target=finish), threading.Thread(target=cancel)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return seen


def test_cancel_at_finish_never_leaves_a_cancelled_model_or_a_succeeded_cancel(migrated) -> None:
    store = metadata_store_for_url(migrated.db_url)
    outcomes = {"cancel won": 0, "finish won": 0}
    for race in range(RACES):
        job_id = store.add_job({}).id
        store.claim_jobs("worker", 1, LEASE)
        seen = finish_and_cancel_at_once(store, job_id, f"{race}")
        job = store.get_job(job_id)
        if "cancelled" in seen:
            # The cancel was acknowledged: the job stays cancelled and has no model at all.
            assert seen["model"] is None and "refused" not in seen
            assert (job.status, job.model_id, models_of(store, job_id)) == (
                JobStatus.CANCELLED,
                None,
                0,
            )
            outcomes["cancel won"] += 1
        else:
            # The finish won: the cancel was refused and left no trace on the job.
            assert seen["refused"].code == "conflict" and seen["model"] is not None
            assert (job.status, job.error, job.model_id, models_of(store, job_id)) == (
                JobStatus.SUCCEEDED,
                None,
                seen["model"].id,
                1,
            )
            outcomes["finish won"] += 1
    assert sum(outcomes.values()) == RACES
