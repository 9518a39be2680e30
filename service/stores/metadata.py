"""The metadata store interface; `metadata_store_for_url` picks an implementation by scheme."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

from pydantic import BaseModel, Field

from service.stores.records import (
    CheckpointRecord,
    DatasetRecord,
    JobStatus,
    MergeJobRecord,
    ModelAliasRecord,
    ModelRecord,
    ModelVersionRecord,
    NewCheckpoint,
    NewDataset,
    NewModel,
    Page,
    Role,
    TokenRecord,
)

# Listings sort by one of these columns, descending with a leading '-'.
CHECKPOINT_SORT_KEYS = ("created_at", "epoch", "domain", "selection", "size")
DATASET_SORT_KEYS = ("created_at", "name")
MODEL_SORT_KEYS = ("created_at",)
JOB_SORT_KEYS = ("created_at",)
MAX_PAGE_SIZE = 200


class ListQuery(BaseModel):
    """One keyset page: `sort` is a column ('-' descends), `cursor` the previous page's."""

    sort: str = "created_at"
    limit: int = Field(default=50, ge=1, le=MAX_PAGE_SIZE)
    cursor: str | None = None


class CheckpointQuery(ListQuery):
    architecture: str | None = None
    domain: str | None = None
    selection: str | None = None
    theta0_sha256: str | None = None


class DatasetQuery(ListQuery):
    name: str | None = None


class ModelQuery(ListQuery):
    job_id: str | None = None
    name: str | None = None  # only the versions of this model name


class JobQuery(ListQuery):
    statuses: list[JobStatus] | None = None


class MetadataStore(ABC):
    """Registry rows: checkpoints, datasets, merge jobs, merged models and API tokens.

    Every method runs in its own transaction and returns records, so callers (routes,
    background jobs in other processes) never share a session or see an ORM row.
    """

    # schema and health
    @abstractmethod
    def verify_schema(self, upgrade_command: str) -> None:
        """Raise SchemaOutOfDateError naming `upgrade_command` unless the schema is at head."""

    @abstractmethod
    def ping(self) -> None:
        """Raise if the database cannot be reached."""

    # checkpoints
    @abstractmethod
    def add_checkpoint(self, new: NewCheckpoint) -> tuple[CheckpointRecord, bool]:
        """Insert; on an existing sha256 return that row. The flag says whether it is new."""

    @abstractmethod
    def get_checkpoint(self, checkpoint_id: str) -> CheckpointRecord:
        """The row, or NotFoundError with code `checkpoint_not_found`."""

    @abstractmethod
    def find_checkpoint(self, sha256: str) -> CheckpointRecord | None: ...

    @abstractmethod
    def list_checkpoints(self, query: CheckpointQuery) -> Page[CheckpointRecord]: ...

    @abstractmethod
    def delete_checkpoint(self, checkpoint_id: str) -> CheckpointRecord:
        """Delete and return the row; ConflictError `checkpoint_in_use` if anything needs it."""

    # datasets
    @abstractmethod
    def add_dataset(self, new: NewDataset) -> DatasetRecord: ...

    @abstractmethod
    def get_dataset(self, dataset_id: str) -> DatasetRecord:
        """The row, or NotFoundError with code `dataset_not_found`."""

    @abstractmethod
    def list_datasets(self, query: DatasetQuery) -> Page[DatasetRecord]: ...

    # merge jobs and merged models
    @abstractmethod
    def add_job(self, request: dict[str, Any]) -> MergeJobRecord:
        """A new job in status `queued`."""

    @abstractmethod
    def get_job(self, job_id: str) -> MergeJobRecord:
        """The row, or NotFoundError with code `job_not_found`."""

    @abstractmethod
    def update_job(self, job_id: str, **changes: Any) -> MergeJobRecord:
        """Set the given MergeJobRecord fields (except id) and return the row."""

    def list_jobs(
        self, statuses: list[JobStatus] | None = None, limit: int = 50, cursor: str | None = None
    ) -> Page[MergeJobRecord]:
        """Jobs oldest first, optionally only those in `statuses`."""
        return self.query_jobs(JobQuery(statuses=statuses, limit=limit, cursor=cursor))

    @abstractmethod
    def query_jobs(self, query: JobQuery) -> Page[MergeJobRecord]:
        """Jobs in `query.sort` order (`-created_at`: newest first)."""

    @abstractmethod
    def add_model(self, new: NewModel) -> ModelRecord: ...

    @abstractmethod
    def get_model(self, model_id: str) -> ModelRecord:
        """The row, or NotFoundError with code `model_not_found`."""

    @abstractmethod
    def list_models(self, query: ModelQuery) -> Page[ModelRecord]: ...

    # model names, versions and aliases
    @abstractmethod
    def add_model_version(self, name: str, model_id: str) -> ModelVersionRecord:
        """Make `model_id` the next version of `name`; ConflictError if it already has a name."""

    @abstractmethod
    def find_model_version(self, model_id: str) -> ModelVersionRecord | None:
        """The name and version of a model, if it was given one."""

    @abstractmethod
    def get_model_version(self, name: str, version: int) -> ModelVersionRecord:
        """The row, or NotFoundError with code `model_version_not_found`."""

    @abstractmethod
    def list_model_versions(self, name: str) -> list[ModelVersionRecord]:
        """Every version of `name`, oldest first (empty for an unknown name)."""

    @abstractmethod
    def set_alias(self, name: str, alias: str, version: int) -> ModelAliasRecord:
        """Point `name@alias` at `version` (creating or moving it)."""

    @abstractmethod
    def get_alias(self, name: str, alias: str) -> ModelAliasRecord:
        """The row, or NotFoundError with code `alias_not_found`."""

    @abstractmethod
    def delete_alias(self, name: str, alias: str) -> None:
        """Remove `name@alias`; NotFoundError `alias_not_found` if there is none."""

    @abstractmethod
    def list_aliases(self, name: str) -> list[ModelAliasRecord]: ...

    # tokens
    @abstractmethod
    def add_token(self, name: str, role: Role, secret_sha256: str) -> TokenRecord: ...

    @abstractmethod
    def find_token(self, secret_sha256: str) -> TokenRecord | None:
        """The token with this hash, revoked or not."""

    @abstractmethod
    def revoke_token(self, token_id: str) -> TokenRecord: ...

    # blob bookkeeping
    @abstractmethod
    def referenced_blob_keys(self) -> set[str]:
        """Every blob key a row points at (the startup sweep deletes all other blobs)."""


def metadata_store_for_url(url: str) -> MetadataStore:
    """The store for a database URL: every SQLAlchemy URL (sqlite, postgresql+psycopg, ...)."""
    from service.stores.sql import SqlMetadataStore

    return SqlMetadataStore.from_url(url)
