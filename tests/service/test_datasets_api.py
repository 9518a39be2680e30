"""Target uploads: CSV cut from the shipped ETH-UCY files, split in time like the core does."""

from __future__ import annotations

import hashlib

from immp_core.data.domains import split_tracks
from immp_core.data.readers.table import read_table

FPS = 25.0


def test_upload_reports_the_split_counts_the_core_computes(service_env, eth_table) -> None:
    table = eth_table(2000)
    expected = {k: len(v) for k, v in split_tracks([read_table(table, FPS, "hotel")]).items()}
    assert min(expected.values()) > 0
    r = service_env.http.post(
        "/datasets",
        headers=service_env.auth(),
        files={"file": ("hotel.csv", table)},
        data={"name": "hotel", "fps": str(FPS)},
    )
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["splits"] == expected
    assert body["sha256"] == hashlib.sha256(table).hexdigest()
    assert (body["name"], body["fps"]) == ("hotel", FPS)
    assert r.headers["location"] == f"/datasets/{body['id']}"
    fetched = service_env.http.get(f"/datasets/{body['id']}", headers=service_env.auth())
    assert fetched.json() == body
    blob = service_env.settings.state_dir / "blobs" / body["sha256"][:2] / body["sha256"]
    assert blob.read_bytes() == table
