"""The moving average of weights: its formula, its swaps, and pre-merging's use of it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from immp_core.checkpoints import load_checkpoint
from immp_core.data.domains import load_split
from immp_core.errors import InvalidParameterError
from immp_core.evaluate import evaluate
from immp_core.pool import load_pool, read_manifest
from immp_core.pretrain import pretrain_domain, pretrain_on_samples
from immp_core.weight_average import WeightAverage


def two_weights() -> torch.nn.Module:
    model = torch.nn.Module()
    model.averaged = torch.nn.Parameter(torch.tensor([1.0, -1.0]))
    model.other = torch.nn.Parameter(torch.tensor([5.0]))
    return model


def step_to(model: torch.nn.Module, average: WeightAverage, value: float) -> None:
    with torch.no_grad():
        model.averaged.fill_(value)
        model.other.fill_(value)
    average.update()


def test_the_average_weights_recent_steps_most_and_holds_no_theta0() -> None:
    model = two_weights()
    average = WeightAverage(model, ["averaged"], decay=0.5)
    step_to(model, average, 2.0)
    assert average.averages()[0].tolist() == pytest.approx([2.0, 2.0])  # one step: itself
    step_to(model, average, 4.0)
    step_to(model, average, 8.0)
    # (0.25 * 2 + 0.5 * 4 + 8) / (0.25 + 0.5 + 1): theta_0 (1, -1) holds no weight.
    assert average.averages()[0].tolist() == pytest.approx([10.5 / 1.75] * 2)


def test_applied_swaps_in_the_average_and_back_and_only_the_named_weights() -> None:
    model = two_weights()
    average = WeightAverage(model, ["averaged"], decay=0.5)
    step_to(model, average, 2.0)
    step_to(model, average, 4.0)
    expected = (0.5 * 2.0 + 4.0) / 1.5
    with pytest.raises(RuntimeError), average.applied():
        assert model.averaged.tolist() == pytest.approx([expected] * 2)
        assert model.other.tolist() == [4.0]
        raise RuntimeError("validation failed")
    assert model.averaged.tolist() == [4.0, 4.0]  # the trained weights, even after an error
    average.load_into_model()
    assert model.averaged.tolist() == pytest.approx([expected] * 2)
    assert model.other.tolist() == [4.0]


@pytest.mark.parametrize("decay", [0.0, 1.0, 1.5, -0.1])
def test_a_decay_outside_zero_to_one_is_refused(decay: float) -> None:
    with pytest.raises(InvalidParameterError, match="ema_decay"):
        WeightAverage(two_weights(), ["averaged"], decay)


def members_by_epoch(pool: Path) -> dict[int, dict[str, torch.Tensor]]:
    found = {}
    for entry in read_manifest(pool)["entries"]:
        for role in [entry, *entry["aliases"]]:
            if role["selection"] == "epoch":
                found[role["epoch"]] = load_checkpoint(pool / entry["path"]).state
    return found


def test_premerging_keeps_the_average_of_the_weights_training_went_through(
    tmp_path: Path,
) -> None:
    """Three one-batch epochs: the averaged run's epoch-3 member is the average of the
    plain run's epoch members, so training itself went on from the trained weights."""
    train = load_split("zara1", "train").subset(np.arange(16))
    val = load_split("zara1", "val").subset(np.arange(24))
    run = {
        "epochs": 3,
        "interval": 1,
        "seed": 5,
        "config": {"hidden": 8, "feedforward": 16, "layers": 1},
        "batch_size": 16,
        "device": "cpu",
        "progress": False,
    }
    torch.set_num_threads(1)
    pretrain_on_samples("dipp", "zara1", train, val, tmp_path / "plain", **run)
    pretrain_on_samples("dipp", "zara1", train, val, tmp_path / "averaged", ema_decay=0.5, **run)
    plain = members_by_epoch(tmp_path / "plain")
    averaged = members_by_epoch(tmp_path / "averaged")
    assert sorted(plain) == sorted(averaged) == [1, 2, 3]
    trained = [name for name in plain[1] if plain[1][name].dtype.is_floating_point]
    for name in trained:
        torch.testing.assert_close(averaged[1][name], plain[1][name])
        expected = (0.25 * plain[1][name] + 0.5 * plain[2][name] + plain[3][name]) / 1.75
        torch.testing.assert_close(averaged[3][name], expected, rtol=1e-5, atol=1e-6)
    assert any(not torch.equal(averaged[3][name], plain[3][name]) for name in trained)
    # What each kept member records is what its own (averaged) weights score on val.
    entries = read_manifest(tmp_path / "averaged")["entries"]
    best = next(e for e in entries if e["selection"] == "best_ade")
    model = load_checkpoint(tmp_path / "averaged" / best["path"]).build_model()
    assert evaluate(model, val, batch_size=16)["ade"] == pytest.approx(best["metrics"]["ade"])
    assert all(e["trained_with"]["ema_decay"] == 0.5 for e in entries if "trained_with" in e)


def test_a_later_stage_trains_on_the_earlier_stage_s_average(tmp_path: Path) -> None:
    """GameTheoretic: every planner carries the forecaster's last averaged epoch."""
    torch.set_num_threads(1)
    pretrain_domain(
        "gametheoretic",
        "thor",
        tmp_path,
        epochs=2,
        interval=2,
        seed=3,
        config={"hidden": 8},
        batch_size=16,
        epoch_samples=48,
        device="cpu",
        progress=False,
        ema_decay=0.9,
    )
    pool = load_pool(tmp_path)
    (last_forecaster,) = [m for m in pool.earlier_stage_members() if m.meta.selection == "epoch"]
    assert last_forecaster.meta.epoch == 2
    forecaster = [k for k in pool.theta0.state if k.startswith("forecaster.")]
    for member in pool.last_stage_members():
        for name in forecaster:
            assert torch.equal(member.state[name], last_forecaster.state[name]), name


def test_a_bad_decay_is_refused_before_the_pool_is_touched(tmp_path: Path) -> None:
    train = load_split("zara1", "train").subset(np.arange(16))
    with pytest.raises(InvalidParameterError, match="ema_decay"):
        pretrain_on_samples(
            "dipp",
            "zara1",
            train,
            train,
            tmp_path / "pool",
            epochs=1,
            interval=1,
            seed=0,
            ema_decay=1.0,
        )
    assert not (tmp_path / "pool").exists()
