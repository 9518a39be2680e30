"""The query parameters of every listing route, as dependencies that build a store query."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Query

from service.schemas import Selection
from service.stores.metadata import (
    CHECKPOINT_SORT_KEYS,
    DATASET_SORT_KEYS,
    JOB_SORT_KEYS,
    MAX_PAGE_SIZE,
    MODEL_SORT_KEYS,
    CheckpointQuery,
    DatasetQuery,
    JobQuery,
    ModelQuery,
)
from service.stores.records import JobStatus

Limit = Annotated[int, Query(ge=1, le=MAX_PAGE_SIZE)]
Cursor = Annotated[str | None, Query(description="`next_cursor` of the previous page")]


def _sort_help(keys: tuple[str, ...]) -> str:
    return f"{', '.join(keys)}; a leading '-' descends ('-created_at': newest first)"


def checkpoint_query(
    architecture: str | None = None,
    domain: str | None = None,
    selection: Selection | None = None,
    sort: Annotated[str, Query(description=_sort_help(CHECKPOINT_SORT_KEYS))] = "created_at",
    limit: Limit = 50,
    cursor: Cursor = None,
) -> CheckpointQuery:
    return CheckpointQuery(
        architecture=architecture,
        domain=domain,
        selection=selection,
        sort=sort,
        limit=limit,
        cursor=cursor,
    )


def dataset_query(
    name: str | None = None,
    sort: Annotated[str, Query(description=_sort_help(DATASET_SORT_KEYS))] = "created_at",
    limit: Limit = 50,
    cursor: Cursor = None,
) -> DatasetQuery:
    return DatasetQuery(name=name, sort=sort, limit=limit, cursor=cursor)


def model_query(
    job_id: str | None = None,
    name: Annotated[str | None, Query(description="only the versions of this name")] = None,
    sort: Annotated[str, Query(description=_sort_help(MODEL_SORT_KEYS))] = "created_at",
    limit: Limit = 50,
    cursor: Cursor = None,
) -> ModelQuery:
    return ModelQuery(job_id=job_id, name=name, sort=sort, limit=limit, cursor=cursor)


def job_query(
    status: Annotated[list[JobStatus] | None, Query()] = None,
    sort: Annotated[str, Query(description=_sort_help(JOB_SORT_KEYS))] = "created_at",
    limit: Limit = 50,
    cursor: Cursor = None,
) -> JobQuery:
    return JobQuery(statuses=status, sort=sort, limit=limit, cursor=cursor)


CheckpointQueryDep = Annotated[CheckpointQuery, Depends(checkpoint_query)]
DatasetQueryDep = Annotated[DatasetQuery, Depends(dataset_query)]
ModelQueryDep = Annotated[ModelQuery, Depends(model_query)]
JobQueryDep = Annotated[JobQuery, Depends(job_query)]
