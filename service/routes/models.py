"""`GET /models[/{id}]`: merged models with its lineage, learned weights and evaluation."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from fastapi import APIRouter
from pydantic import BaseModel, Field

from service.deps import MetadataStoreDep, UserToken
from service.listing import ModelQueryDep
from service.stores.records import ModelRecord

router = APIRouter(tags=["models"])


class ModelOut(BaseModel):
    id: str
    checkpoint_id: str = Field(description="the merged weights, a checkpoint of selection 'merged'")
    job_id: str | None
    lineage: dict[str, Any] = Field(description="method, parameters, member checkpoint ids, ...")
    weights: dict[str, dict[str, float]] | None = Field(
        description="learned merge weight per member checkpoint id and module group"
    )
    metrics: dict[str, Any] = Field(
        description="target-test metrics of the merged model and of the best single member"
    )
    created_at: datetime
    file_url: str

    @classmethod
    def of(cls, record: ModelRecord) -> ModelOut:
        return cls(**record.model_dump(), file_url=f"/checkpoints/{record.checkpoint_id}/file")


class ModelPage(BaseModel):
    items: list[ModelOut]
    next_cursor: str | None


@router.get("/models")
def list_models(query: ModelQueryDep, store: MetadataStoreDep, _token: UserToken) -> ModelPage:
    """Merged models, optionally the one a job made, keyset-paginated."""
    page = store.list_models(query)
    return ModelPage(items=[ModelOut.of(r) for r in page.items], next_cursor=page.next_cursor)


@router.get("/models/{model_id}")
def get_model(model_id: str, store: MetadataStoreDep, _token: UserToken) -> ModelOut:
    return ModelOut.of(store.get_model(model_id))
