"""Pre-merging on real THÖR and zara1 slices with a tiny GameTheoretic backbone."""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from immp_core.checkpoints import load_checkpoint, state_sha256
from immp_core.cli import main
from immp_core.data.batch import collate
from immp_core.data.domains import load_split
from immp_core.errors import IncompatibleCheckpointsError, InvalidParameterError, UnknownNameError
from immp_core.evaluate import evaluate
from immp_core.openmp import describe_waits
from immp_core.pool import add_members, load_pool, read_manifest
from immp_core.pretrain import pretrain_domain

RUN: dict[str, Any] = {
    "epochs": 4,
    "interval": 2,
    "seed": 3,
    "config": {"hidden": 8},
    "batch_size": 16,
    "epoch_samples": 48,
    "stage_epochs": {"forecaster": 2},
    "progress": False,
    "device": "cpu",
}


def run(domain: str, out: Path, **overrides: Any) -> list[Path]:
    """The tiny pre-merging run of these tests, with `overrides`."""
    return pretrain_domain("gametheoretic", domain, out, **{**RUN, **overrides})


EXPECTED = ["best_ade", "best_fde", "best_cr", "best_mr", "epoch-e2", "epoch-e4"]


@pytest.fixture(scope="module", autouse=True)
def one_thread() -> Iterator[None]:
    # Tiny models run fastest on one thread; a second one only spins on a shared machine.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def pools(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """thor and zara1 each into their own pool, and thor once more (determinism)."""
    root = tmp_path_factory.mktemp("pools")
    for name, domain in (("thor", "thor"), ("zara1", "zara1"), ("thor_again", "thor")):
        run(domain, root / name)
    return {name: root / name for name in ("thor", "zara1", "thor_again")}


def roles(
    pool_dir: Path, component: str = "planner"
) -> dict[tuple[str, int | None], dict[str, Any]]:
    """(selection, epoch) of every `component` role in the manifest, aliases included -> entry."""
    found = {}
    for entry in read_manifest(pool_dir)["entries"]:
        for role in [entry, *entry["aliases"]]:
            if role["selection"] != "init" and role["component"] == component:
                found[(role["selection"], role["epoch"])] = {**entry, "role": role}
    return found


def test_pool_holds_every_selection_once_per_distinct_state(pools: dict[str, Path]) -> None:
    manifest = read_manifest(pools["thor"])
    by_role = roles(pools["thor"])
    assert sorted(s for s, _ in by_role) == sorted(s.split("-")[0] for s in EXPECTED)
    assert sorted(e for s, e in by_role if s == "epoch") == [2, 4]
    # The forecaster stage (2 epochs, interval 2) keeps its own best ADE and epoch 2.
    forecaster_roles = roles(pools["thor"], "forecaster")
    assert sorted(s for s, _ in forecaster_roles) == ["best_ade", "epoch"]
    assert ("epoch", 2) in forecaster_roles
    paths = [entry["path"] for entry in manifest["entries"]]
    assert sorted(p.name for p in pools["thor"].glob("*.safetensors")) == sorted(paths)
    states = [entry["state_sha256"] for entry in manifest["entries"]]
    assert len(set(states)) == len(states)  # no state is stored twice
    theta0 = load_checkpoint(pools["thor"] / "theta0.safetensors")
    for entry in manifest["entries"]:
        ckpt = load_checkpoint(pools["thor"] / entry["path"])
        assert ckpt.meta.theta0_sha256 == theta0.meta.theta0_sha256 == entry["theta0_sha256"]
        assert entry["state_sha256"] == state_sha256(ckpt.state)
        assert (
            entry["sha256"]
            == hashlib.sha256((pools["thor"] / entry["path"]).read_bytes()).hexdigest()
        )
        assert ckpt.meta.selection == entry["selection"] and ckpt.meta.epoch == entry["epoch"]
        assert ckpt.meta.component == entry["component"]
    assert len(load_pool(pools["thor"]).members) == len(paths) - 1


def test_best_selections_hold_the_best_recorded_values(pools: dict[str, Path]) -> None:
    by_role = roles(pools["thor"])
    intervals = [entry["role"] for (s, _), entry in by_role.items() if s == "epoch"]
    for selection, metric in (
        ("best_ade", "ade"),
        ("best_fde", "fde"),
        ("best_cr", "cr"),
        ("best_mr", "mr"),
    ):
        (best,) = [entry for (s, _), entry in by_role.items() if s == selection]
        assert best["role"]["epoch"] in range(1, 5)
        assert all(best["role"]["metrics"][metric] <= m["metrics"][metric] for m in intervals)
        # A kept epoch that is also an interval epoch is the same file.
        if ("epoch", best["role"]["epoch"]) in by_role:
            assert by_role[("epoch", best["role"]["epoch"])]["path"] == best["path"]
        (member,) = load_pool(pools["thor"], selections=[selection]).last_stage_members()
        assert state_sha256(member.state) == best["state_sha256"]


def test_recorded_metrics_belong_to_the_stored_weights(pools: dict[str, Path]) -> None:
    ckpt = load_checkpoint(pools["thor"] / "thor-best_ade.safetensors")
    measured = evaluate(ckpt.build_model(), load_split("thor", "val"), batch_size=16)
    for key in ("ade", "fde", "cr", "mr"):
        assert measured[key] == pytest.approx(ckpt.meta.metrics[key], rel=1e-5, abs=1e-7)


def test_forecaster_trains_first_then_stays_frozen(pools: dict[str, Path]) -> None:
    pool = load_pool(pools["thor"])
    forecaster = [k for k in pool.theta0.state if k.startswith("forecaster.")]
    planner = [k for k in pool.theta0.state if k not in forecaster]
    assert forecaster and planner
    first, *rest = pool.last_stage_members()
    assert not all(torch.equal(first.state[k], pool.theta0.state[k]) for k in forecaster)
    for member in rest:
        assert all(torch.equal(member.state[k], first.state[k]) for k in forecaster)
    by_role = roles(pools["thor"])
    epochs = {e: load_checkpoint(pools["thor"] / by_role[("epoch", e)]["path"]) for e in (2, 4)}
    assert not all(torch.equal(epochs[2].state[k], epochs[4].state[k]) for k in planner)
    # Forecaster checkpoints are taken before the planner trains: planner tensors at
    # theta_0, and the last forecaster epoch is the forecaster every planner carries.
    assert pool.earlier_stage_members()
    for member in pool.earlier_stage_members():
        assert member.meta.component == "forecaster"
        assert all(torch.equal(member.state[k], pool.theta0.state[k]) for k in planner)
    last = roles(pools["thor"], "forecaster")[("epoch", 2)]
    last_forecaster = load_checkpoint(pools["thor"] / last["path"])
    assert all(torch.equal(last_forecaster.state[k], first.state[k]) for k in forecaster)


def test_forecaster_best_ade_is_its_forecast_ade_on_val(pools: dict[str, Path]) -> None:
    forecaster_roles = roles(pools["thor"], "forecaster")
    (best_entry,) = [e for (s, _), e in forecaster_roles.items() if s == "best_ade"]
    best_ade = best_entry["role"]["metrics"]["ade"]
    assert all(best_ade <= e["role"]["metrics"]["ade"] for e in forecaster_roles.values())
    # The recorded ADE is the mean distance of the forecast over the neighbours' valid
    # future points, recomputed here from the stored forecaster in one batch.
    model = load_checkpoint(pools["thor"] / best_entry["path"]).build_model().eval()
    val = load_split("thor", "val")
    batch = collate(val, np.arange(len(val)))
    with torch.no_grad():
        forecast = model.forecast(batch)
    mask = batch.neighbor_future_mask
    expected = float((forecast - batch.neighbor_future).norm(dim=-1)[mask].mean())
    assert best_ade == pytest.approx(expected, rel=1e-4)


def test_theta0_is_byte_identical_across_domains_and_pools_merge(pools: dict[str, Path]) -> None:
    theta0 = (pools["thor"] / "theta0.safetensors").read_bytes()
    assert (pools["zara1"] / "theta0.safetensors").read_bytes() == theta0
    add_members(pools["zara1"], load_pool(pools["thor"]).members)
    both = load_pool(pools["zara1"])
    assert sorted({m.meta.domain for m in both.members}) == ["thor", "zara1"]
    thor_best = load_pool(pools["zara1"], domains=["thor"], selections=["best_ade"])
    assert sorted(m.meta.component for m in thor_best.members) == ["forecaster", "planner"]


def test_manifest_says_what_each_trained_member_trained_under(pools: dict[str, Path]) -> None:
    # The module runs at one thread (one_thread): every trained entry must say so.
    expected = {"torch_threads": 1, "openmp_waits": describe_waits(), "device": "cpu"}
    entries = read_manifest(pools["thor"])["entries"]
    trained = [entry for entry in entries if entry["selection"] != "init"]
    assert trained and all(entry["trained_with"] == expected for entry in trained)
    # theta_0 was drawn, not trained, and members added from elsewhere make no claim.
    assert all("trained_with" not in e for e in entries if e["selection"] == "init")
    add_members(pools["zara1"], load_pool(pools["thor"]).members)
    copied = [e for e in read_manifest(pools["zara1"])["entries"] if e["domain"] == "thor"]
    assert copied and all("trained_with" not in entry for entry in copied)


def test_same_seed_same_files_on_cpu(pools: dict[str, Path]) -> None:
    for path in pools["thor"].glob("*.safetensors"):
        assert (pools["thor_again"] / path.name).read_bytes() == path.read_bytes(), path.name


def test_a_pool_of_another_theta0_is_refused_before_training(
    pools: dict[str, Path], tmp_path: Path
) -> None:
    before = read_manifest(pools["thor"])
    with pytest.raises(IncompatibleCheckpointsError, match="theta_0"):
        run("zara1", pools["thor"], seed=4)
    assert read_manifest(pools["thor"]) == before


def test_bad_arguments_name_the_field(tmp_path: Path) -> None:
    with pytest.raises(UnknownNameError, match="domain 'atlantis'"):
        run("atlantis", tmp_path)
    with pytest.raises(UnknownNameError, match="stage 'decoder'"):
        run("thor", tmp_path, stage_epochs={"decoder": 1})
    with pytest.raises(InvalidParameterError, match="interval"):
        run("thor", tmp_path, interval=0)
    assert not (tmp_path / "theta0.safetensors").exists()


@pytest.mark.parametrize(
    ("argv", "field"),
    [
        (["--arch", "nope", "--domain", "thor"], "architecture 'nope'"),
        (["--arch", "dipp", "--domain", "atlantis"], "domain 'atlantis'"),
        (["--arch", "dipp", "--domain", "thor", "--stage-epochs", "planner"], "--stage-epochs"),
        (["--arch", "dipp", "--domain", "thor", "--epochs", "0"], "epochs must be"),
        (["--arch", "dipp", "--all-sources-for", "atlantis"], "'atlantis'"),
    ],
)
def test_cli_errors_are_one_line(
    argv: list[str], field: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["pretrain", *argv, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert field in err and "\n" not in err


def test_cli_run_writes_a_pool(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = [
        "pretrain",
        "--arch",
        "dipp",
        "--domain",
        "thor",
        "--out",
        str(tmp_path),
        "--epochs",
        "1",
        "--interval",
        "1",
        "--epoch-samples",
        "16",
        "--batch-size",
        "16",
        "--device",
        "cpu",
        "--no-progress",
    ]
    assert main(argv) == 0
    # One epoch: all five roles hold the one trained state, stored once beside theta_0.
    assert "thor: 2 files" in capsys.readouterr().out
    assert sorted(s for s, _ in roles(tmp_path)) == [
        "best_ade",
        "best_cr",
        "best_fde",
        "best_mr",
        "epoch",
    ]
