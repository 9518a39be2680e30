"""The fine-tune's rate is chosen on target val: each rate from the same start, best kept."""

from __future__ import annotations

import pytest
import torch

from immp_core.checkpoints import Checkpoint, CheckpointMeta
from immp_core.data.samples import SampleSet
from immp_core.evaluate import evaluate
from immp_core.merge import finetune as finetune_module
from immp_core.merge import run_merge, significance
from immp_core.merge.context import Progress
from immp_core.merge.finetune import FINETUNE_LRS, finetune_choosing_rate
from immp_core.pretrain import initial_checkpoint

CONFIG = {"hidden": 8}
# Far apart, so their runs end at clearly different val ADEs; the first one improves on
# its start, so a second run not reset to that start would begin elsewhere.
RATES = (1e-3, 3e-2)


@pytest.fixture
def splits(small_thor_splits) -> tuple[SampleSet, SampleSet]:
    return small_thor_splits


def tuned(splits, rates, monkeypatch) -> tuple[float, float, list[dict]]:
    """(kept val ADE, kept rate, history) of a rate-choosing fine-tune from theta_0, its
    best state kept whatever its gain (the acceptance has its own tests)."""
    monkeypatch.setattr(finetune_module, "FINETUNE_LRS", rates)
    monkeypatch.setattr(significance, "SIGNIFICANT_STANDARD_ERRORS", 0.0)
    model = initial_checkpoint("dipp", CONFIG, seed=0).build_model()
    choice = finetune_choosing_rate(
        model, *splits, epochs=3, lr=None, patience=3, refit=False, batch_size=32
    )
    assert choice.kept
    return evaluate(model, splits[1])["ade"], choice.rate, choice.history


def test_every_rate_runs_from_the_same_start_and_the_best_on_val_is_kept(splits, monkeypatch):
    kept, rate, history = tuned(splits, RATES, monkeypatch)
    assert {entry["start_lr"] for entry in history} == set(RATES)
    starts = [e["val_ade"] for e in history if e["epoch"] == 0]
    assert len(starts) == len(RATES) and max(starts) - min(starts) < 1e-9
    # Measured once for all runs, and it is the start's own val ADE.
    start = initial_checkpoint("dipp", CONFIG, seed=0).build_model()
    assert starts[0] == pytest.approx(evaluate(start, splits[1])["ade"], rel=1e-6)
    best = {r: min(e["val_ade"] for e in history if e["start_lr"] == r) for r in RATES}
    assert abs(best[RATES[0]] - best[RATES[1]]) > 1e-3  # the choice matters here
    assert rate == min(best, key=best.__getitem__)
    assert kept == pytest.approx(min(best.values()), rel=1e-4)
    # The order the rates are tried in does not decide which one is kept.
    kept_reversed, rate_reversed, _ = tuned(splits, RATES[::-1], monkeypatch)
    assert rate_reversed == rate and kept_reversed == pytest.approx(kept, rel=1e-6)


def test_a_given_rate_is_the_only_one_tried(splits):
    model = initial_checkpoint("dipp", CONFIG, seed=0).build_model()
    choice = finetune_choosing_rate(
        model, *splits, epochs=2, lr=5e-4, patience=2, refit=False, batch_size=32
    )
    assert choice.rate == 5e-4 and {entry["start_lr"] for entry in choice.history} == {5e-4}


def test_immp_jobs_choose_the_finetune_rate_unless_told(splits):
    theta0 = initial_checkpoint("dipp", CONFIG, seed=0)
    members = [
        Checkpoint(
            theta0.architecture,
            theta0.config,
            CheckpointMeta("planner", domain, "best_ade", None, {}, theta0.meta.theta0_sha256),
            initial_checkpoint("dipp", CONFIG, seed=seed).state,
        )
        for seed, domain in ((1, "ethucy-wo-eth"), (2, "crowdnav"))
    ]
    seen: list[float] = []
    chosen = run_merge(
        "immp",
        theta0,
        members,
        *splits,
        {"epochs": 1, "finetune_epochs": 2, "batch_size": 32},
        progress=lambda fraction, loss: seen.append(fraction),
    )
    starts = {e["start_lr"] for e in chosen.history if e["phase"] == "finetune"}
    assert starts == set(FINETUNE_LRS)
    assert chosen.lineage["selected"]["finetune_lr"] in FINETUNE_LRS
    assert seen == sorted(seen) and seen[-1] == 1.0
    told = run_merge(
        "immp",
        theta0,
        members,
        *splits,
        {"epochs": 1, "finetune_epochs": 2, "batch_size": 32, "finetune_lr": 2e-3},
    )
    assert {e["start_lr"] for e in told.history if e["phase"] == "finetune"} == {2e-3}
    assert told.lineage["selected"]["finetune_lr"] == 2e-3


@pytest.mark.parametrize("refit", [False, True])
def test_progress_counts_every_rate_and_the_refit(splits, monkeypatch, refit):
    monkeypatch.setattr(significance, "SIGNIFICANT_STANDARD_ERRORS", 0.0)
    progress = Progress(None, None)
    # 128 train samples in batches of 32: 4 steps a run's epoch; 192 with val: 6 a refit's.
    progress.plan(2 * (len(FINETUNE_LRS) * 4 + 6))
    advanced: list[int] = []
    counted = progress.advance
    monkeypatch.setattr(progress, "advance", lambda *a, **k: (advanced.append(1), counted(*a, **k)))
    model = initial_checkpoint("dipp", CONFIG, seed=0).build_model()
    choice = finetune_choosing_rate(
        model, *splits, epochs=2, lr=None, patience=1, refit=refit, batch_size=32, progress=progress
    )
    assert progress.done == progress.total
    ran = sum(1 for entry in choice.history if entry["epoch"] > 0 and entry["phase"] == "finetune")
    assert len(advanced) == 4 * ran + 6 * choice.refit_epochs
    assert (choice.refit_epochs > 0) is (refit and choice.kept)


@pytest.mark.parametrize(("threshold", "kept"), [(0.0, True), (1e9, False)])
def test_the_best_fine_tune_is_kept_only_when_its_val_gain_is_significant(
    splits, monkeypatch, threshold, kept
):
    monkeypatch.setattr(significance, "SIGNIFICANT_STANDARD_ERRORS", threshold)
    model = initial_checkpoint("dipp", CONFIG, seed=0).build_model()
    start = {k: v.clone() for k, v in model.state_dict().items()}
    choice = finetune_choosing_rate(
        model, *splits, epochs=3, lr=1e-3, patience=3, refit=False, batch_size=32
    )
    assert choice.kept is kept and choice.val_gain > 0  # it did gain on val
    best = min(entry["val_ade"] for entry in choice.history)
    now = evaluate(model, splits[1])["ade"]
    unchanged = all(torch.equal(start[k], v) for k, v in model.state_dict().items())
    assert unchanged is not kept
    assert now == pytest.approx(best if kept else choice.history[0]["val_ade"], rel=1e-6)
