"""The domain registry: splits, the source rule, the on-disk cache and its invalidation."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from immp_core.data import domains
from immp_core.data.domains import SPLITS, domain_names, load_domain, sources_for, split_tracks
from immp_core.data.tracks import Tracks
from immp_core.errors import DataNotFoundError, UnknownNameError


def test_registry_names_every_shipped_domain() -> None:
    expected = (
        {f"ethucy-wo-{s}" for s in domains.SCENES} | set(domains.SCENES) | {"thor", "crowdnav"}
    )
    assert set(domain_names()) == expected


def test_a_domain_holding_target_data_is_never_its_source() -> None:
    # Every leave-one-out set except "w/o zara2" contains crowds_zara02.
    assert set(sources_for("zara2")) == {"ethucy-wo-zara2", "thor", "crowdnav"}
    assert set(sources_for("thor")) == {f"ethucy-wo-{s}" for s in domains.SCENES} | {"crowdnav"}
    with pytest.raises(UnknownNameError, match="unknown domain"):
        sources_for("atlantis")


def test_time_split_keeps_every_window_inside_its_split() -> None:
    # One walker for 100 steps: cut 60/20/20 gives 41 + 1 + 1 windows; a window across a cut
    # would make these counts larger.
    steps = np.arange(100)
    tracks = Tracks(np.ones(100, np.int64), steps * 0.4, steps * 0.5, np.zeros(100))
    splits = split_tracks([tracks])
    assert {s: len(v) for s, v in splits.items()} == {"train": 41, "val": 1, "test": 1}
    # The val window starts at step 60 of the recording's clock, i.e. step 0 of its span.
    assert splits["val"].ego_past[0, 0, 0] == pytest.approx(-3.5)


@pytest.fixture
def private_data(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A copy of the THÖR files and the ETH-UCY manifest in a data root of its own."""
    root = tmp_path / "data"
    (root / "eth_ucy").mkdir(parents=True)
    shutil.copy(domains.data_root() / "eth_ucy" / "manifest.json", root / "eth_ucy")
    shutil.copytree(domains.data_root() / "thor", root / "thor")
    monkeypatch.setenv("IMMP_TRAJECTORY_DATA", str(root))
    monkeypatch.setenv("IMMP_CACHE_DIR", str(tmp_path / "cache"))
    domains._registry.cache_clear()
    domains._manifest.cache_clear()
    yield root
    domains._registry.cache_clear()
    domains._manifest.cache_clear()


def test_thor_splits_are_cached_and_rebuilt_when_a_raw_file_changes(private_data: Path) -> None:
    first = load_domain("thor")
    assert all(len(first[s]) > 0 for s in SPLITS)
    cached = list((private_data.parent / "cache" / "samples").glob("thor-*.npz"))
    assert len(cached) == 1
    again = load_domain("thor")
    for split in SPLITS:
        np.testing.assert_array_equal(first[split].ego_future, again[split].ego_future)
        np.testing.assert_array_equal(first[split].neighbor_offsets, again[split].neighbor_offsets)
    # Drop the last third of run 1: the cache key changes, the old entry is replaced.
    run = private_data / "thor" / "thor1" / "exp-1-run-2.csv"
    lines = run.read_text().splitlines(keepends=True)
    run.chmod(0o644)
    run.write_text("".join(lines[: 2 * len(lines) // 3]))
    rebuilt = load_domain("thor")
    assert len(rebuilt["train"]) < len(first["train"])
    now_cached = list((private_data.parent / "cache" / "samples").glob("thor-*.npz"))
    assert len(now_cached) == 1 and now_cached != cached


def test_manifest_lists_existing_files_with_their_hashes() -> None:
    manifest = json.loads((domains.data_root() / "eth_ucy" / "manifest.json").read_text())
    for folder in manifest["folders"].values():
        for files in folder.values():
            for name in files:
                assert (domains.data_root() / "eth_ucy" / "files" / name).is_file()
                assert name in manifest["sha256"]


def test_roots_follow_their_variables_and_the_platform(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("IMMP_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    # Never inside the package (an installed wheel's site-packages), but the user cache.
    assert domains.cache_root() == tmp_path / "xdg" / "immp"
    monkeypatch.setenv("IMMP_TRAJECTORY_DATA", str(tmp_path / "copy"))
    assert domains.data_root() == tmp_path / "copy"
    # Without the variable, an installed package (no checkout data/ beside it) says what to set.
    monkeypatch.delenv("IMMP_TRAJECTORY_DATA")
    monkeypatch.setattr(domains, "CHECKOUT_DATA", tmp_path / "no-checkout" / "data")
    with pytest.raises(DataNotFoundError, match="IMMP_TRAJECTORY_DATA"):
        domains.data_root()
