"""`POST /merge-jobs`, `GET /merge-jobs`, `GET /merge-jobs/{id}`, `POST /merge-jobs/{id}/cancel`."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Request, Response, status

from service.deps import MetadataStoreDep, UserToken
from service.jobs.executor import JobExecutor
from service.jobs.schemas import MergeJobAccepted, MergeJobIn, MergeJobOut, MergeJobPage
from service.jobs.submit import cancel_job, submit_job
from service.listing import JobQueryDep

router = APIRouter(tags=["merge jobs"])


def get_executor(request: Request) -> JobExecutor:
    executor: JobExecutor = request.app.state.executor
    return executor


ExecutorDep = Annotated[JobExecutor, Depends(get_executor)]


@router.post("/merge-jobs", status_code=status.HTTP_202_ACCEPTED)
def create_merge_job(
    body: MergeJobIn,
    response: Response,
    store: MetadataStoreDep,
    executor: ExecutorDep,
    _token: UserToken,
) -> MergeJobAccepted:
    """Check the request against the registry and queue it; poll the `Location` it answers."""
    job = submit_job(store, executor, body)
    response.headers["Location"] = f"/merge-jobs/{job.id}"
    return MergeJobAccepted(id=job.id, status=job.status)


@router.get("/merge-jobs")
def list_merge_jobs(query: JobQueryDep, store: MetadataStoreDep, _token: UserToken) -> MergeJobPage:
    """Merge jobs, optionally only some statuses; `sort=-created_at` lists the newest first."""
    page = store.query_jobs(query)
    return MergeJobPage(
        items=[MergeJobOut.of(job) for job in page.items], next_cursor=page.next_cursor
    )


@router.get("/merge-jobs/{job_id}")
def get_merge_job(job_id: str, store: MetadataStoreDep, _token: UserToken) -> MergeJobOut:
    """Status, progress, current loss, log tail; the model id and target-test metrics once done."""
    return MergeJobOut.of(store.get_job(job_id))


@router.post("/merge-jobs/{job_id}/cancel")
def cancel_merge_job(
    job_id: str, store: MetadataStoreDep, executor: ExecutorDep, _token: UserToken
) -> MergeJobOut:
    """Cancel a queued or running job (409 once it has ended); the worker stops between steps."""
    return MergeJobOut.of(cancel_job(store, executor, job_id))
