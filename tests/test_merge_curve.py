"""`immp merge-curve`: the merge scored on every target split as its weights train."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from immp_core.checkpoints import Checkpoint, CheckpointMeta
from immp_core.cli import main
from immp_core.data.batch import collate
from immp_core.data.domains import load_split
from immp_core.data.samples import SampleSet
from immp_core.evaluate import evaluate
from immp_core.experiment.budget import Budget
from immp_core.experiment.merge_curve import merge_curve
from immp_core.merge import run_merge
from immp_core.merge.context import MergeContext
from immp_core.merge.significance import agent_clusters, clustered_standard_error
from immp_core.merge.validation import plan_errors
from immp_core.pool import Pool, write_pool
from immp_core.pretrain import initial_checkpoint

CONFIG = {"hidden": 8, "heads": 2, "feedforward": 16, "layers": 1}
BUDGET = Budget(merge_lr=0.05, batch_size=32, merge_init="uniform")


def slice_of(samples: SampleSet, count: int, seed: int) -> SampleSet:
    chosen = np.random.default_rng(seed).choice(len(samples), count, replace=False)
    return samples.subset(np.sort(chosen))


@pytest.fixture(scope="module")
def splits() -> dict[str, SampleSet]:
    return {
        name: slice_of(load_split("thor", name), count, seed)
        for seed, (name, count) in enumerate((("train", 96), ("val", 48), ("test", 48)))
    }


def member(theta0: Checkpoint, domain: str, steps: int, seed: int) -> Checkpoint:
    """theta_0 after a few Adam steps on THÖR's train split: a useful task vector."""
    model = theta0.build_model().train()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    train = load_split("thor", "train")
    generator = np.random.default_rng(seed)
    for _ in range(steps):
        batch = collate(train, generator.choice(len(train), 32, replace=False))
        optimizer.zero_grad()
        model.loss(batch, "planner").backward()
        optimizer.step()
    state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    meta = CheckpointMeta("planner", domain, "best_ade", None, {}, theta0.meta.theta0_sha256)
    return Checkpoint(theta0.architecture, theta0.config, meta, state)


@pytest.fixture(scope="module")
def pool() -> Pool:
    theta0 = initial_checkpoint("dipp", CONFIG, seed=0)
    return Pool(
        theta0,
        [member(theta0, "ethucy-wo-eth", 10, 1), member(theta0, "crowdnav", 3, 2)],
    )


def test_the_curve_starts_at_averaging_and_trains_whatever_val_says(
    pool: Pool, splits: dict[str, SampleSet], monkeypatch: pytest.MonkeyPatch
):
    # A val that never improves: early stopping (keep=best) would stay at the uniform start.
    monkeypatch.setattr(MergeContext, "val_score", lambda self, parameters: 1.0)
    points = merge_curve(pool, splits, BUDGET, [3, 0])
    assert [point.epochs for point in points] == [0, 3]
    averaged = run_merge("average", pool.theta0, pool.members, splits["train"], splits["val"])
    uniform = pool.theta0.build_model()
    uniform.load_state_dict(averaged.state)
    for name, samples in splits.items():
        start = points[0].scores[name]
        assert math.isclose(start.ade, evaluate(uniform, samples)["ade"], rel_tol=1e-5)
        assert start.change == 0.0
    trained = points[1].scores
    # The weights moved on train (they learn there), so every split's plan changed.
    assert trained["train"].change < 0
    assert all(trained[name].ade != points[0].scores[name].ade for name in splits)
    # The change's error is clustered by agent, as the fine-tune's acceptance measures it.
    merged = run_merge(
        "immp",
        pool.theta0,
        pool.members,
        splits["train"],
        splits["val"],
        {**BUDGET.merge_params("immp", "dipp"), "finetune_epochs": 0, "epochs": 3, "keep": "last"},
    )
    model = pool.theta0.build_model()
    model.load_state_dict(merged.state)
    for name, samples in splits.items():
        change = plan_errors(
            model, samples, batch_size=256, max_neighbors=None, device="cpu"
        ) - plan_errors(uniform, samples, batch_size=256, max_neighbors=None, device="cpu")
        error = clustered_standard_error(change, agent_clusters(samples))
        assert math.isclose(trained[name].change, float(change.mean()), rel_tol=1e-4, abs_tol=1e-7)
        assert math.isclose(trained[name].change_standard_error, error, rel_tol=1e-4)


def test_the_test_split_is_only_reported(pool: Pool, splits: dict[str, SampleSet]):
    other_test = slice_of(load_split("thor", "test"), 48, seed=7)
    first = merge_curve(pool, splits, BUDGET, [2])
    second = merge_curve(pool, {**splits, "test": other_test}, BUDGET, [2])
    for a, b in zip(first, second, strict=True):
        assert a.scores["train"] == b.scores["train"]
        assert a.scores["val"] == b.scores["val"]
    assert first[1].scores["test"] != second[1].scores["test"]


def test_cli_writes_the_curve_and_names_a_bad_epochs_list(
    pool: Pool, tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    write_pool(tmp_path / "pool", pool.theta0, pool.members)
    out = tmp_path / "curve"
    args = ["merge-curve", "--target", "thor", "--pool-dir", str(tmp_path / "pool")]
    assert main([*args, "--epochs", "0,1", "--merge-lr", "0.05", "--out", str(out)]) == 0
    payload = json.loads((out / "merge_curve.json").read_text())
    assert [point["epochs"] for point in payload["points"]] == [0, 1]
    assert set(payload["constant_velocity_ade"]) == {"train", "val", "test"}
    assert payload["merge_lr"] == 0.05
    assert (out / "merge_curve.png").stat().st_size > 0
    printed = capsys.readouterr().out
    assert "constant velocity" in printed and "wrote" in printed
    assert main([*args, "--epochs", "0,one", "--out", str(out)]) == 2
    assert "--epochs" in capsys.readouterr().err
