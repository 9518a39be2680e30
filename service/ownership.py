"""Per-object authorization and per-token quotas for datasets and merge jobs.

A dataset or job belongs to the token that created it; only that token or an admin may
read it, list it, merge on it or cancel it. Rows created before ownership existed
(owner NULL) are the admins'. To anyone else a row they may not see does not exist (404
with the usual not-found code), so ids cannot be probed.
"""

from __future__ import annotations

from service.auth import may_access
from service.errors import NotFoundError, QuotaExceededError
from service.stores.metadata import JobQuery, MetadataStore
from service.stores.records import DatasetRecord, JobStatus, MergeJobRecord, Role, TokenRecord

ACTIVE = [JobStatus.QUEUED, JobStatus.RUNNING]


def owner_filter(token: TokenRecord) -> str | None:
    """The owner a listing is limited to: the token itself, or None (all) for admins."""
    return None if token.role is Role.ADMIN else token.id


def owned_dataset(store: MetadataStore, token: TokenRecord, dataset_id: str) -> DatasetRecord:
    dataset = store.get_dataset(dataset_id)
    if not may_access(token, dataset.owner_id):
        raise NotFoundError(f"no dataset '{dataset_id}'", code="dataset_not_found")
    return dataset


def owned_job(store: MetadataStore, token: TokenRecord, job_id: str) -> MergeJobRecord:
    job = store.get_job(job_id)
    if not may_access(token, job.owner_id):
        raise NotFoundError(f"no merge job '{job_id}'", code="job_not_found")
    return job


def check_job_quota(store: MetadataStore, token: TokenRecord, max_active: int) -> None:
    """Refuse a new job while the token has `max_active` queued or running ones."""
    active = store.query_jobs(JobQuery(statuses=ACTIVE, owner_id=token.id, limit=max_active))
    if len(active.items) >= max_active:
        raise QuotaExceededError(
            f"token '{token.name}' already has {max_active} queued or running merge jobs "
            "(IMMP_MAX_ACTIVE_JOBS_PER_TOKEN); wait for one to finish or cancel one"
        )
