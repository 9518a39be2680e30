"""How the Ray executor's follower ends a job, for each way Ray ends the task's stream.

Ray ends a generator task that a cancel interrupted in one of several ways: most often
TaskCancelledError, WorkerCrashedError once its worker was killed after the grace, and
now and then (6 of 52 runs of `test_ray_jobs.py`'s cancel test on this machine) a plain
end of the stream, as if the task had returned. A real cluster cannot be made to pick
one, so here the follower (`RayExecutor._follow`, on a real SQLite store and blob store)
reads a scripted stream of the task's own events in place of Ray's: the one stand-in is
Ray's client (submit, put, get, cancel), nothing of the follower itself.
"""

from __future__ import annotations

import types
from collections.abc import Callable, Iterable, Iterator
from datetime import timedelta
from typing import Any

import pytest
import ray

from service.jobs.ray_executor import RayExecutor, _Run
from service.jobs.ray_task import TaskEvent
from service.jobs.submit import cancel_job
from service.stores.blobs import blob_store_for_url
from service.stores.metadata import metadata_store_for_url
from service.stores.records import JobStatus, NewCheckpoint, NewDataset

LEASE = timedelta(minutes=5)
STOPPED = "stopped: cancelled on request"

# What a scripted task does after its first events: `end(executor, job_id)` gives its last
# events, or raises, and the stream ends.
Ending = Callable[[RayExecutor, str], Iterable[TaskEvent]]


class ScriptedTask:
    """`self._task` of the executor: `.options(...).remote(...)` starts the script."""

    def __init__(self, executor: RayExecutor, end: Ending) -> None:
        self.executor = executor
        self.end = end

    def options(self, **resources: Any) -> ScriptedTask:
        return self

    def remote(self, job_id: str, *args: Any) -> Iterator[TaskEvent]:
        yield TaskEvent("log", "running on Ray node scripted")
        yield TaskEvent("progress", fraction=0.1, loss=1.0)
        yield from self.end(self.executor, job_id)


def ray_client(cancels: list[bool]) -> types.SimpleNamespace:
    """The calls the follower makes on `ray`; an event is its own object ref here."""

    def cancel(stream: Any, force: bool = False) -> None:
        cancels.append(force)

    return types.SimpleNamespace(
        put=lambda data: data,
        get=lambda ref: ref,
        cancel=cancel,
        cluster_resources=lambda: {},
        exceptions=ray.exceptions,
    )


def follow(migrated, end: Ending) -> tuple[Any, list[bool]]:
    """One job of real rows and files, claimed and followed to its end; its row, the cancels."""
    store = metadata_store_for_url(migrated.db_url)
    blobs = blob_store_for_url(migrated.blobs_url)
    table = blobs.put(b"x,y\n")
    dataset = store.add_dataset(NewDataset(name="site", fps=10.0, sha256=table, splits={}))
    checkpoint_ids = []
    for tag in (b"theta0", b"member"):
        key = blobs.put(tag)
        record, _ = store.add_checkpoint(
            NewCheckpoint(
                sha256=key,
                architecture="gametheoretic",
                component="planner",
                domain="eth",
                selection="best_ade",
                epoch=1,
                metrics={"ade": 1.0},
                theta0_sha256="0" * 64,
                size=len(tag),
                blob_key=key,
            )
        )
        checkpoint_ids.append(record.id)
    store.add_job(
        {
            "target_dataset_id": dataset.id,
            "theta0_checkpoint_id": checkpoint_ids[0],
            "checkpoint_ids": checkpoint_ids[1:],
        }
    )
    executor = RayExecutor(store, blobs, "127.0.0.1:1", LEASE)
    cancels: list[bool] = []
    executor._ray = ray_client(cancels)
    executor._task = ScriptedTask(executor, end)
    (job,) = store.claim_jobs("replica:claim", 1, LEASE)
    run = _Run(job.id, "replica:claim")
    executor._runs[job.id] = run
    executor._follow(run, job)
    return store.get_job(job.id), cancels


def cancelled_then(finish: Callable[[], Iterable[TaskEvent]]) -> Ending:
    """The user cancels (as `POST /merge-jobs/{id}/cancel` does), then the stream ends."""

    def end(executor: RayExecutor, job_id: str) -> Iterable[TaskEvent]:
        cancel_job(executor.store, executor, job_id)
        return finish()

    return end


def plain_end() -> Iterable[TaskEvent]:
    return []


def its_own_cancelled_event() -> Iterable[TaskEvent]:
    return [TaskEvent("cancelled")]


def task_cancelled() -> Iterable[TaskEvent]:
    raise ray.exceptions.TaskCancelledError()


def worker_killed() -> Iterable[TaskEvent]:
    raise ray.exceptions.WorkerCrashedError()


@pytest.mark.parametrize(
    "finish",
    [plain_end, its_own_cancelled_event, task_cancelled, worker_killed],
    ids=["end of stream", "the task's cancelled event", "TaskCancelledError", "worker killed"],
)
def test_a_cancelled_job_says_its_task_stopped_however_ray_ends_it(migrated, finish) -> None:
    job, cancels = follow(migrated, cancelled_then(finish))
    assert job.status is JobStatus.CANCELLED and job.owner is None
    lines = job.log.splitlines()
    # Once, last, after what the task said; and the cancel reached the task (not forced).
    assert lines[-1].endswith(STOPPED) and sum(STOPPED in line for line in lines) == 1, lines
    assert any("running on Ray node scripted" in line for line in lines)
    assert cancels == [False]


def test_a_stream_that_ends_without_an_outcome_or_a_cancel_requeues_the_job(migrated) -> None:
    job, cancels = follow(migrated, lambda executor, job_id: [])
    assert job.status is JobStatus.QUEUED and job.attempts == 1
    assert "its Ray task ended without an outcome; re-queued for attempt 2" in job.log
    assert STOPPED not in job.log and cancels == []
