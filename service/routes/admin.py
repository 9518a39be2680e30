"""Admin: the checkpoint pool listing and deletion."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Response, status

from service import checkpoints
from service.deps import AdminToken, BlobStoreDep, MetadataStoreDep
from service.schemas import CheckpointOut, CheckpointPage, Selection
from service.stores.metadata import MAX_PAGE_SIZE, CheckpointQuery

router = APIRouter(prefix="/admin", tags=["admin"])


@router.get("/pool")
def list_pool(
    store: MetadataStoreDep,
    _token: AdminToken,
    architecture: str | None = None,
    domain: str | None = None,
    selection: Selection | None = None,
    sort: Annotated[
        str, Query(description="created_at, epoch, domain, selection or size; '-' descends")
    ] = "created_at",
    limit: Annotated[int, Query(ge=1, le=MAX_PAGE_SIZE)] = 50,
    cursor: str | None = None,
) -> CheckpointPage:
    page = checkpoints.list_pool(
        store,
        CheckpointQuery(
            architecture=architecture,
            domain=domain,
            selection=selection,
            sort=sort,
            limit=limit,
            cursor=cursor,
        ),
    )
    return CheckpointPage(
        items=[CheckpointOut.of(r) for r in page.items], next_cursor=page.next_cursor
    )


@router.delete("/checkpoints/{checkpoint_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_checkpoint(
    checkpoint_id: str, store: MetadataStoreDep, blobs: BlobStoreDep, _token: AdminToken
) -> Response:
    """Delete a checkpoint and its blob; 409 while it is a theta_0 or a model's weights."""
    checkpoints.delete_checkpoint(store, blobs, checkpoint_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
