"""Self-describing checkpoints and pools: real files, real (tiny) backbones, real THÖR data."""

from __future__ import annotations

import hashlib
import json
import os
import pickle
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save as safetensors_save

from immp_core.checkpoints import (
    Checkpoint,
    CheckpointMeta,
    checkpoint_to_bytes,
    inspect_checkpoint_bytes,
    load_checkpoint,
    read_header,
    save_checkpoint,
    state_sha256,
)
from immp_core.data.batch import collate
from immp_core.data.domains import load_split
from immp_core.errors import CheckpointError, IncompatibleCheckpointsError
from immp_core.pool import add_members, load_pool, read_manifest, write_pool
from immp_core.pretrain import initial_checkpoint

TINY = {"hidden": 8}


def trained_like(theta0: Checkpoint, domain: str, selection: str, epoch: int) -> Checkpoint:
    """A member: theta_0 moved by a seeded step, as a training run would move it."""
    generator = torch.Generator().manual_seed(epoch)
    state = {
        k: v + 0.01 * torch.randn(v.shape, generator=generator) for k, v in theta0.state.items()
    }
    meta = CheckpointMeta(
        "planner", domain, selection, epoch, {"ade": 0.5, "fde": 1.0}, theta0.meta.theta0_sha256
    )
    return Checkpoint(theta0.architecture, theta0.config, meta, state)


@pytest.fixture(scope="module")
def theta0() -> Checkpoint:
    return initial_checkpoint("gametheoretic", TINY, seed=0)


@pytest.fixture(scope="module")
def member(theta0: Checkpoint) -> Checkpoint:
    return trained_like(theta0, "thor", "best_ade", 3)


@pytest.fixture
def member_bytes(member: Checkpoint) -> bytes:
    return checkpoint_to_bytes(member)


def test_reload_from_file_alone_is_bit_identical(member: Checkpoint, tmp_path: Path) -> None:
    path = tmp_path / "m.safetensors"
    sha = save_checkpoint(path, member)
    assert sha == hashlib.sha256(path.read_bytes()).hexdigest()
    loaded = load_checkpoint(path)
    assert loaded.architecture == "gametheoretic" and loaded.config == member.config
    assert loaded.config["hidden"] == 8
    assert loaded.meta == member.meta
    assert sorted(loaded.state) == sorted(member.state)
    for name, tensor in member.state.items():
        assert loaded.state[name].dtype == tensor.dtype
        assert torch.equal(loaded.state[name], tensor), name
    assert state_sha256(loaded.state) == state_sha256(member.state)
    assert checkpoint_to_bytes(loaded) == path.read_bytes()
    # The rebuilt planner plans exactly like one carrying the original state.
    samples = load_split("thor", "val")
    batch = collate(samples, torch.arange(16).numpy())
    original = loaded.build_model()
    original.load_state_dict(member.state)
    with torch.no_grad():
        assert torch.equal(loaded.build_model()(batch), original(batch))


def test_file_is_plain_safetensors_with_readable_header(member: Checkpoint, tmp_path: Path) -> None:
    path = tmp_path / "m.safetensors"
    save_checkpoint(path, member)
    with safe_open(str(path), framework="pt") as handle:
        metadata = handle.metadata()
        name = next(iter(member.state))
        assert torch.equal(handle.get_tensor(name), member.state[name])
    assert metadata["architecture"] == "gametheoretic"
    assert json.loads(metadata["config"]) == member.config
    meta = json.loads(metadata["meta"])
    assert meta["selection"] == "best_ade" and meta["theta0_sha256"] == member.meta.theta0_sha256


def test_building_does_not_disturb_the_callers_rng(member: Checkpoint) -> None:
    torch.manual_seed(5)
    expected = torch.rand(3)
    torch.manual_seed(5)
    member.build_model()
    load_checkpoint(checkpoint_to_bytes(member))
    assert torch.equal(torch.rand(3), expected)


def test_state_sha256_sees_values_dtypes_and_names(theta0: Checkpoint) -> None:
    base = state_sha256(theta0.state)
    assert state_sha256(dict(reversed(list(theta0.state.items())))) == base
    name = next(iter(theta0.state))
    changed = dict(theta0.state)
    changed[name] = changed[name].clone()
    changed[name].view(-1)[0] += 1e-6
    assert state_sha256(changed) != base
    changed[name] = theta0.state[name].double()
    assert state_sha256(changed) != base
    renamed = {("x" + k if k == name else k): v for k, v in theta0.state.items()}
    assert state_sha256(renamed) != base


def test_inspect_bytes_validates_and_limits_size(member_bytes: bytes) -> None:
    header = inspect_checkpoint_bytes(member_bytes, max_bytes=len(member_bytes))
    assert header.sha256 == hashlib.sha256(member_bytes).hexdigest()
    assert header.meta.domain == "thor" and header.size == len(member_bytes)
    assert read_header(member_bytes) == header
    with pytest.raises(CheckpointError, match="limit"):
        inspect_checkpoint_bytes(member_bytes, max_bytes=len(member_bytes) - 1)


@pytest.mark.parametrize("keep", [0, 5, 8, 100, -1])
def test_truncated_file_is_refused(member_bytes: bytes, keep: int) -> None:
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(member_bytes[:keep])
    assert info.value.code == "invalid_checkpoint"


def test_corrupt_header_is_refused(member_bytes: bytes) -> None:
    corrupt = bytearray(member_bytes)
    corrupt[8:12] = b"\xff\xfe{{"
    with pytest.raises(CheckpointError, match="JSON"):
        load_checkpoint(bytes(corrupt))
    huge_prefix = (10**12).to_bytes(8, "little") + member_bytes[8:]
    with pytest.raises(CheckpointError, match="truncated"):
        load_checkpoint(huge_prefix)


class _Exploit:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (os.system, (f"touch {self.marker}",))


def test_pickles_are_never_unpickled(tmp_path: Path, theta0: Checkpoint) -> None:
    marker = tmp_path / "ran"
    raw = tmp_path / "evil.pkl"
    raw.write_bytes(pickle.dumps(_Exploit(marker)))
    zipped = tmp_path / "evil.pt"
    torch.save({"state": theta0.state, "x": _Exploit(marker)}, zipped)
    for path in (raw, zipped):
        with pytest.raises(CheckpointError, match="pickle"):
            load_checkpoint(path)
    assert not marker.exists()


def test_header_length_starting_like_a_pickle_still_loads(theta0: Checkpoint) -> None:
    # A header of 128 + 256k bytes makes the file's first byte 0x80, a pickle's opcode.
    for length in range(1, 300):
        ckpt = trained_like(theta0, "d" * length, "best_ade", 1)
        data = checkpoint_to_bytes(ckpt)
        if data[:1] == b"\x80":
            assert load_checkpoint(data).meta.domain == "d" * length
            return
    pytest.fail("no domain length gave a header starting with 0x80")


def test_safetensors_without_immp_header_is_refused(theta0: Checkpoint) -> None:
    with pytest.raises(CheckpointError, match="__metadata__"):
        load_checkpoint(safetensors_save(theta0.state))
    with pytest.raises(CheckpointError, match="not an IMMP checkpoint"):
        load_checkpoint(safetensors_save(theta0.state, metadata={"architecture": "x"}))


def _variant(member: Checkpoint, **changes: object) -> bytes:
    fields = {
        "architecture": member.architecture,
        "config": member.config,
        "meta": member.meta,
        "state": dict(member.state),
    }
    fields.update(changes)
    return checkpoint_to_bytes(Checkpoint(**fields))  # type: ignore[arg-type]


def test_wrong_tensors_are_refused(member: Checkpoint) -> None:
    name = sorted(member.state)[0]
    wrong_shape = dict(member.state)
    wrong_shape[name] = wrong_shape[name].flatten()[:-1].clone()
    with pytest.raises(CheckpointError, match=name.replace(".", r"\.")):
        load_checkpoint(_variant(member, state=wrong_shape))
    missing = {k: v for k, v in member.state.items() if k != name}
    with pytest.raises(CheckpointError, match="missing"):
        load_checkpoint(_variant(member, state=missing))
    extra = {**member.state, "extra.weight": torch.zeros(2)}
    with pytest.raises(CheckpointError, match="unexpected"):
        load_checkpoint(_variant(member, state=extra))
    wrong_dtype = {**member.state, name: member.state[name].double()}
    with pytest.raises(CheckpointError, match="F64"):
        load_checkpoint(_variant(member, state=wrong_dtype))


def test_non_finite_values_are_refused(member: Checkpoint) -> None:
    for bad in (float("nan"), float("inf")):
        name = sorted(member.state)[-1]
        state = {**member.state, name: member.state[name].clone()}
        state[name].view(-1)[0] = bad
        with pytest.raises(CheckpointError, match="NaN or infinite"):
            load_checkpoint(_variant(member, state=state))


def test_unknown_architecture_and_bad_config_are_refused(member: Checkpoint) -> None:
    with pytest.raises(CheckpointError, match="unknown architecture 'no-such-planner'"):
        load_checkpoint(_variant(member, architecture="no-such-planner"))
    with pytest.raises(CheckpointError, match="config"):
        load_checkpoint(_variant(member, config={**member.config, "bogus": 1}))
    # A config the architecture accepts but whose shapes differ from the stored tensors.
    with pytest.raises(CheckpointError, match="the architecture has"):
        load_checkpoint(_variant(member, config={**member.config, "hidden": 16}))


def test_bad_meta_is_refused(member: Checkpoint, theta0: Checkpoint) -> None:
    meta = member.meta
    sha = meta.theta0_sha256
    bad = [
        (CheckpointMeta(meta.component, meta.domain, "best_loss", 1, {}, sha), "'selection'"),
        (CheckpointMeta("decoder", meta.domain, meta.selection, 1, {}, sha), "'component'"),
        (CheckpointMeta(meta.component, meta.domain, meta.selection, -1, {}, sha), "'epoch'"),
        (CheckpointMeta(meta.component, "", meta.selection, 1, {}, sha), "'domain'"),
        (CheckpointMeta(meta.component, meta.domain, meta.selection, 1, {}, "abc"), "hex"),
        # An 'init' checkpoint must hash to its own theta0_sha256.
        (
            CheckpointMeta(meta.component, meta.domain, "init", 0, {}, theta0.meta.theta0_sha256),
            "its own theta_0",
        ),
    ]
    for wrong, message in bad:
        with pytest.raises(CheckpointError, match=message):
            load_checkpoint(_variant(member, meta=wrong))
    nan_metrics = CheckpointMeta(
        meta.component, meta.domain, meta.selection, 1, {"ade": float("nan")}, meta.theta0_sha256
    )
    with pytest.raises(CheckpointError, match="finite"):
        _variant(member, meta=nan_metrics)


def test_pool_round_trip_and_filters(theta0: Checkpoint, tmp_path: Path) -> None:
    members = [
        trained_like(theta0, "thor", "best_ade", 2),
        trained_like(theta0, "thor", "epoch", 4),
        trained_like(theta0, "zara1", "best_fde", 1),
    ]
    written = write_pool(tmp_path, theta0, members)
    assert [p.name for p in written] == [
        "theta0.safetensors",
        "thor-best_ade.safetensors",
        "thor-epoch-e4.safetensors",
        "zara1-best_fde.safetensors",
    ]
    manifest = read_manifest(tmp_path)
    assert [e["path"] for e in manifest["entries"]] == [p.name for p in written]
    for entry in manifest["entries"]:
        assert (
            entry["sha256"] == hashlib.sha256((tmp_path / entry["path"]).read_bytes()).hexdigest()
        )
        assert entry["theta0_sha256"] == theta0.meta.theta0_sha256
    assert len(load_pool(tmp_path).members) == 3
    thor = load_pool(tmp_path, domains=["thor"])
    assert sorted(m.meta.selection for m in thor.members) == ["best_ade", "epoch"]
    assert [m.meta.domain for m in load_pool(tmp_path, selections=["best_fde"]).members] == [
        "zara1"
    ]
    for got, want in zip(
        load_pool(tmp_path, domains=["thor"], selections=["epoch"]).members,
        [members[1]],
        strict=True,
    ):
        assert all(torch.equal(got.state[k], want.state[k]) for k in want.state)


def test_pool_refuses_another_theta0(theta0: Checkpoint, tmp_path: Path) -> None:
    write_pool(tmp_path, theta0, [trained_like(theta0, "thor", "best_ade", 1)])
    before = (tmp_path / "manifest.json").read_bytes()
    other = initial_checkpoint("gametheoretic", TINY, seed=1)
    with pytest.raises(IncompatibleCheckpointsError, match="theta_0"):
        write_pool(tmp_path, other, [trained_like(other, "zara1", "best_ade", 1)])
    with pytest.raises(IncompatibleCheckpointsError):
        add_members(tmp_path, [trained_like(other, "zara1", "best_ade", 1)])
    assert (tmp_path / "manifest.json").read_bytes() == before
    assert not (tmp_path / "zara1-best_ade.safetensors").exists()


def test_pool_detects_a_changed_member_file(theta0: Checkpoint, tmp_path: Path) -> None:
    write_pool(tmp_path, theta0, [trained_like(theta0, "thor", "best_ade", 1)])
    other = trained_like(theta0, "thor", "best_ade", 9)
    (tmp_path / "thor-best_ade.safetensors").write_bytes(checkpoint_to_bytes(other))
    with pytest.raises(CheckpointError, match="changed"):
        load_pool(tmp_path)


def _same_state_as(ckpt: Checkpoint, selection: str, epoch: int | None) -> Checkpoint:
    meta = ckpt.meta
    other = CheckpointMeta(
        meta.component, meta.domain, selection, epoch, {"ade": 0.5}, meta.theta0_sha256
    )
    return Checkpoint(ckpt.architecture, ckpt.config, other, dict(ckpt.state))


def test_identical_members_are_stored_and_counted_once(theta0: Checkpoint, tmp_path: Path) -> None:
    best = trained_like(theta0, "thor", "best_ade", 2)
    twins = [_same_state_as(best, "best_fde", 2), _same_state_as(best, "epoch", 2)]
    other = trained_like(theta0, "thor", "epoch", 4)
    written = write_pool(tmp_path, theta0, [best, *twins, other])
    assert [p.name for p in written] == [
        "theta0.safetensors",
        "thor-best_ade.safetensors",
        "thor-epoch-e4.safetensors",
    ]
    entry = {e["path"]: e for e in read_manifest(tmp_path)["entries"]}["thor-best_ade.safetensors"]
    assert [(a["selection"], a["epoch"]) for a in entry["aliases"]] == [
        ("best_fde", 2),
        ("epoch", 2),
    ]
    assert len(load_pool(tmp_path).members) == 2
    (via_alias,) = load_pool(tmp_path, selections=["best_fde"]).members
    assert state_sha256(via_alias.state) == state_sha256(best.state)
    assert len(load_pool(tmp_path, selections=["epoch"]).members) == 2
    # Pre-merging the domain again replaces its roles: the new best_fde has its own file.
    renewed = trained_like(theta0, "thor", "best_fde", 9)
    add_members(tmp_path, [renewed])
    entries = {e["path"]: e for e in read_manifest(tmp_path)["entries"]}
    assert "thor-best_ade.safetensors" not in entries and "thor-best_fde.safetensors" in entries
    assert not (tmp_path / "thor-best_ade.safetensors").exists()


def test_a_pool_holding_one_state_in_two_files_loads_it_once(
    theta0: Checkpoint, tmp_path: Path
) -> None:
    # As pools written before aliases: each add_members call stores its own file.
    best = trained_like(theta0, "thor", "best_ade", 2)
    write_pool(tmp_path, theta0, [best])
    add_members(tmp_path, [_same_state_as(best, "best_mr", None)])
    assert len(list(tmp_path.glob("thor-*.safetensors"))) == 2
    assert len(load_pool(tmp_path).members) == 1
