"""The main job (`make run` -> `immp quickstart`): a quick pool, the service, where to look.

On first start it pre-merges a QUICK checkpoint pool from the shipped data (three source
domains, a few epochs on at most 1500 samples each, a smaller hidden size than the
paper's 64, so it takes a couple of minutes on two CPU cores), then registers it through
the service layer (the same checks as `POST /checkpoints`; known files are skipped) and
serves on 127.0.0.1 with the embedded SQLite file in the data directory.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

from immp_core.checkpoints import read_header
from immp_core.pool import read_manifest
from immp_core.pretrain import pretrain_domain
from service import schema
from service.auth import create_token
from service.checkpoints import register_checkpoint
from service.client import checkpoint_metadata, pool_files
from service.settings import Settings
from service.stores.blobs import BlobStore, blob_store_for_url
from service.stores.metadata import MetadataStore, metadata_store_for_url
from service.stores.records import Role
from service.stores.sql import create_sql_engine

QUICK_ARCHITECTURE = "gametheoretic"
QUICK_CONFIG = {"hidden": 32}
# Small ETH-UCY scenes: they share no recording with the demo's THÖR target.
QUICK_SOURCES = ("zara1", "hotel", "eth")
QUICK_EPOCHS = 3
QUICK_EPOCH_SAMPLES = 1500
POOL_FOLDER = "quick-pool"
TOKEN_FILE = "admin-token"


def build_quick_pool(pool_dir: Path) -> None:
    for domain in QUICK_SOURCES:
        pretrain_domain(
            QUICK_ARCHITECTURE,
            domain,
            pool_dir,
            epochs=QUICK_EPOCHS,
            interval=QUICK_EPOCHS,
            seed=0,
            config=QUICK_CONFIG,
            epoch_samples=QUICK_EPOCH_SAMPLES,
            device="cpu",
            progress=True,
        )


def register_pool(
    store: MetadataStore, blobs: BlobStore, pool_dir: Path, settings: Settings
) -> tuple[int, int]:
    """Register every file of a pool directory; (newly registered, already known)."""
    new = known = 0
    for path in pool_files(pool_dir):
        data = path.read_bytes()
        metadata = json.dumps(checkpoint_metadata(read_header(data)))
        _, created = register_checkpoint(
            store,
            blobs,
            data,
            metadata,
            filename=path.name,
            max_bytes=settings.max_upload_bytes,
            limits=settings.model_limits,
        )
        new, known = new + created, known + (not created)
    return new, known


def admin_token(store: MetadataStore, data_dir: Path) -> str:
    """The quickstart's admin token, kept (owner-only) in the data directory for `immp demo`."""
    path = data_dir / TOKEN_FILE
    if path.is_file():
        return path.read_text().strip()
    secret, _ = create_token(store, "quickstart", Role.ADMIN)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as handle:
        handle.write(secret + "\n")
    return secret


def quickstart(args: argparse.Namespace) -> int:
    import uvicorn

    from service.app import create_app

    overrides: dict[str, Any] = {} if args.state_dir is None else {"state_dir": args.state_dir}
    settings = Settings(**overrides)
    engine = create_sql_engine(settings.db_url)
    try:
        schema.upgrade(engine)
    finally:
        engine.dispose()
    pool_dir = settings.state_dir / POOL_FOLDER
    if not read_manifest(pool_dir)["entries"]:
        print(
            f"first start: pre-merging a quick '{QUICK_ARCHITECTURE}' pool from "
            f"{', '.join(QUICK_SOURCES)} into {pool_dir} (a couple of minutes)"
        )
        build_quick_pool(pool_dir)
    store = metadata_store_for_url(settings.db_url)
    blobs = blob_store_for_url(settings.blobs_url)
    new, known = register_pool(store, blobs, pool_dir, settings)
    admin_token(store, settings.state_dir)
    token_path = settings.state_dir / TOKEN_FILE
    url = f"http://{args.host}:{args.port}"
    # The secret stays in its owner-only file: stdout ends up in logs and terminals.
    print(
        f"\npool: {new} checkpoint(s) registered, {known} already known ({pool_dir})\n"
        f"database: {settings.db_url}\n"
        f"API docs: {url}/docs\n"
        f"admin token: in {token_path} (mode 0600)\n"
        f'pool listing: curl -H "Authorization: Bearer $(cat {token_path})" {url}/admin/pool\n'
        f"next, in another shell: .venv/bin/immp demo --url {url}\n",
        flush=True,
    )
    uvicorn.run(create_app(settings), host=args.host, port=args.port, log_level="info")
    return 0
