"""The SQL metadata store on SQLite and PostgreSQL: records out, jobs, models guarding weights."""

from __future__ import annotations

from datetime import UTC, datetime

import pytest
from conftest import BACKENDS

from service.errors import ConflictError, NotFoundError
from service.stores.metadata import metadata_store_for_url
from service.stores.records import JobStatus, MergeJobRecord, NewCheckpoint, NewModel

# Every test here runs on SQLite and on PostgreSQL.
pytestmark = pytest.mark.parametrize("backend", BACKENDS, indirect=True)


def checkpoint(sha: str, selection: str = "merged") -> NewCheckpoint:
    return NewCheckpoint(
        sha256=sha,
        architecture="gametheoretic",
        component="planner",
        domain="thor",
        selection=selection,
        epoch=None,
        metrics={"ade": 1.0},
        theta0_sha256="0" * 64,
        size=10,
        blob_key=sha,
    )


def test_jobs_round_trip_and_page_oldest_first(migrated) -> None:
    store = metadata_store_for_url(migrated.db_url)
    jobs = [store.add_job({"method": "immp", "n": i}) for i in range(5)]
    assert all(isinstance(j, MergeJobRecord) and j.status is JobStatus.QUEUED for j in jobs)
    started = datetime(2026, 1, 2, 3, 4, 5, tzinfo=UTC)
    running = store.update_job(
        jobs[1].id, status=JobStatus.RUNNING, started_at=started, progress=0.25, attempts=1
    )
    assert (running.status, running.progress, running.started_at) == (
        JobStatus.RUNNING,
        0.25,
        started,
    )
    assert store.get_job(jobs[1].id) == running
    with pytest.raises(ValueError, match="not merge job fields"):
        store.update_job(jobs[0].id, colour="red")
    with pytest.raises(NotFoundError):
        store.get_job("job_missing")

    seen, cursor = [], None
    while True:
        page = store.list_jobs([JobStatus.QUEUED], limit=2, cursor=cursor)
        seen += [j.id for j in page.items]
        if (cursor := page.next_cursor) is None:
            break
    assert seen == [j.id for j in jobs if j.id != jobs[1].id]


def test_a_models_weights_cannot_be_deleted_from_under_it(migrated) -> None:
    store = metadata_store_for_url(migrated.db_url)
    merged, created = store.add_checkpoint(checkpoint("a" * 64))
    assert created and store.add_checkpoint(checkpoint("a" * 64)) == (merged, False)
    job = store.add_job({})
    model = store.add_model(
        NewModel(
            checkpoint_id=merged.id,
            job_id=job.id,
            lineage={"members": []},
            weights=None,
            metrics={},
        )
    )
    assert store.get_model(model.id) == model
    with pytest.raises(ConflictError) as refused:
        store.delete_checkpoint(merged.id)
    assert refused.value.code == "checkpoint_in_use" and model.id in refused.value.message
    assert store.get_checkpoint(merged.id) == merged
    assert store.referenced_blob_keys() == {"a" * 64}
