"""`GET /models/{id}`: a merged model with its lineage, learned weights and evaluation."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from fastapi import APIRouter
from pydantic import BaseModel, Field

from service.deps import MetadataStoreDep, UserToken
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


@router.get("/models/{model_id}")
def get_model(model_id: str, store: MetadataStoreDep, _token: UserToken) -> ModelOut:
    return ModelOut.of(store.get_model(model_id))
