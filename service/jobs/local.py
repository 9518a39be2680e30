"""The default executor: merge jobs in spawned worker processes on this machine."""

from __future__ import annotations

import logging
import multiprocessing
import os
import threading
import time
from datetime import timedelta
from multiprocessing.process import BaseProcess

from service.jobs import worker
from service.jobs.executor import JobExecutor
from service.jobs.recovery import append_log, recover_interrupted, requeue_or_fail
from service.jobs.reporter import now
from service.stores.metadata import MetadataStore
from service.stores.records import JobStatus

log = logging.getLogger("immp.jobs")

POLL_INTERVAL_S = 0.5
# A worker silent this long is hung (its heartbeat thread beats every 2 s): stop it.
HEARTBEAT_TIMEOUT = timedelta(seconds=60)
# After a cancel the worker stops at its next step; one that does not is terminated.
CANCEL_GRACE_S = 30.0


class LocalExecutor(JobExecutor):
    """A dispatcher thread in the server starts up to `max_workers` spawned processes.

    The dispatcher polls the database (a job queued by any process is picked up), starts
    a worker per job after marking it `running` with one more attempt, reaps workers that
    exit, and treats a worker that exits without finishing its job (or stops beating) as
    dead: the job is re-queued once or failed with the reason.
    """

    def __init__(
        self, store: MetadataStore, database_url: str, blob_url: str, max_workers: int = 1
    ) -> None:
        self.store = store
        self.database_url = database_url
        self.blob_url = blob_url
        self.max_workers = max_workers
        # Spawn, never fork: a fork would copy the server's threads, locks and sockets.
        self._context = multiprocessing.get_context("spawn")
        self._workers: dict[str, BaseProcess] = {}
        self._cancelled_at: dict[str, float] = {}
        self._wake = threading.Event()
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        recover_interrupted(self.store)
        self._thread = threading.Thread(target=self._loop, name="immp-jobs", daemon=True)
        self._thread.start()

    def submit(self, job_id: str) -> None:
        self._wake.set()

    def cancel(self, job_id: str) -> None:
        self._cancelled_at.setdefault(job_id, time.monotonic())
        self._wake.set()

    def shutdown(self) -> None:
        self._stopping.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=30)
        for job_id, process in list(self._workers.items()):
            process.terminate()
            process.join(timeout=10)
            job = self.store.get_job(job_id)
            if job.status is JobStatus.RUNNING:
                # A clean shutdown is no failure of the job: the attempt is given back.
                self.store.update_job(
                    job_id,
                    status=JobStatus.QUEUED,
                    attempts=max(0, job.attempts - 1),
                    progress=0.0,
                    log=append_log(job, "the server shut down; re-queued"),
                )
        self._workers.clear()

    def _loop(self) -> None:
        while not self._stopping.is_set():
            try:
                self._reap()
                self._stop_overdue()
                self._dispatch()
            except Exception:  # the dispatcher must outlive a database hiccup
                log.exception("job dispatcher step failed; retrying")
            self._wake.wait(POLL_INTERVAL_S)
            self._wake.clear()

    def _reap(self) -> None:
        for job_id, process in list(self._workers.items()):
            if process.is_alive():
                continue
            process.join()
            del self._workers[job_id]
            self._cancelled_at.pop(job_id, None)
            job = self.store.get_job(job_id)
            if job.status is JobStatus.RUNNING:
                requeue_or_fail(self.store, job, f"the worker exited with code {process.exitcode}")

    def _stop_overdue(self) -> None:
        for job_id, process in self._workers.items():
            job = self.store.get_job(job_id)
            if job.status is JobStatus.CANCELLED:
                since = self._cancelled_at.setdefault(job_id, time.monotonic())
                if time.monotonic() - since > CANCEL_GRACE_S:
                    process.terminate()
            elif job.heartbeat_at is not None and now() - job.heartbeat_at > HEARTBEAT_TIMEOUT:
                log.error(
                    "job %s: no heartbeat since %s; stopping its worker", job_id, job.heartbeat_at
                )
                process.terminate()

    def _dispatch(self) -> None:
        free = self.max_workers - len(self._workers)
        if free <= 0 or self._stopping.is_set():
            return
        for job in self.store.list_jobs([JobStatus.QUEUED], limit=free).items:
            started = now()
            self.store.update_job(
                job.id,
                status=JobStatus.RUNNING,
                attempts=job.attempts + 1,
                started_at=started,
                heartbeat_at=started,
                error=None,
            )
            process = self._context.Process(
                target=worker.main,
                args=(job.id, self.database_url, self.blob_url, os.getpid()),
                name=f"immp-job-{job.id}",
                daemon=True,
            )
            process.start()
            self._workers[job.id] = process
            log.info(
                "job %s: started worker pid %s (attempt %d)", job.id, process.pid, job.attempts + 1
            )
