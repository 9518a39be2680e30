"""The main job (`make run` -> `immp quickstart`): the default pool, the service, where to look.

On first start it pre-merges the DEFAULT checkpoint pool from the shipped data: DIPP (the
backbone whose merges did best in Table 1) on three disjoint sources that together hold
every shipped pedestrian recording (univ, the other four ETH-UCY scenes, CrowdNav's
robot episodes), each for the experiment budget's 12 epochs on its WHOLE train split,
keeping every 3rd epoch beside the best per metric. About 4 minutes on two quiet CPU
cores, with a progress bar per source (README, "The main job's pool": what this pool, a
pool of 6,000-window draws and the quick pool before them gave on the demo's target).
Then it registers the pool through the service layer (the same checks as `POST
/checkpoints`; known files are skipped) and serves on 127.0.0.1 with the embedded SQLite
file in the data directory. THÖR stays out of the pool: it is the demo's unseen target.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

from immp_core.checkpoints import read_header
from immp_core.experiment.budget import Budget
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

DEFAULT_POOL_ARCHITECTURE = "dipp"
# Disjoint sources, none holding a recording of the demo's THÖR target.
DEFAULT_POOL_SOURCES = ("univ", "ethucy-wo-univ", "crowdnav")
POOL_FOLDER = "default-pool"
TOKEN_FILE = "admin-token"


def build_default_pool(pool_dir: Path) -> None:
    budget = Budget()
    for domain in DEFAULT_POOL_SOURCES:
        pretrain_domain(
            DEFAULT_POOL_ARCHITECTURE,
            domain,
            pool_dir,
            epochs=budget.pretrain_epochs,
            interval=budget.pool_interval(DEFAULT_POOL_ARCHITECTURE),
            seed=0,
            batch_size=budget.batch_size,
            epoch_samples=None,  # the whole train split, every epoch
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
            f"first start: pre-merging the default '{DEFAULT_POOL_ARCHITECTURE}' pool from "
            f"{', '.join(DEFAULT_POOL_SOURCES)} into {pool_dir} (minutes)"
        )
        build_default_pool(pool_dir)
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
