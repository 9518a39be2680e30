"""Liveness says the process answers; readiness says it can do its work right now."""

from __future__ import annotations

from service.errors import ServiceError
from service.stores.blobs import BlobStore
from service.stores.metadata import MetadataStore


class NotReadyError(ServiceError):
    code = "not_ready"


def readiness(store: MetadataStore, blobs: BlobStore, upgrade_command: str) -> dict[str, str]:
    """Database reachable, schema at head, blob store writable; else NotReadyError naming why."""
    try:
        store.ping()
    except Exception as exc:  # any driver error means the same thing here: not reachable
        raise NotReadyError(f"database unreachable: {type(exc).__name__}") from exc
    try:
        store.verify_schema(upgrade_command)
    except ServiceError as exc:
        raise NotReadyError(exc.message) from exc
    try:
        blobs.check_writable()
    except OSError as exc:
        raise NotReadyError(f"blob store not writable: {exc.strerror or exc}") from exc
    return {"database": "ok", "schema": "ok", "blobs": "ok"}
