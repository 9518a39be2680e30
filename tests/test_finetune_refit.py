"""A kept fine-tune is refit on target train and val together, as val chose it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from immp_core.data.samples import SampleSet
from immp_core.merge import significance
from immp_core.merge.finetune import (
    finetune_choosing_rate,
    refit_on_train_and_val,
    refit_schedule,
)
from immp_core.pretrain import initial_checkpoint

CONFIG = {"hidden": 8}


@pytest.fixture
def splits(small_thor_splits) -> tuple[SampleSet, SampleSet]:
    return small_thor_splits


def run(val_ades: list[float], lrs: list[float]) -> list[dict]:
    return [
        {"phase": "finetune", "epoch": epoch, "val_ade": ade, "lr": lr}
        for epoch, (ade, lr) in enumerate(zip(val_ades, lrs, strict=True))
    ]


def test_the_schedule_replays_the_chosen_run_up_to_its_first_best_epoch():
    # Epoch e trains at the rate set after epoch e - 1 (entry e - 1's "lr").
    history = run([0.9, 0.8, 0.7, 0.7, 0.75], [1e-3, 1e-3, 5e-4, 5e-4, 2.5e-4])
    assert refit_schedule(history) == [1e-3, 1e-3]
    history = run([0.9, 0.8, 0.75, 0.72, 0.6], [1e-3, 1e-3, 5e-4, 5e-4, 2.5e-4])
    assert refit_schedule(history) == [1e-3, 1e-3, 5e-4, 5e-4]
    assert refit_schedule(run([0.5, 0.6], [1e-3, 1e-3])) == []


def state_of(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def chosen(splits, *, refit: bool) -> tuple[dict[str, torch.Tensor], object]:
    model = initial_checkpoint("dipp", CONFIG, seed=0).build_model()
    choice = finetune_choosing_rate(
        model, *splits, epochs=3, lr=1e-3, patience=3, refit=refit, batch_size=32
    )
    return state_of(model), choice


def test_a_kept_fine_tune_is_refit_from_its_start_on_train_and_val(splits, monkeypatch):
    monkeypatch.setattr(significance, "SIGNIFICANT_STANDARD_ERRORS", 0.0)
    served, choice = chosen(splits, refit=True)
    assert choice.kept and choice.refit_epochs > 0
    runs = [e for e in choice.history if e["phase"] == "finetune"]
    refits = [e for e in choice.history if e["phase"] == "refit"]
    schedule = refit_schedule(runs)
    assert [e["lr"] for e in refits] == schedule and len(schedule) == choice.refit_epochs
    assert {e["samples"] for e in refits} == {len(splits[0]) + len(splits[1])}
    # The served state is the refit of the fine-tune's start (theta_0 here), not of the
    # state val chose, and not that state itself.
    replay = initial_checkpoint("dipp", CONFIG, seed=0).build_model()
    refit_on_train_and_val(replay, *splits, schedule=schedule, batch_size=32)
    assert all(torch.allclose(served[k], v, atol=1e-6) for k, v in replay.state_dict().items())
    unrefit, _ = chosen(splits, refit=False)
    assert any(not torch.allclose(served[k], v, atol=1e-4) for k, v in unrefit.items())


def test_the_refit_learns_from_val(splits):
    # Training on train and val together is not training on train alone.
    start = initial_checkpoint("dipp", CONFIG, seed=0)
    both = start.build_model()
    refit_on_train_and_val(both, *splits, schedule=[3e-3, 3e-3], batch_size=32)
    alone = start.build_model()
    refit_on_train_and_val(
        alone, splits[0], splits[0].subset(np.arange(0)), schedule=[3e-3, 3e-3], batch_size=32
    )
    assert any(
        not torch.allclose(v, alone.state_dict()[k], atol=1e-4)
        for k, v in both.state_dict().items()
    )


def test_a_dropped_fine_tune_is_not_refit(splits, monkeypatch):
    monkeypatch.setattr(significance, "SIGNIFICANT_STANDARD_ERRORS", 1e9)
    served, choice = chosen(splits, refit=True)
    assert not choice.kept and choice.refit_epochs == 0
    assert not [e for e in choice.history if e["phase"] == "refit"]
    start = initial_checkpoint("dipp", CONFIG, seed=0).build_model().state_dict()
    assert all(torch.equal(served[k], v) for k, v in start.items())
