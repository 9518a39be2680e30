"""A fine-tune served part way: the share judged on val and served, and Domain
Adaptation's through the budget."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from immp_core.data.samples import SampleSet
from immp_core.experiment.budget import Budget
from immp_core.experiment.training_baselines import finetuned_on_target
from immp_core.merge import finetune as finetune_module
from immp_core.merge import significance
from immp_core.merge.finetune import finetune_choosing_rate
from immp_core.pretrain import initial_checkpoint


@pytest.fixture
def splits(small_thor_splits) -> tuple[SampleSet, SampleSet]:
    return small_thor_splits


def adapted_state(splits, blend: float) -> tuple[dict[str, torch.Tensor], bool]:
    start = initial_checkpoint("dipp", {"hidden": 8}, seed=0).build_model()
    budget = replace(
        Budget(), finetune_epochs=2, finetune_lr=1e-3, batch_size=32, finetune_blend=blend
    )
    model, choice = finetuned_on_target(
        start, *splits, seed=0, budget=budget, device=torch.device("cpu")
    )
    assert choice.summary()["blend"] == blend
    return model.state_dict(), choice.kept


def test_domain_adaptation_serves_its_fine_tune_at_the_budgets_blend(splits, monkeypatch):
    monkeypatch.setattr(significance, "SIGNIFICANT_STANDARD_ERRORS", 0.0)
    start = initial_checkpoint("dipp", {"hidden": 8}, seed=0).build_model().state_dict()
    tuned, kept = adapted_state(splits, 1.0)
    assert kept
    halfway, _ = adapted_state(splits, 0.5)
    moved = 0
    for name, tensor in halfway.items():
        torch.testing.assert_close(tensor, (start[name] + tuned[name]) / 2, rtol=0, atol=1e-6)
        moved += not torch.equal(tuned[name], start[name])
    assert moved > 0


def test_a_dropped_fine_tune_serves_its_start_whatever_the_blend(splits, monkeypatch):
    monkeypatch.setattr(significance, "SIGNIFICANT_STANDARD_ERRORS", float("inf"))
    start = initial_checkpoint("dipp", {"hidden": 8}, seed=0).build_model().state_dict()
    served, kept = adapted_state(splits, 0.5)
    assert not kept
    for name, tensor in served.items():
        assert torch.equal(tensor, start[name]), name


def fresh_model() -> torch.nn.Module:
    return initial_checkpoint("dipp", {"hidden": 8}, seed=0).build_model()


def choose(splits, blend: float | None, refit: bool = False):
    model = fresh_model()
    choice = finetune_choosing_rate(
        model, *splits, epochs=2, lr=1e-3, patience=2, refit=refit, blend=blend, batch_size=32
    )
    return {k: v.detach().clone() for k, v in model.state_dict().items()}, choice


def distance(state: dict[str, torch.Tensor], to: dict[str, torch.Tensor]) -> float:
    return sum(
        float((state[name] - to[name]).square().sum())
        for name in to
        if to[name].is_floating_point()
    )


def val_errors_near(monkeypatch, target: dict[str, torch.Tensor]) -> None:
    """The choice's val errors (the runs choose their epochs on the real val ADE): the nearer
    the state to `target`, the lower; above any real ADE, so each run keeps its best epoch."""

    def errors(model, samples, **_):
        return np.full(len(samples), 10.0 + distance(model.state_dict(), target))

    monkeypatch.setattr(finetune_module, "plan_errors", errors)


def test_the_share_is_what_val_judges_and_what_is_served(splits, monkeypatch):
    monkeypatch.setattr(significance, "SIGNIFICANT_STANDARD_ERRORS", 0.0)
    start = fresh_model().state_dict()
    tuned, _ = choose(splits, blend=1.0)
    refit, _ = choose(splits, blend=1.0, refit=True)
    midpoint = {name: (start[name] + tuned[name]) / 2 for name in start}
    assert distance(tuned, start) > 0
    # The nearer the fine-tune, the better on val: the midpoint gains, is kept and served.
    val_errors_near(monkeypatch, tuned)
    served, choice = choose(splits, blend=0.5)
    assert choice.kept and choice.blend == 0.5
    for name, tensor in served.items():
        torch.testing.assert_close(tensor, midpoint[name], rtol=0, atol=1e-6)
    # With the refit, the refit's state is served at the same share.
    served, choice = choose(splits, blend=0.5, refit=True)
    assert choice.kept and choice.refit_epochs > 0
    for name, tensor in served.items():
        halfway = (start[name] + refit[name]) / 2
        torch.testing.assert_close(tensor, halfway, rtol=0, atol=1e-6)


def test_a_share_worse_than_the_start_on_val_is_not_kept(splits, monkeypatch):
    monkeypatch.setattr(significance, "SIGNIFICANT_STANDARD_ERRORS", 0.0)
    start = fresh_model().state_dict()
    tuned, _ = choose(splits, blend=1.0)
    midpoint = {name: (start[name] + tuned[name]) / 2 for name in start}

    def errors(model, samples, **_):
        state = model.state_dict()
        at_start, at_midpoint = distance(state, start) == 0, distance(state, midpoint) < 1e-9
        return np.full(len(samples), 10.5 if at_start else 11.0 if at_midpoint else 10.0)

    # The fine-tune itself beats the start on val, its midpoint does not: judged at 0.5,
    # the fine-tune is dropped and the start served.
    monkeypatch.setattr(finetune_module, "plan_errors", errors)
    _, choice = choose(splits, blend=1.0)
    assert choice.kept
    served, choice = choose(splits, blend=0.5)
    assert not choice.kept and choice.val_gain < 0
    for name, tensor in served.items():
        assert torch.equal(tensor, start[name]), name
