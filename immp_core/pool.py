"""A checkpoint pool on disk: one shared theta_0, the per-domain members, a manifest.

Layout of a pool directory:
- `theta0.safetensors`: the initial weights every member was trained from,
- `<domain>-[<component>-]<selection>[-e<epoch>].safetensors`: one file per member
  (interval checkpoints carry their epoch, best-of selections do not; the component,
  the training stage that made the member, is named unless it is the last stage, so
  GameTheoretic forecaster members read `<domain>-forecaster-best_ade.safetensors`),
- `manifest.json`: one entry per file (path, architecture, component, domain,
  selection, epoch, metrics, sha256 of the file, state_sha256 of its tensors,
  theta0_sha256, aliases) and, for members pre-merging trained, `trained_with`: the
  thread count, OpenMP waits and device they trained under (`run_conditions.py`; a
  rebuild under others gives other members). Entries written before members had
  components lack the field (their members are all of the last stage; the file's own
  header names it).

Identical tensors are stored and counted once: when several roles of one training run
hold the same state (the best-ADE epoch is often also the best-FDE one and an interval
checkpoint), one file is written and the other roles are listed as its `aliases`
(domain, selection, epoch, metrics); `load_pool` matches a selection through them and
returns each distinct state once.

A pool may hold several domains, all sharing the one theta_0; anything trained from a
different theta_0 is refused, because its task vector would be meaningless.
Writers are not safe against two processes updating the same pool at once.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from immp_core.checkpoints import (
    Checkpoint,
    checkpoint_to_bytes,
    load_checkpoint,
    save_checkpoint,
    state_sha256,
)
from immp_core.errors import CheckpointError, IncompatibleCheckpointsError
from immp_core.models.registry import architecture_class

THETA0_FILE = "theta0.safetensors"
MANIFEST_FILE = "manifest.json"
MANIFEST_VERSION = 1


@dataclass
class Pool:
    """theta_0 and the member checkpoints, all trained from it."""

    theta0: Checkpoint
    members: list[Checkpoint]

    @property
    def theta0_sha256(self) -> str:
        return self.theta0.meta.theta0_sha256

    def last_stage_members(self) -> list[Checkpoint]:
        """The members of the backbone's last training stage: the ones that plan."""
        return [m for m in self.members if m.meta.component == self.last_stage]

    def earlier_stage_members(self) -> list[Checkpoint]:
        """Members of an earlier stage (GameTheoretic forecaster checkpoints)."""
        return [m for m in self.members if m.meta.component != self.last_stage]

    @property
    def last_stage(self) -> str:
        return architecture_class(self.theta0.architecture).stages[-1]


def member_filename(ckpt: Checkpoint) -> str:
    meta = ckpt.meta
    suffix = f"-e{meta.epoch}" if meta.selection == "epoch" else ""
    last_stage = architecture_class(ckpt.architecture).stages[-1]
    component = "" if meta.component == last_stage else f"{meta.component}-"
    return f"{meta.domain}-{component}{meta.selection}{suffix}.safetensors"


def read_manifest(pool_dir: str | Path) -> dict[str, Any]:
    """The pool's manifest, or an empty one for a directory that holds no pool yet."""
    path = Path(pool_dir) / MANIFEST_FILE
    if not path.exists():
        return {
            "version": MANIFEST_VERSION,
            "architecture": None,
            "theta0_sha256": None,
            "entries": [],
        }
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{path}: manifest is not valid JSON: {exc}") from exc
    if not isinstance(manifest, dict) or manifest.get("version") != MANIFEST_VERSION:
        raise CheckpointError(f"{path}: not a version {MANIFEST_VERSION} pool manifest")
    return manifest


def write_theta0(pool_dir: str | Path, theta0: Checkpoint) -> Path:
    """Put theta_0 in the pool; if the pool already has one, it must be byte-identical."""
    pool_dir = Path(pool_dir)
    path = pool_dir / THETA0_FILE
    if theta0.meta.selection != "init" or state_sha256(theta0.state) != theta0.meta.theta0_sha256:
        raise CheckpointError(
            "theta_0 must be an 'init' checkpoint whose theta0_sha256 is the hash of its own state"
        )
    data = checkpoint_to_bytes(theta0)
    if path.exists():
        if path.read_bytes() != data:
            existing = load_checkpoint(path)
            raise IncompatibleCheckpointsError(
                f"{path} holds theta_0 {existing.meta.theta0_sha256[:12]} "
                f"({existing.architecture}), not {theta0.meta.theta0_sha256[:12]} "
                f"({theta0.architecture}): use the same architecture, config and seed, "
                "or another pool directory"
            )
    else:
        save_checkpoint(path, theta0)
    digest = hashlib.sha256(data).hexdigest()
    written = [_Written(path, digest, theta0.meta.theta0_sha256, theta0, [])]
    _record(pool_dir, theta0, written, trained_with=None)
    return path


def add_members(
    pool_dir: str | Path,
    members: Iterable[Checkpoint],
    *,
    trained_with: Mapping[str, Any] | None = None,
) -> list[Path]:
    """Write members into a pool that has its theta_0; one file per distinct state.

    A member whose tensors equal an earlier one's becomes an alias of it. Roles given
    again replace their old entries (a domain pre-merged anew). `trained_with` (the run's
    `run_conditions`) goes into each entry written.
    """
    pool_dir = Path(pool_dir)
    theta0 = _load_theta0(pool_dir)
    members = list(members)
    for ckpt in members:
        _check_compatible(theta0, ckpt)
    distinct: dict[str, tuple[Checkpoint, list[Checkpoint]]] = {}
    for ckpt in members:
        distinct.setdefault(state_sha256(ckpt.state), (ckpt, []))[1].append(ckpt)
    written = []
    for state_hash, (ckpt, same) in distinct.items():
        path = pool_dir / member_filename(ckpt)
        written.append(_Written(path, save_checkpoint(path, ckpt), state_hash, ckpt, same[1:]))
    _record(pool_dir, theta0, written, trained_with)
    return [entry.path for entry in written]


def write_pool(
    pool_dir: str | Path, theta0: Checkpoint, members: Iterable[Checkpoint]
) -> list[Path]:
    """theta_0 and members into `pool_dir`; returns every file written, theta_0 first."""
    return [write_theta0(pool_dir, theta0), *add_members(pool_dir, members)]


def load_pool(
    pool_dir: str | Path,
    domains: Sequence[str] | None = None,
    selections: Sequence[str] | None = None,
) -> Pool:
    """The pool's theta_0 and the members matching `domains` / `selections` (None: all).

    Each file is checked against its manifest sha256 and against the pool's theta_0.
    """
    pool_dir = Path(pool_dir)
    manifest = read_manifest(pool_dir)
    theta0 = _load_theta0(pool_dir)
    members: dict[str, Checkpoint] = {}
    for entry in manifest["entries"]:
        if entry["selection"] == "init":
            continue
        roles = [entry, *entry.get("aliases", [])]
        if domains is not None and not any(role["domain"] in domains for role in roles):
            continue
        if selections is not None and not any(role["selection"] in selections for role in roles):
            continue
        path = pool_dir / entry["path"]
        data = path.read_bytes() if path.is_file() else b""
        if hashlib.sha256(data).hexdigest() != entry["sha256"]:
            raise CheckpointError(f"{path}: missing or changed since the manifest was written")
        ckpt = load_checkpoint(data)
        _check_compatible(theta0, ckpt)
        # Pools written before aliases existed may hold one state in several files.
        members.setdefault(state_sha256(ckpt.state), ckpt)
    return Pool(theta0, list(members.values()))


def _load_theta0(pool_dir: Path) -> Checkpoint:
    path = pool_dir / THETA0_FILE
    if not path.is_file():
        raise CheckpointError(f"{pool_dir}: not a pool (no {THETA0_FILE})")
    return load_checkpoint(path)


def _check_compatible(theta0: Checkpoint, ckpt: Checkpoint) -> None:
    if (
        ckpt.architecture != theta0.architecture
        or ckpt.meta.theta0_sha256 != theta0.meta.theta0_sha256
    ):
        raise IncompatibleCheckpointsError(
            f"checkpoint {ckpt.meta.domain}/{ckpt.meta.selection} ({ckpt.architecture}, theta_0 "
            f"{ckpt.meta.theta0_sha256[:12]}) was not trained from this pool's theta_0 "
            f"({theta0.architecture}, {theta0.meta.theta0_sha256[:12]})"
        )


@dataclass(frozen=True)
class _Written:
    """One file just written: its checkpoint and the other roles that share its tensors."""

    path: Path
    sha256: str
    state_sha256: str
    checkpoint: Checkpoint
    aliases: list[Checkpoint]


def _role(ckpt: Checkpoint) -> dict[str, Any]:
    meta = ckpt.meta
    return {
        "component": meta.component,
        "domain": meta.domain,
        "selection": meta.selection,
        "epoch": meta.epoch,
        "metrics": meta.metrics,
    }


def _role_key(role: dict[str, Any], last_stage: str) -> tuple[str, str, str, int | None]:
    """What a role is one of: a stage's best-of selection for a domain, or one epoch of it.

    Roles written before components were recorded are of the last stage.
    """
    epoch = role["epoch"] if role["selection"] == "epoch" else None
    return (role.get("component", last_stage), role["domain"], role["selection"], epoch)


def _record(
    pool_dir: Path,
    theta0: Checkpoint,
    written: list[_Written],
    trained_with: Mapping[str, Any] | None,
) -> None:
    """Add or replace the manifest entries of `written`; older entries of its roles go."""
    manifest = read_manifest(pool_dir)
    manifest["architecture"] = theta0.architecture
    manifest["theta0_sha256"] = theta0.meta.theta0_sha256
    last_stage = architecture_class(theta0.architecture).stages[-1]
    new_roles = {
        _role_key(_role(ckpt), last_stage)
        for entry in written
        for ckpt in [entry.checkpoint, *entry.aliases]
    }
    new_paths = {entry.path.name for entry in written}
    entries = {}
    for entry in manifest["entries"]:
        if entry["path"] in new_paths:
            continue  # rewritten below
        roles = [entry, *entry.get("aliases", [])]
        if any(_role_key(role, last_stage) in new_roles for role in roles):
            (pool_dir / entry["path"]).unlink(missing_ok=True)
            continue
        entries[entry["path"]] = entry
    for item in written:
        ckpt = item.checkpoint
        entries[item.path.name] = {
            "path": item.path.name,
            "architecture": ckpt.architecture,
            **_role(ckpt),
            "sha256": item.sha256,
            "state_sha256": item.state_sha256,
            "theta0_sha256": ckpt.meta.theta0_sha256,
            "aliases": [_role(alias) for alias in item.aliases],
            **({} if trained_with is None else {"trained_with": dict(trained_with)}),
        }
    # theta_0 first, then by file name, so the manifest does not depend on write order.
    manifest["entries"] = sorted(
        entries.values(), key=lambda e: (e["path"] != THETA0_FILE, e["path"])
    )
    text = json.dumps(manifest, indent=2, sort_keys=True) + "\n"
    fd, tmp = tempfile.mkstemp(dir=pool_dir, prefix=f".{MANIFEST_FILE}.", suffix=".tmp")
    with os.fdopen(fd, "w") as handle:
        handle.write(text)
    os.replace(tmp, pool_dir / MANIFEST_FILE)
