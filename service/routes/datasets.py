"""`POST /datasets`, `GET /datasets[/{id}]`."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, File, Form, Response, UploadFile, status

from service import datasets
from service.deps import BlobStoreDep, MetadataStoreDep, SettingsDep, UserToken
from service.listing import DatasetQueryDep
from service.names import DATASET_NAME, schema_pattern
from service.openapi import problems
from service.ownership import owned_dataset, owner_filter
from service.schemas import DatasetOut, DatasetPage

router = APIRouter(tags=["datasets"])


@router.post("/datasets", status_code=status.HTTP_201_CREATED)
def upload_dataset(
    file: Annotated[
        UploadFile,
        File(
            description="CSV with columns frame,agent_id,x,y[,role]: frame any clock reading "
            "(t = frame / fps), agent_id any label"
        ),
    ],
    name: Annotated[
        str,
        Form(
            description="letters, digits, spaces, '_', '-' or '.'; no '..'",
            json_schema_extra=schema_pattern(DATASET_NAME),
        ),
    ],
    fps: Annotated[
        float,
        Form(
            description="readings of the `frame` column per second: the frame rate, or 1 for "
            "timestamps in seconds (422 `invalid_fps` unless positive)",
            json_schema_extra={"exclusiveMinimum": 0},
        ),
    ],
    response: Response,
    store: MetadataStoreDep,
    blobs: BlobStoreDep,
    settings: SettingsDep,
    token: UserToken,
) -> DatasetOut:
    """Register a target recording; answers the samples per time split."""
    record = datasets.register_dataset(
        store,
        blobs,
        file.file.read(settings.max_upload_bytes + 1),
        name=name,
        fps=fps,
        filename=file.filename,
        max_bytes=settings.max_upload_bytes,
        owner_id=token.id,
    )
    response.headers["Location"] = f"/datasets/{record.id}"
    return DatasetOut.of(record)


@router.get("/datasets")
def list_datasets(query: DatasetQueryDep, store: MetadataStoreDep, token: UserToken) -> DatasetPage:
    """The caller's target recordings (an admin's: all), optionally of one name."""
    owned = query.model_copy(update={"owner_id": owner_filter(token)})
    return DatasetPage.of(store.list_datasets(owned))


@router.get("/datasets/{dataset_id}", responses=problems(404))
def get_dataset(dataset_id: str, store: MetadataStoreDep, token: UserToken) -> DatasetOut:
    """One of the caller's recordings (404 for anyone else's, unless an admin asks)."""
    return DatasetOut.of(owned_dataset(store, token, dataset_id))
