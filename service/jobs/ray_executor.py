"""Merge jobs as tasks on a Ray cluster (IMMP_JOB_EXECUTOR=ray, IMMP_RAY_ADDRESS=head:port).

The server stays the only one that reads and writes the database and the blob store. For
each job it claims, it puts the target table and the checkpoint files into Ray's object
store and starts `ray_task.merge_job` with the job's resources declared (IMMP_RAY_JOB_CPUS,
one GPU when the job asks for one). A thread per job follows the task's events into the
row (log, progress, heartbeats) and registers the merged file the task sends back. So a
Ray worker on another machine needs the package and the cluster, nothing of this disk.

The lease and heartbeat semantics are the local executor's: the dispatcher renews the
lease while it follows the task; a task that died (its node killed, its worker crashed)
is re-queued once or failed with the reason, by the conditional writes of `recovery`;
a server that died leaves its leases to run out and any replica retakes those jobs exactly
once; a task it had started writes nothing, as only its own server could register a result.
"""

from __future__ import annotations

import logging
import os
import secrets
import signal
import threading
import time
from dataclasses import dataclass, field
from datetime import timedelta
from typing import Any

from immp_core.errors import ImmpError
from service.errors import InvalidInputError
from service.jobs import ray_task
from service.jobs.dispatcher import CANCEL_GRACE_S, HEARTBEAT_TIMEOUT, Dispatcher
from service.jobs.recovery import requeue_or_fail
from service.jobs.reporter import JobReporter, now
from service.jobs.worker import fail, job_files, stopped, succeed
from service.stores.blobs import BlobStore
from service.stores.metadata import MetadataStore
from service.stores.records import JobStatus, MergeJobRecord

log = logging.getLogger("immp.jobs")

GPU_UNAVAILABLE = "gpu_unavailable: the job asks for a GPU and no node of the Ray cluster has one"


@dataclass
class _Run:
    """One job on the cluster, as this server follows it."""

    job_id: str
    owner: str
    thread: threading.Thread = field(init=False)
    stream: Any = None  # the task's ObjectRefGenerator, once submitted
    started: bool = False  # the task sent its first event (it left Ray's queue)
    stop_asked_at: float | None = None
    shutting_down: bool = False
    refs: list[Any] = field(default_factory=list)


class RayExecutor(Dispatcher):
    """The dispatcher thread claims jobs and starts a Ray task and a follower thread each."""

    def __init__(
        self,
        store: MetadataStore,
        blobs: BlobStore,
        address: str,
        lease: timedelta,
        job_cpus: float = 1.0,
        max_jobs: int = 4,
    ) -> None:
        try:
            import ray
        except ModuleNotFoundError as exc:
            raise InvalidInputError(
                "IMMP_JOB_EXECUTOR=ray needs the ray package: pip install 'immp-zoo[ray]'",
                code="invalid_settings",
            ) from exc
        super().__init__(store, lease)
        self._ray = ray
        self.blobs = blobs
        self.address = address
        self.job_cpus = job_cpus
        self.max_jobs = max_jobs
        self._runs: dict[str, _Run] = {}
        self._lock = threading.Lock()
        self._task: Any = None

    def start(self) -> None:
        ray = self._ray
        # ray.init installs its own SIGTERM handler; the server's (uvicorn's graceful
        # shutdown) must stay the one that runs.
        main_thread = threading.current_thread() is threading.main_thread()
        previous = signal.getsignal(signal.SIGTERM) if main_thread else None
        ray.init(address=self.address, namespace="immp", log_to_driver=False)
        if main_thread:
            signal.signal(signal.SIGTERM, previous)
        # Attempts are counted by the job's row (recovery.MAX_ATTEMPTS), not by Ray.
        self._task = ray.remote(max_retries=0, retry_exceptions=False)(ray_task.merge_job)
        super().start()

    def cancel(self, job_id: str) -> None:
        # The row already says cancelled; a task of this server's is interrupted at once.
        with self._lock:
            run = self._runs.get(job_id)
        if run is not None and run.stream is not None:
            # The grace before its worker is killed (`_stop_lost`) counts from here.
            run.stop_asked_at = time.monotonic()
            self._ray.cancel(run.stream)
        self._wake.set()

    def shutdown(self) -> None:
        self._stop_dispatching()
        runs = self._current_runs()
        for run in runs:
            run.shutting_down = True
            self._give_back(run.job_id, run.owner)
            if run.stream is not None:
                self._ray.cancel(run.stream, force=True)
        for run in runs:
            run.thread.join(timeout=30)
        self._ray.shutdown()

    def _current_runs(self) -> list[_Run]:
        with self._lock:
            return list(self._runs.values())

    def _reap(self) -> None:
        with self._lock:
            for job_id, run in list(self._runs.items()):
                if not run.thread.is_alive():
                    del self._runs[job_id]

    def _renew_leases(self) -> None:
        # The lease says this server is alive and follows the task (which may still wait
        # for resources); whether the task itself is alive is its heartbeat.
        runs = self._current_runs()
        for run in runs:
            self.store.renew_job(run.job_id, run.owner, self.lease)

    def _stop_lost(self) -> None:
        runs = self._current_runs()
        for run in runs:
            if run.stream is None:
                continue
            job = self.store.get_job(run.job_id)
            if job.status is not JobStatus.RUNNING or job.owner != run.owner:
                # Cancelled (or retaken) through another replica: interrupt the task, and
                # kill its worker if the merge does not stop in time.
                if run.stop_asked_at is None:
                    run.stop_asked_at = time.monotonic()
                    self._ray.cancel(run.stream)
                elif time.monotonic() - run.stop_asked_at > CANCEL_GRACE_S:
                    self._ray.cancel(run.stream, force=True)
            elif (
                run.started
                and job.heartbeat_at is not None
                and now() - job.heartbeat_at > HEARTBEAT_TIMEOUT
            ):
                # Its worker dies: the follower sees WorkerCrashedError and re-queues the job.
                log.error(
                    "job %s: no heartbeat since %s; killing its task", run.job_id, job.heartbeat_at
                )
                self._ray.cancel(run.stream, force=True)

    def _dispatch(self) -> None:
        with self._lock:
            free = self.max_jobs - len(self._runs)
        if free <= 0 or self._stopping.is_set():
            return
        owner = f"{self.replica}:{secrets.token_hex(6)}"
        for job in self.store.claim_jobs(owner, free, self.lease):
            run = _Run(job.id, owner)
            run.thread = threading.Thread(
                target=self._follow, args=(run, job), name=f"immp-ray-{job.id}", daemon=True
            )
            with self._lock:
                self._runs[job.id] = run
            run.thread.start()

    def _follow(self, run: _Run, job: MergeJobRecord) -> None:
        """Start the job's task and write what it says to the row, to an end state."""
        ray = self._ray
        reporter = JobReporter(self.store, job.id, run.owner, self.lease, os.getpid())
        try:
            gpus = 1 if job.request.get("gpu") else 0
            if gpus and ray.cluster_resources().get("GPU", 0) < 1:
                fail(self.store, job.id, run.owner, reporter, GPU_UNAVAILABLE)
                return
            table, theta0, members = job_files(self.store, self.blobs, job.request)
            run.refs = [ray.put(data) for data in (table, theta0, *members)]
            dataset = self.store.get_dataset(job.request["target_dataset_id"])
            sent = sum(len(data) for data in (table, theta0, *members)) / 1e6
            reporter.log(
                f"attempt {job.attempts}: {len(members)} member files, theta_0 and the target "
                f"table ({sent:.1f} MB) put into the Ray object store; the task declares "
                f"{self.job_cpus:g} CPU" + (" and 1 GPU" if gpus else "")
            )
            run.stream = self._task.options(num_cpus=self.job_cpus, num_gpus=gpus).remote(
                job.id, job.request, dataset, list(job.request["checkpoint_ids"]), *run.refs
            )
            for ref in run.stream:
                event: ray_task.TaskEvent = ray.get(ref)
                run.started = True
                if reporter.should_stop() and run.stop_asked_at is None:
                    run.stop_asked_at = time.monotonic()
                    ray.cancel(run.stream)
                if event.kind == "log":
                    reporter.log(event.text)
                elif event.kind == "progress":
                    reporter.progress(event.fraction, event.loss)
                elif event.kind == "beat":
                    reporter.beat()
                elif event.kind == "succeeded":
                    assert event.outcome is not None  # a succeeded event carries it
                    succeed(self.store, self.blobs, job.id, run.owner, reporter, event.outcome)
                elif event.kind == "failed":
                    reporter.lines.extend(event.details)
                    fail(self.store, job.id, run.owner, reporter, event.text)
                if event.final:
                    return
            self._lost(run, "its Ray task ended without an outcome")
        except ray.exceptions.TaskCancelledError:
            if not run.shutting_down:
                self._lost(run, "its Ray task was cancelled from outside this server")
        except ray.exceptions.RayError as exc:
            # The node or worker running the task died, its objects were lost, or (after a
            # cancel whose task outlived its grace, `_stop_lost`) its worker was killed.
            self._lost(run, f"its Ray task was lost ({type(exc).__name__}: {_first_line(exc)})")
        except ImmpError as exc:  # the job's files or rows are not what it needs
            fail(self.store, job.id, run.owner, reporter, f"{exc.code}: {exc.message}")
        except Exception as exc:
            log.exception("job %s: following its Ray task failed", job.id)
            self._lost(run, f"following its Ray task failed ({type(exc).__name__}: {exc})")
        finally:
            run.refs.clear()
            self._stopped_if_cancelled(run, reporter)

    def _stopped_if_cancelled(self, run: _Run, reporter: JobReporter) -> None:
        """A cancelled job's follow ends with the line that its task stopped.

        Ray ends an interrupted generator task with TaskCancelledError, a killed worker's
        with WorkerCrashedError, and now and then with a plain end of its stream (the task
        may also say "cancelled" itself); whichever it is, a row still cancelled under this
        claim was stopped by the cancel. (Every end this run wrote clears the owner, so the
        line is written once.)
        """
        job = self.store.get_job(run.job_id)
        if job.status is JobStatus.CANCELLED and job.owner == run.owner:
            stopped(self.store, run.job_id, run.owner, reporter)

    def _lost(self, run: _Run, why: str) -> None:
        job = self.store.get_job(run.job_id)
        if job.status is JobStatus.RUNNING and job.owner == run.owner:
            requeue_or_fail(self.store, job, why)


def _first_line(exc: BaseException) -> str:
    return (str(exc).strip().splitlines() or [""])[0][:300]
