"""A kept fine-tune served part way: Domain Adaptation's fine-tune through the budget."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from immp_core.data.samples import SampleSet
from immp_core.experiment.budget import Budget
from immp_core.experiment.training_baselines import finetuned_on_target
from immp_core.merge import significance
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
