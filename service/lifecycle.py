"""What the service does before taking its first request."""

from __future__ import annotations

import logging

from service.auth import ensure_token
from service.settings import Settings
from service.stores.blobs import BlobStore
from service.stores.metadata import MetadataStore
from service.stores.records import Role

log = logging.getLogger("immp.service")


def sweep_blobs(store: MetadataStore, blobs: BlobStore, grace_seconds: float) -> list[str]:
    """Delete unfinished blob writes and blobs no row points at (left by a crash).

    Only those older than the grace period: another replica sharing the blob store may
    be between writing an upload's blob and its row right now.
    """
    removed = blobs.sweep(keep=store.referenced_blob_keys(), grace_seconds=grace_seconds)
    if removed:
        log.warning("startup sweep removed %d orphan blob file(s): %s", len(removed), removed)
    return removed


def start(settings: Settings, store: MetadataStore, blobs: BlobStore) -> None:
    """Refuse bad settings or an old schema, then clean up after any crash."""
    settings.check_production()
    store.verify_schema(settings.upgrade_command)
    sweep_blobs(store, blobs, settings.blob_sweep_grace_seconds)
    if settings.bootstrap_admin_token is not None:
        ensure_token(
            store, "bootstrap", Role.ADMIN, settings.bootstrap_admin_token.get_secret_value()
        )
