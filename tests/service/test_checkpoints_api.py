"""Checkpoint registry over real HTTP with real safetensors files of a tiny real backbone."""

from __future__ import annotations

import hashlib
from pathlib import Path

from immp_core.checkpoints import checkpoint_to_bytes, load_checkpoint, state_sha256


def test_register_theta0_and_member_then_download_the_same_bytes(
    service_env, tiny_models, upload_parts
) -> None:
    http, auth = service_env.http, service_env.auth()
    theta0_bytes = checkpoint_to_bytes(tiny_models.theta0)
    r = http.post("/checkpoints", headers=auth, **upload_parts(tiny_models.theta0))
    assert r.status_code == 201, r.text
    theta0 = r.json()
    assert theta0["sha256"] == hashlib.sha256(theta0_bytes).hexdigest()
    assert theta0["selection"] == "init" and theta0["size"] == len(theta0_bytes)
    assert r.headers["location"] == f"/checkpoints/{theta0['id']}"

    member = tiny_models.member("eth", "best_fde", epoch=7, seed=3)
    r = http.post("/checkpoints", headers=auth, **upload_parts(member))
    assert r.status_code == 201, r.text
    body = r.json()
    assert (body["domain"], body["selection"], body["epoch"]) == ("eth", "best_fde", 7)
    assert body["metrics"] == member.meta.metrics
    assert (
        body["theta0_sha256"] == theta0["theta0_sha256"] == state_sha256(tiny_models.theta0.state)
    )

    assert http.get(f"/checkpoints/{body['id']}", headers=auth).json() == body
    download = http.get(body["file_url"], headers=auth)
    assert download.status_code == 200
    assert download.content == checkpoint_to_bytes(member)
    restored = load_checkpoint(download.content)
    assert all((restored.state[k] == member.state[k]).all() for k in member.state)


def test_same_bytes_twice_answer_200_with_the_existing_row_and_one_blob(
    service_env, tiny_models, upload_parts
) -> None:
    http, auth = service_env.http, service_env.auth()
    first = http.post("/checkpoints", headers=auth, **upload_parts(tiny_models.theta0))
    again = http.post("/checkpoints", headers=auth, **upload_parts(tiny_models.theta0))
    assert (first.status_code, again.status_code) == (201, 200)
    assert again.json() == first.json()
    blob_root = Path(service_env.settings.blobs_url.removeprefix("file://"))
    blobs = [p for p in blob_root.rglob("*") if p.is_file()]
    assert [p.name for p in blobs] == [first.json()["sha256"]]
    # Content addressed: the file is named by the sha256 of its bytes, nothing user-given.
    assert hashlib.sha256(blobs[0].read_bytes()).hexdigest() == blobs[0].name
