"""Domains: named sets of recordings with train / val / test splits, cached as samples.

- `ethucy-wo-<scene>`: a leave-one-scene-out source (the Social-GAN folder `<scene>`):
  train = the other scenes' train files; their val files are each cut in time into val
  (first half) and test (second half). The held-out scene is not in it at all, so the
  set can serve as a source for that scene.
- `<scene>` (eth, hotel, univ, zara1, zara2): a single scene as a target; each of its
  recordings is cut in time into train / val / test (60 / 20 / 20 % of its steps).
- `thor`: both THÖR runs, each cut in time like a scene target.
- `crowdnav`: the generated ORCA episodes, split by episode (80 / 10 / 10 %).

Time cuts slice the 0.4 s grid before windows are built, so no window crosses a split
boundary. A domain whose files include any of a target's files is never its source.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np
import platformdirs

from immp_core.data.crowdnav import read_crowdnav
from immp_core.data.readers.ethucy import read_ethucy
from immp_core.data.readers.thor import read_thor
from immp_core.data.samples import SampleSet, build_samples
from immp_core.data.tracks import GridTracks, Tracks, to_grid
from immp_core.errors import DataNotFoundError, UnknownNameError

SPLITS = ("train", "val", "test")
TIME_FRACTIONS = (0.6, 0.2, 0.2)
EPISODE_FRACTIONS = (0.8, 0.1, 0.1)
HELD_OUT_FRACTIONS = (0.0, 0.5, 0.5)  # a source's val files -> (unused, val, test)
SCENES = ("eth", "hotel", "univ", "zara1", "zara2")
# Bump when the sample builder changes, so every cache entry is rebuilt
# (3: inputs from the observed grid estimate, no raw sample after the last instant).
SAMPLES_VERSION = "3"


# The repository's `data/` folder; an installed wheel has none, so it needs the variable.
CHECKOUT_DATA = Path(__file__).resolve().parents[2] / "data"
TRAJECTORY_DATA_VARIABLE = "IMMP_TRAJECTORY_DATA"
CACHE_VARIABLE = "IMMP_CACHE_DIR"


def data_root() -> Path:
    """The trajectory data folder: IMMP_TRAJECTORY_DATA, else the source checkout's `data/`."""
    override = os.environ.get(TRAJECTORY_DATA_VARIABLE)
    if override:
        return Path(override)
    if not CHECKOUT_DATA.is_dir():
        raise DataNotFoundError(
            f"no trajectory data: set {TRAJECTORY_DATA_VARIABLE} to a copy of the repository's "
            "data/ folder (an installed package does not carry it)"
        )
    return CHECKOUT_DATA


def cache_root() -> Path:
    """Where built samples are kept: IMMP_CACHE_DIR, else the user cache folder (XDG)."""
    override = os.environ.get(CACHE_VARIABLE)
    return Path(override) if override else Path(platformdirs.user_cache_dir("immp"))


@dataclass(frozen=True)
class Domain:
    """A domain: how to read its files and how to cut them into splits."""

    name: str
    kind: str  # "source" (leave-one-out set), "scene" (time-split target) or "episodes"
    files: dict[str, tuple[str, ...]]  # split -> files (relative to data_root), or "all"
    reader: Callable[[Path], list[Tracks]]

    def all_files(self) -> set[str]:
        return {f for files in self.files.values() for f in files}

    def recordings(self) -> set[str]:
        """Identities of the recordings it reads (a scene's train/val parts are that scene)."""
        return {
            Path(f).name.split(".")[0].removesuffix("_train").removesuffix("_val")
            for f in self.all_files()
        }


def _one(read: Callable[[Path], Tracks]) -> Callable[[Path], list[Tracks]]:
    return lambda path: [read(path)]


@cache
def _manifest() -> dict[str, dict[str, list[str]]]:
    with (data_root() / "eth_ucy" / "manifest.json").open() as handle:
        folders: dict[str, dict[str, list[str]]] = json.load(handle)["folders"]
    return folders


def _ethucy(files: Sequence[str]) -> tuple[str, ...]:
    return tuple(f"eth_ucy/files/{name}" for name in files)


@cache
def _registry() -> dict[str, Domain]:
    domains: dict[str, Domain] = {}
    for scene in SCENES:
        folder = _manifest()[scene]
        domains[f"ethucy-wo-{scene}"] = Domain(
            f"ethucy-wo-{scene}",
            "source",
            {"train": _ethucy(folder["train"]), "held_out": _ethucy(folder["val"])},
            _one(read_ethucy),
        )
        domains[scene] = Domain(scene, "scene", {"all": _ethucy(folder["test"])}, _one(read_ethucy))
    domains["thor"] = Domain(
        "thor",
        "scene",
        {"all": ("thor/thor1/exp-1-run-2.csv", "thor/thor3/exp-3-run-2.csv")},
        _one(read_thor),
    )
    domains["crowdnav"] = Domain(
        "crowdnav", "episodes", {"all": ("crowdnav/episodes.csv.gz",)}, read_crowdnav
    )
    return domains


def domain_names() -> list[str]:
    return list(_registry())


def get_domain(name: str) -> Domain:
    registry = _registry()
    if name not in registry:
        raise UnknownNameError(f"unknown domain '{name}' (known: {', '.join(registry)})")
    return registry[name]


def shares_recordings(name: str, target: str) -> bool:
    """Whether domain `name` reads any recording that `target` reads."""
    return bool(get_domain(name).recordings() & get_domain(target).recordings())


def sources_for(target: str) -> list[str]:
    """Every leave-one-out set or other domain that shares no recording with `target`."""
    return [
        d.name
        for d in _registry().values()
        if d.kind != "scene" or d.name == "thor"
        if d.name != target and not shares_recordings(d.name, target)
    ]


def split_grid(
    grid: GridTracks, fractions: Sequence[float] = TIME_FRACTIONS
) -> dict[str, GridTracks]:
    """Cut one recording's clock into consecutive train / val / test spans."""
    bounds = np.floor(np.cumsum([0.0, *fractions]) * grid.num_steps + 1e-9).astype(int)
    bounds[-1] = grid.num_steps
    return {split: grid.slice_steps(bounds[i], bounds[i + 1]) for i, split in enumerate(SPLITS)}


def split_tracks(
    recordings: Sequence[Tracks], fractions: Sequence[float] = TIME_FRACTIONS
) -> dict[str, SampleSet]:
    """Samples of each split of recordings cut in time (uploaded targets use this)."""
    spans: dict[str, list[GridTracks]] = {split: [] for split in SPLITS}
    for tracks in recordings:
        for split, span in split_grid(to_grid(tracks), fractions).items():
            spans[split].append(span)
    return {split: build_samples(spans[split]) for split in SPLITS}


def _split_episodes(episodes: Sequence[Tracks]) -> dict[str, SampleSet]:
    bounds = np.floor(np.cumsum([0.0, *EPISODE_FRACTIONS]) * len(episodes) + 1e-9).astype(int)
    bounds[-1] = len(episodes)
    return {
        split: build_samples([to_grid(t) for t in episodes[bounds[i] : bounds[i + 1]]])
        for i, split in enumerate(SPLITS)
    }


def _build(domain: Domain) -> dict[str, SampleSet]:
    root = data_root()
    if domain.kind == "source":
        train = [to_grid(t) for f in domain.files["train"] for t in domain.reader(root / f)]
        held_out = [t for f in domain.files["held_out"] for t in domain.reader(root / f)]
        halves = split_tracks(held_out, HELD_OUT_FRACTIONS)
        return {"train": build_samples(train), "val": halves["val"], "test": halves["test"]}
    recordings = [t for f in domain.files["all"] for t in domain.reader(root / f)]
    if domain.kind == "episodes":
        return _split_episodes(recordings)
    return split_tracks(recordings)


def _cache_key(domain: Domain) -> str:
    digest = hashlib.sha256(f"{SAMPLES_VERSION}|{domain.name}|{domain.kind}".encode())
    for split, files in sorted(domain.files.items()):
        for name in files:
            digest.update(f"|{split}:{name}:".encode())
            digest.update(hashlib.sha256((data_root() / name).read_bytes()).digest())
    return digest.hexdigest()[:16]


def load_domain(name: str, *, use_cache: bool = True) -> dict[str, SampleSet]:
    """All splits of a domain, from the on-disk cache when its raw files are unchanged."""
    return _load(name, SPLITS, use_cache=use_cache)


def load_split(name: str, split: str) -> SampleSet:
    """One split; from the cache only that split's arrays are read."""
    if split not in SPLITS:
        raise UnknownNameError(f"unknown split '{split}' (known: {', '.join(SPLITS)})")
    return _load(name, (split,))[split]


def _load(name: str, wanted: Sequence[str], *, use_cache: bool = True) -> dict[str, SampleSet]:
    domain = get_domain(name)
    path = cache_root() / "samples" / f"{name}-{_cache_key(domain)}.npz"
    if use_cache and path.exists():
        with np.load(path) as stored:
            return {
                split: SampleSet.from_arrays(
                    {
                        k.split("/", 1)[1]: stored[k]
                        for k in stored.files
                        if k.startswith(split + "/")
                    }
                )
                for split in wanted
            }
    splits = _build(domain)
    if use_cache:
        path.parent.mkdir(parents=True, exist_ok=True)
        for stale in path.parent.glob(f"{name}-*.npz"):
            stale.unlink()
        arrays = {
            f"{split}/{key}": value
            for split, samples in splits.items()
            for key, value in samples.to_arrays().items()
        }
        # A private temporary name, then an atomic rename: concurrent builders never
        # read a half-written cache entry.
        handle, temporary = tempfile.mkstemp(dir=path.parent, suffix=".partial")
        with os.fdopen(handle, "wb") as stream:
            np.savez(stream, **arrays)  # type: ignore[arg-type]  # numpy's stub types **kwds too narrowly
        Path(temporary).replace(path)
    return {split: splits[split] for split in wanted}
