"""Target uploads: CSV cut from the shipped ETH-UCY files, split in time like the core does."""

from __future__ import annotations

import hashlib
from pathlib import Path

from immp_core.data.domains import split_tracks
from immp_core.data.readers import read_thor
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


def test_a_recording_on_its_own_clock_with_text_labels_uploads_as_it_reads(service_env) -> None:
    # A real THÖR run as its tracker wrote it: raw timestamps in seconds (fps 1), agents
    # under text labels. The server counts what the THÖR reader gives the raw file.
    run = Path(__file__).resolve().parents[2] / "data" / "thor" / "thor1" / "exp-1-run-2.csv"
    raw = read_thor(run)
    rows = [
        f"{float(t)!r},person-{agent},{float(x)!r},{float(y)!r}"
        for t, agent, x, y in zip(raw.t, raw.agent_id, raw.x, raw.y, strict=True)
    ]
    table = ("frame,agent_id,x,y\n" + "\n".join(rows) + "\n").encode()
    expected = {k: len(v) for k, v in split_tracks([raw]).items()}
    assert min(expected.values()) > 0
    r = service_env.http.post(
        "/datasets",
        headers=service_env.auth(),
        files={"file": ("thor-seconds.csv", table)},
        data={"name": "thor seconds", "fps": "1"},
    )
    assert r.status_code == 201, r.text
    assert r.json()["splits"] == expected
