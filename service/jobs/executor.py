"""The executor interface: how queued merge jobs get a worker.

The database is the queue and the record: a job's request, status, progress, log and
result live in its `merge_jobs` row, and a worker needs nothing but the job id and the
store URLs. An executor only decides where and when workers run.

Job state changes are conditional writes in the store (claim, lease renewal, completion,
cancel, recovery), so any number of executors on any number of replicas may share one
database. A Ray executor would slot in as another subclass: its dispatcher would claim
jobs the same way and call a `@ray.remote` function wrapping
`service.jobs.worker.run_job` on a cluster whose nodes reach the same PostgreSQL
database and blob store; `cancel` would rely on the same lost-ownership signal (and
`ray.cancel` as the hard stop), and `start` would run the same `recover_expired` sweep.
"""

from __future__ import annotations

from abc import ABC, abstractmethod


class JobExecutor(ABC):
    """Runs queued merge jobs; one executor per server process."""

    @abstractmethod
    def start(self) -> None:
        """Retake jobs whose owner's lease ran out, then begin picking up queued jobs."""

    @abstractmethod
    def submit(self, job_id: str) -> None:
        """A job was queued: pick it up as soon as there is capacity."""

    @abstractmethod
    def cancel(self, job_id: str) -> None:
        """The job was marked cancelled: make sure its worker stops."""

    @abstractmethod
    def shutdown(self) -> None:
        """Stop taking jobs and stop running workers; their jobs are queued again."""
