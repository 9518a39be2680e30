"""Target only is replayed from theta_0 on target train and val, up to the epoch val chose."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest
import torch

from immp_core import pretrain
from immp_core.data.samples import SampleSet, concat
from immp_core.errors import InvalidParameterError
from immp_core.experiment.budget import Budget
from immp_core.experiment.training_baselines import refit_rates, target_only
from immp_core.pool import load_pool
from immp_core.pretrain import initial_checkpoint, pretrain_on_samples

BUDGET = Budget(target_epochs=4, batch_size=32)
THETA0 = initial_checkpoint("gametheoretic", {"hidden": 8}, seed=0)
CPU = torch.device("cpu")


def trained(
    samples: SampleSet, val: SampleSet | None, out: Path, **replay: object
) -> dict[tuple[str, int], float]:
    """A pre-merging run of THETA0's backbone into `out`; the rate of each (stage, epoch)."""
    rates: dict[tuple[str, int], float] = {}
    pretrain_on_samples(
        "gametheoretic",
        "target",
        samples,
        val,
        out,
        epochs=BUDGET.target_epochs,
        interval=1,
        seed=0,
        config=THETA0.config,
        batch_size=BUDGET.batch_size,
        device=CPU,
        progress=False,
        on_epoch=lambda stage, epoch, lr: rates.__setitem__((stage, epoch), lr),
        **replay,  # type: ignore[arg-type]
    )
    return rates


def state_of(out: Path, selection: str, epoch: int) -> dict[str, torch.Tensor]:
    planners = load_pool(out, selections=[selection]).last_stage_members()
    return next(m for m in planners if m.meta.epoch == epoch).state


def same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return all(torch.equal(a[name], b[name]) for name in a)


def test_the_rates_replay_every_earlier_epoch_and_the_last_stage_up_to_val_choice() -> None:
    rates = {"forecaster": [1e-3, 1e-3, 5e-4], "planner": [1e-3, 5e-4, 5e-4, 2.5e-4]}
    assert refit_rates(rates, "planner", 2) == {
        "forecaster": [1e-3, 1e-3, 5e-4],
        "planner": [1e-3, 5e-4],
    }
    with pytest.raises(ValueError, match="names its epoch"):
        refit_rates(rates, "planner", None)


def test_a_replay_trains_at_the_given_rates_and_needs_every_stage(
    small_thor_splits: tuple[SampleSet, SampleSet], tmp_path: Path
) -> None:
    train, val = small_thor_splits
    schedule = {"forecaster": [1e-3, 2e-4], "planner": [3e-4, 3e-4, 1e-5]}
    seen = trained(train, val, tmp_path / "replay", lr_schedule=schedule)
    assert seen == {
        ("forecaster", 1): 1e-3,
        ("forecaster", 2): 2e-4,
        ("planner", 1): 3e-4,
        ("planner", 2): 3e-4,
        ("planner", 3): 1e-5,
    }
    with pytest.raises(InvalidParameterError, match="each stage"):
        trained(train, val, tmp_path / "bad", lr_schedule={"planner": [1e-3]})


def test_target_only_serves_the_replay_on_train_and_val(
    small_thor_splits: tuple[SampleSet, SampleSet], tmp_path: Path
) -> None:
    train, val = small_thor_splits
    # What Target only does, spelled out: a run on train chosen on val, then its replay.
    rates = trained(train, val, tmp_path / "run")
    chosen = load_pool(tmp_path / "run", selections=["best_ade"]).last_stage_members()[0]
    assert chosen.meta.epoch is not None
    stages = ("forecaster", "planner")
    schedule = {
        stage: [rates[stage, epoch] for epoch in range(1, BUDGET.target_epochs + 1)]
        for stage in stages
    }
    schedule["planner"] = schedule["planner"][: chosen.meta.epoch]
    trained(concat([train, val]), val, tmp_path / "replay", lr_schedule=schedule)
    expected = state_of(tmp_path / "replay", "epoch", chosen.meta.epoch)

    refit = target_only(THETA0, train, val, seed=0, budget=BUDGET, device=CPU).state_dict()
    assert same(expected, refit)
    unrefit = target_only(
        THETA0, train, val, seed=0, budget=replace(BUDGET, target_refit=False), device=CPU
    ).state_dict()
    assert same(chosen.state, unrefit)
    assert not same(refit, unrefit)


def test_a_replay_without_val_trains_the_same_states_and_validates_nothing(
    small_thor_splits: tuple[SampleSet, SampleSet], tmp_path: Path
) -> None:
    train, val = small_thor_splits
    schedule = {"forecaster": [1e-3, 5e-4], "planner": [1e-3, 1e-3, 5e-4]}
    with_val = trained(train, val, tmp_path / "with", lr_schedule=schedule)
    without = trained(train, None, tmp_path / "without", lr_schedule=schedule)
    assert with_val == without  # the same epochs at the same rates
    for epoch in (1, 2, 3):
        assert same(
            state_of(tmp_path / "with", "epoch", epoch),
            state_of(tmp_path / "without", "epoch", epoch),
        )
    replayed = load_pool(tmp_path / "without").members
    assert {m.meta.selection for m in replayed} == {"epoch"}  # no best-on-val to keep
    assert all(m.meta.metrics == {} for m in replayed)
    with pytest.raises(ValueError, match="replayed run"):
        trained(train, None, tmp_path / "unreplayed")


def test_target_only_validates_its_first_run_only(
    small_thor_splits: tuple[SampleSet, SampleSet], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The replay on train + val has nothing to choose: no pass over val is spent on it."""
    train, val = small_thor_splits
    passes: list[int] = []
    for name in ("evaluate", "_mean_loss", "_stage_ade"):
        original = getattr(pretrain, name)

        def counted(*args: object, _original=original, **kwargs: object) -> object:
            passes.append(1)
            return _original(*args, **kwargs)

        monkeypatch.setattr(pretrain, name, counted)
    target_only(THETA0, train, val, seed=0, budget=BUDGET, device=CPU)
    # The first run: each of the two stages' epochs, loss and ADE on val.
    assert len(passes) == 2 * 2 * BUDGET.target_epochs
