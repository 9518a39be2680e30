"""The default executor: merge jobs in spawned worker processes on this machine."""

from __future__ import annotations

import logging
import multiprocessing
import os
import secrets
import socket
import threading
import time
from datetime import timedelta
from multiprocessing.process import BaseProcess

from service.jobs import worker
from service.jobs.executor import JobExecutor
from service.jobs.recovery import append_log, recover_expired, requeue_or_fail
from service.jobs.reporter import now
from service.stores.metadata import MetadataStore
from service.stores.records import JobStatus

log = logging.getLogger("immp.jobs")

POLL_INTERVAL_S = 0.5
# How often the dispatcher renews the leases of its live workers' jobs, and looks for
# jobs whose owner (on any replica) stopped renewing theirs.
LEASE_INTERVAL_S = 2.0
# A worker silent this long is hung (its heartbeat thread beats every 2 s): stop it.
HEARTBEAT_TIMEOUT = timedelta(seconds=60)
# After a cancel the worker stops at its next step; one that does not is terminated.
CANCEL_GRACE_S = 30.0


class LocalExecutor(JobExecutor):
    """A dispatcher thread in the server starts up to `max_workers` spawned processes.

    The dispatcher polls the database, so a job queued through any replica is picked
    up by whichever claims it first (one conditional claim, `claim_jobs`); each claim
    has its own owner token, which the worker's every write must still match. While a
    worker lives, the dispatcher renews its job's lease. It reaps workers that exit,
    re-queues (once) or fails a job whose worker died, stops a worker whose job was
    cancelled or that stopped beating, and retakes the jobs of dead owners anywhere once
    their lease has run out.
    """

    def __init__(
        self,
        store: MetadataStore,
        database_url: str,
        blob_url: str,
        lease: timedelta,
        max_workers: int = 1,
    ) -> None:
        self.store = store
        self.database_url = database_url
        self.blob_url = blob_url
        self.lease = lease
        self.max_workers = max_workers
        self.replica = f"{socket.gethostname()[:32]}:{os.getpid()}"
        # Spawn, never fork: a fork would copy the server's threads, locks and sockets.
        self._context = multiprocessing.get_context("spawn")
        self._workers: dict[str, tuple[BaseProcess, str]] = {}  # job id -> (process, owner)
        self._stop_asked_at: dict[str, float] = {}
        self._last_lease_round = 0.0
        self._wake = threading.Event()
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        # Only jobs whose lease ran out: another replica's live jobs keep running.
        recover_expired(self.store)
        self._last_lease_round = time.monotonic()
        self._thread = threading.Thread(target=self._loop, name="immp-jobs", daemon=True)
        self._thread.start()

    def submit(self, job_id: str) -> None:
        self._wake.set()

    def cancel(self, job_id: str) -> None:
        self._wake.set()

    def shutdown(self) -> None:
        self._stopping.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=30)
        for job_id, (process, owner) in list(self._workers.items()):
            process.terminate()
            process.join(timeout=10)
            job = self.store.get_job(job_id)
            # A clean shutdown is no failure of the job: the attempt is given back.
            self.store.end_job(
                job_id,
                owner,
                JobStatus.QUEUED,
                attempts=max(0, job.attempts - 1),
                progress=0.0,
                log=append_log(job, "the server shut down; re-queued"),
            )
        self._workers.clear()

    def _loop(self) -> None:
        while not self._stopping.is_set():
            try:
                self._reap()
                self._stop_lost()
                if time.monotonic() - self._last_lease_round >= LEASE_INTERVAL_S:
                    self._last_lease_round = time.monotonic()
                    self._renew_leases()
                    recover_expired(self.store)
                self._dispatch()
            except Exception:  # the dispatcher must outlive a database hiccup
                log.exception("job dispatcher step failed; retrying")
            self._wake.wait(POLL_INTERVAL_S)
            self._wake.clear()

    def _reap(self) -> None:
        for job_id, (process, owner) in list(self._workers.items()):
            if process.is_alive():
                continue
            process.join()
            del self._workers[job_id]
            self._stop_asked_at.pop(job_id, None)
            job = self.store.get_job(job_id)
            if job.status is JobStatus.RUNNING and job.owner == owner:
                requeue_or_fail(self.store, job, f"the worker exited with code {process.exitcode}")

    def _renew_leases(self) -> None:
        # The lease says this server is alive and runs the job; its worker may still be
        # importing torch. Whether the worker itself is alive is its own heartbeat.
        for job_id, (process, owner) in list(self._workers.items()):
            if process.is_alive():
                self.store.renew_job(job_id, owner, self.lease)

    def _stop_lost(self) -> None:
        for job_id, (process, owner) in self._workers.items():
            job = self.store.get_job(job_id)
            if job.status is not JobStatus.RUNNING or job.owner != owner:
                # Cancelled (or retaken): the worker sees it at its next write; give it time.
                since = self._stop_asked_at.setdefault(job_id, time.monotonic())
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
        owner = f"{self.replica}:{secrets.token_hex(6)}"
        for job in self.store.claim_jobs(owner, free, self.lease):
            process = self._context.Process(
                target=worker.main,
                args=(
                    job.id,
                    self.database_url,
                    self.blob_url,
                    os.getpid(),
                    owner,
                    self.lease.total_seconds(),
                ),
                name=f"immp-job-{job.id}",
                daemon=True,
            )
            process.start()
            self._workers[job.id] = (process, owner)
            log.info(
                "job %s: started worker pid %s (attempt %d)", job.id, process.pid, job.attempts
            )
