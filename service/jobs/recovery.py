"""Jobs a dead server left `running`: re-queued once more, or failed with the reason."""

from __future__ import annotations

import logging

from service.jobs.reporter import now
from service.stores.metadata import MetadataStore
from service.stores.records import JobStatus, MergeJobRecord

log = logging.getLogger("immp.jobs")

# Attempts a job gets in all; a job whose worker died this often is failed, not re-run.
MAX_ATTEMPTS = 2


def append_log(job: MergeJobRecord, message: str) -> str:
    stamp = now().strftime("%H:%M:%S")
    return f"{job.log}\n{stamp} {message}" if job.log else f"{stamp} {message}"


def requeue_or_fail(store: MetadataStore, job: MergeJobRecord, why: str) -> MergeJobRecord:
    """Another attempt if the job has one left, else `failed` with `why` as the error."""
    if job.attempts < MAX_ATTEMPTS:
        log.warning("job %s: %s; re-queued (attempt %d died)", job.id, why, job.attempts)
        return store.update_job(
            job.id,
            status=JobStatus.QUEUED,
            progress=0.0,
            current_loss=None,
            log=append_log(job, f"{why}; re-queued for attempt {job.attempts + 1}"),
        )
    error = f"worker_died: {why} during attempt {job.attempts} of {MAX_ATTEMPTS}; not retried"
    log.error("job %s: %s", job.id, error)
    return store.update_job(
        job.id,
        status=JobStatus.FAILED,
        error=error,
        finished_at=now(),
        log=append_log(job, f"failed: {error}"),
    )


def recover_interrupted(store: MetadataStore) -> list[MergeJobRecord]:
    """At server start every `running` job lost its worker with the previous server."""
    recovered = []
    cursor = None
    while True:
        page = store.list_jobs([JobStatus.RUNNING], limit=100, cursor=cursor)
        recovered += [
            requeue_or_fail(store, job, "the server stopped while the job was running")
            for job in page.items
        ]
        if page.next_cursor is None:
            return recovered
        cursor = page.next_cursor
