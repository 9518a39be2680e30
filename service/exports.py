"""Merged models as files a robot can use without the service: safetensors or TorchScript."""

from __future__ import annotations

from immp_core.checkpoints import load_checkpoint
from immp_core.export import to_torchscript
from service.stores.blobs import BlobStore
from service.stores.metadata import MetadataStore
from service.stores.records import ModelRecord


def export_model(
    store: MetadataStore, blobs: BlobStore, model: ModelRecord, file_format: str
) -> tuple[bytes, str]:
    """The file's bytes and its download name (`<model id>.safetensors` or `.pt`)."""
    checkpoint = store.get_checkpoint(model.checkpoint_id)
    data = blobs.get(checkpoint.blob_key)
    if file_format == "safetensors":
        return data, f"{model.id}.safetensors"
    return to_torchscript(load_checkpoint(data).build_model()), f"{model.id}.torchscript.pt"
