"""`/docs` needs no network, and what the service stores is its user's alone (0600/0700)."""

from __future__ import annotations

import re
import stat
from pathlib import Path

from service.stores.blobs import blob_store_for_url
from service.stores.sql import create_sql_engine


def test_docs_load_every_asset_from_the_server_itself(module_service_env) -> None:
    env = module_service_env
    page = env.http.get("/docs")
    assert page.status_code == 200 and "swagger-ui" in page.text
    assets = re.findall(r'(?:src|href)="([^"]+)"', page.text)
    assert assets, page.text
    for asset in assets:
        assert asset.startswith("/"), f"{asset} is not served by this server"
        assert env.http.get(asset).status_code == 200, asset
    assert "cdn." not in page.text
    assert env.http.get("/openapi.json").status_code == 200


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_the_database_and_blobs_are_owner_only(tmp_path: Path) -> None:
    db = tmp_path / "state" / "immp.db"
    engine = create_sql_engine(f"sqlite:///{db}")
    with engine.connect() as conn:
        conn.exec_driver_sql("CREATE TABLE t (x INTEGER)")
    engine.dispose()
    assert (mode(db), mode(db.parent)) == (0o600, 0o700)
    blobs = blob_store_for_url(f"file://{tmp_path / 'blobs'}")
    blobs.check_writable()
    key = blobs.put(b"private target data")
    blob = next(p for p in (tmp_path / "blobs").rglob("*") if p.name == key)
    assert (mode(blob), mode(blob.parent), mode(tmp_path / "blobs")) == (0o600, 0o700, 0o700)
