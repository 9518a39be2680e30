"""IMMP's merge without each source in turn, on a tiny real pool and small THÖR splits."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from immp_core.cli import main
from immp_core.data.domains import load_split
from immp_core.evaluate import evaluate
from immp_core.experiment.budget import Budget
from immp_core.experiment.ranking import spearman
from immp_core.experiment.source_ablation import source_ablation
from immp_core.merge import run_merge
from immp_core.pool import load_pool

SOURCES = ("eth", "hotel", "zara1")


@pytest.fixture(scope="module")
def tiny_pool(tmp_path_factory: pytest.TempPathFactory, tiny_premerge: Callable) -> Path:
    pool_dir = tmp_path_factory.mktemp("ablation") / "pool"
    for source in SOURCES:
        tiny_premerge(source, pool_dir, 2)
    return pool_dir


def _splits(small_thor_splits: tuple[Any, Any]) -> dict[str, Any]:
    train, val = small_thor_splits
    test = load_split("thor", "test")
    return {"train": train, "val": val, "test": test.subset(np.arange(0, len(test), 4))}


def test_each_merge_leaves_out_its_source(
    tiny_pool: Path, small_thor_splits: tuple[Any, Any]
) -> None:
    splits = _splits(small_thor_splits)
    pool = load_pool(tiny_pool)
    budget = Budget(merge_epochs=2, merge_init="uniform")
    zero_shot = {"eth": 0.9, "hotel": 0.8, "zara1": 0.7}
    payload = source_ablation(pool, splits, budget, zero_shot, seed=0)

    params = {**budget.merge_params("immp", "gametheoretic"), "seed": 0, "finetune_epochs": 0}
    for left_out in (None, "hotel"):
        members = [m for m in pool.members if m.meta.domain != left_out]
        merged = run_merge("immp", pool.theta0, members, splits["train"], splits["val"], params)
        model = pool.theta0.build_model()
        model.load_state_dict(merged.state)
        scores = {name: evaluate(model, splits[name])["ade"] for name in ("val", "test")}
        expected = payload["full"] if left_out is None else payload["without"]["hotel"]
        assert scores == pytest.approx(expected)
        if left_out is None:
            assert {label.split("/")[0] for label in merged.weights or {}} == set(SOURCES)
    for split in ("val", "test"):
        for source in SOURCES:
            lost = payload["without"][source][split] - payload["full"][split]
            assert payload["worth"][split][source] == pytest.approx(lost)
    worth = [payload["worth"]["val"][s] for s in SOURCES]
    weight = [payload["total_weight"][s] for s in SOURCES]
    assert payload["weight_vs_worth"] == spearman(weight, worth)
    per_member = [payload["weight_per_member"][s] for s in SOURCES]
    assert payload["weight_per_member_vs_worth"] == spearman(per_member, worth)
    assert payload["zero_shot_vs_worth"] == spearman([-zero_shot[s] for s in SOURCES], worth)


def test_the_command_writes_its_table_and_plot(
    tmp_path: Path, tiny_premerge: Callable, capsys: pytest.CaptureFixture[str]
) -> None:
    # THÖR's sources are the leave-one-scene-out sets and CrowdNav (`sources_for`).
    pool_dir = tmp_path / "pool"
    for source in ("ethucy-wo-eth", "ethucy-wo-hotel"):
        tiny_premerge(source, pool_dir, 1)
    out = tmp_path / "out"
    args = ["source-ablation", "--target", "thor", "--pool-dir", str(pool_dir)]
    options = ["--merge-init", "uniform", "--merge-epochs", "1", "--out", str(out)]
    assert main([*args, *options]) == 0
    written = json.loads((out / "source_ablation.json").read_text())
    assert written["sources"] == ["ethucy-wo-eth", "ethucy-wo-hotel"]
    val = load_split("thor", "val")
    best = load_pool(pool_dir, selections=["best_ade"]).last_stage_members()
    expected = {m.meta.domain: evaluate(m.build_model(), val)["ade"] for m in best}
    assert written["zero_shot_val_ade"] == pytest.approx(expected)
    assert (written["merge_params"]["init"], written["merge_params"]["epochs"]) == ("uniform", 1)
    assert (out / "source_ablation.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "without ethucy-wo-hotel" in capsys.readouterr().out


def test_a_pool_of_one_source_is_refused(
    tmp_path: Path, tiny_premerge: Callable, capsys: pytest.CaptureFixture[str]
) -> None:
    tiny_premerge("ethucy-wo-eth", tmp_path / "pool", 1)
    args = ["source-ablation", "--target", "thor", "--pool-dir", str(tmp_path / "pool")]
    assert main([*args, "--out", str(tmp_path / "out")]) == 2
    assert "holds 1 source(s) of 'thor'" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
