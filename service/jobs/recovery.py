"""Jobs whose worker died: re-queued once more, or failed with the reason.

Every change is conditional on the job still being the dead owner's, so when several
replicas see the same dead job at once, exactly one of them retakes it.
"""

from __future__ import annotations

import logging
from datetime import datetime

from service.jobs.reporter import now
from service.stores.metadata import MetadataStore
from service.stores.records import JobStatus, MergeJobRecord

log = logging.getLogger("immp.jobs")

# Attempts a job gets in all; a job whose worker died this often is failed, not re-run.
MAX_ATTEMPTS = 2
LEASE_RAN_OUT = "its lease ran out (the server or worker running it stopped)"


def append_log(job: MergeJobRecord, message: str) -> str:
    stamp = now().strftime("%H:%M:%S")
    return f"{job.log}\n{stamp} {message}" if job.log else f"{stamp} {message}"


def requeue_or_fail(
    store: MetadataStore, job: MergeJobRecord, why: str, *, lease_expired_by: datetime | None = None
) -> MergeJobRecord | None:
    """Another attempt if the job has one left, else `failed` with `why` as the error.

    Only while the job still runs under `job.owner` (and its lease ran out before
    `lease_expired_by`, if given); None when another caller changed it first.
    """
    if job.attempts < MAX_ATTEMPTS:
        requeued = store.end_job(
            job.id,
            job.owner,
            JobStatus.QUEUED,
            lease_expired_by=lease_expired_by,
            progress=0.0,
            current_loss=None,
            log=append_log(job, f"{why}; re-queued for attempt {job.attempts + 1}"),
        )
        if requeued is not None:
            log.warning("job %s: %s; re-queued (attempt %d died)", job.id, why, job.attempts)
        return requeued
    error = f"worker_died: {why} during attempt {job.attempts} of {MAX_ATTEMPTS}; not retried"
    failed = store.end_job(
        job.id,
        job.owner,
        JobStatus.FAILED,
        lease_expired_by=lease_expired_by,
        error=error,
        finished_at=now(),
        log=append_log(job, f"failed: {error}"),
    )
    if failed is not None:
        log.error("job %s: %s", job.id, error)
    return failed


def recover_expired(store: MetadataStore) -> list[MergeJobRecord]:
    """Retake every running job whose owner stopped renewing its lease; live jobs stay."""
    moment = now()
    retaken = [
        requeue_or_fail(store, job, LEASE_RAN_OUT, lease_expired_by=moment)
        for job in store.expired_jobs(moment)
    ]
    return [job for job in retaken if job is not None]
