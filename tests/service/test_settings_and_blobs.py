"""Settings defaults and production refusals; the file blob store's guarantees."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from service.errors import InsecureSettingsError, InvalidInputError
from service.settings import Settings
from service.stores.blobs import FileBlobStore, blob_store_for_url, sha256_hex


def test_defaults_live_in_the_state_dir(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    # The core's trajectory-data variable says nothing about where the service keeps state.
    monkeypatch.setenv("IMMP_TRAJECTORY_DATA", str(tmp_path / "trajectories"))
    monkeypatch.setenv("IMMP_DATA_DIR", str(tmp_path / "old-ambiguous-name"))
    settings = Settings()
    assert settings.state_dir == tmp_path / ".immp"
    assert settings.db_url == f"sqlite:///{tmp_path / '.immp' / 'immp.db'}"
    assert settings.blobs_url == f"file://{tmp_path / '.immp' / 'blobs'}"
    monkeypatch.setenv("IMMP_STATE_DIR", str(tmp_path / "elsewhere"))
    monkeypatch.setenv("IMMP_MAX_UPLOAD_BYTES", "1234")
    from_env = Settings()
    assert from_env.db_url == f"sqlite:///{tmp_path / 'elsewhere' / 'immp.db'}"
    assert from_env.max_upload_bytes == 1234


@pytest.mark.parametrize(
    ("env", "refused"),
    [
        ({"IMMP_DATABASE_URL": "postgresql+psycopg://immp:changeme@db/immp"}, True),
        ({"IMMP_BOOTSTRAP_ADMIN_TOKEN": "changeme"}, True),
        ({"IMMP_BOOTSTRAP_ADMIN_TOKEN": "short-but-not-placeholder"}, True),
        ({"IMMP_DATABASE_URL": "postgresql+psycopg://immp:Xk2-9fQ@db/immp"}, False),
        ({"IMMP_BOOTSTRAP_ADMIN_TOKEN": "immp_" + "q" * 40}, False),
    ],
)
def test_production_refuses_placeholder_secrets(monkeypatch, env, refused) -> None:
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    Settings().check_production()  # dev mode accepts anything
    monkeypatch.setenv("IMMP_MODE", "production")
    if refused:
        with pytest.raises(InsecureSettingsError):
            Settings().check_production()
    else:
        Settings().check_production()


def test_put_is_content_addressed_idempotent_and_leaves_no_temp_file(tmp_path: Path) -> None:
    store = blob_store_for_url(f"file://{tmp_path / 'blobs'}")
    key = store.put(b"abc")
    assert key == sha256_hex(b"abc")
    path = tmp_path / "blobs" / key[:2] / key
    inode = os.stat(path).st_ino
    # The second put writes nothing (same file, not a rename over it); it only touches it.
    assert store.put(b"abc") == key and os.stat(path).st_ino == inode
    assert [p.name for p in (tmp_path / "blobs").rglob("*") if p.is_file()] == [key]
    assert store.get(key) == b"abc" and list(store.keys()) == [key]
    store.delete(key)
    assert not store.exists(key)


def test_sweep_removes_only_unreferenced_blobs_older_than_the_grace(tmp_path: Path) -> None:
    store = FileBlobStore(tmp_path)
    keep, drop, young = store.put(b"keep"), store.put(b"drop"), store.put(b"in flight")
    (tmp_path / keep[:2] / ".tmp-feedbeef").write_bytes(b"partial")
    (tmp_path / keep[:2] / ".tmp-0badcafe").write_bytes(b"another replica, still writing")
    two_hours_ago = time.time() - 7200
    for old in (keep, drop):
        os.utime(tmp_path / old[:2] / old, (two_hours_ago, two_hours_ago))
    os.utime(tmp_path / keep[:2] / ".tmp-feedbeef", (two_hours_ago, two_hours_ago))
    removed = store.sweep({keep}, grace_seconds=3600)
    assert sorted(removed) == sorted([f"{drop[:2]}/{drop}", f"{keep[:2]}/.tmp-feedbeef"])
    assert sorted(store.keys()) == sorted([keep, young])
    # Putting old bytes again (a re-upload whose row is not written yet) restarts the grace.
    os.utime(tmp_path / young[:2] / young, (two_hours_ago, two_hours_ago))
    assert store.put(b"in flight") == young
    assert store.sweep({keep}, grace_seconds=3600) == []
    assert sorted(store.sweep(set(), grace_seconds=0)) == sorted(
        [f"{keep[:2]}/{keep}", f"{young[:2]}/{young}", f"{keep[:2]}/.tmp-0badcafe"]
    )


@pytest.mark.parametrize("key", ["../../etc/passwd", "ab", "A" * 64, "g" * 64])
def test_keys_other_than_sha256_hex_never_become_paths(tmp_path: Path, key: str) -> None:
    with pytest.raises(InvalidInputError):
        FileBlobStore(tmp_path).get(key)


def test_unknown_blob_scheme_is_refused() -> None:
    with pytest.raises(InvalidInputError, match="no blob store for scheme 's3'"):
        blob_store_for_url("s3://bucket/prefix")
