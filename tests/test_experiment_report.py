"""The Table 1 writer: mean and std over seeds, files in the layout, the weight heatmap."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import torch

from immp_core.experiment.budget import Budget
from immp_core.experiment.plots import plot_source_ranking, plot_weight_heatmap
from immp_core.experiment.report import summarise, write_reports
from immp_core.experiment.runner import ExperimentResult, MethodRun


def _result() -> ExperimentResult:
    result = ExperimentResult(
        "thor",
        "gametheoretic",
        [0, 1],
        ["crowdnav"],
        ["crowdnav:best_ade:3"],
        Budget(),
        config={"hidden": 64, "imitation_loss": "displacement"},
    )
    for seed, ade in ((0, 0.5), (1, 0.7)):
        metrics = {"ade": ade, "fde": 2 * ade, "cr": 0.01, "mr": 0.5, "jerk": 0.1}
        result.runs.append(MethodRun("immp", "IMMP", seed, metrics, 1, 10.0))
        result.runs.append(
            MethodRun("ensemble_avg", "Ensemble-AVG", seed, {**metrics, "ade": 0.9}, 6, 4.0)
        )
    return result


def test_summary_is_mean_and_sample_std_over_seeds() -> None:
    rows = {row["method"]: row for row in summarise(_result())}
    assert rows["immp"]["ade"] == pytest.approx(0.6)
    assert rows["immp"]["ade_std"] == pytest.approx(0.1414213, rel=1e-5)
    assert rows["immp"]["fde"] == pytest.approx(1.2)
    assert rows["ensemble_avg"]["ade_std"] == 0.0
    assert rows["ensemble_avg"]["cost"] == 6


def test_reports_are_written_in_table_layout(tmp_path: Path) -> None:
    write_reports(_result(), tmp_path, command="immp experiment --target thor", wall_seconds=60)
    table = (tmp_path / "results.md").read_text()
    assert "| Method | ADE ↓ | Col. Rate ↓ | FDE ↓ | Miss Rate ↓ | Jerk ↓ | Cost |" in table
    assert "| IMMP | **0.6000 ± 0.1414** |" in table
    assert "x6" in table
    assert "Backbone config: hidden=64, imitation_loss=displacement" in table
    payload = json.loads((tmp_path / "results.json").read_text())
    assert payload["config"]["imitation_loss"] == "displacement"
    assert len(payload["runs"]) == 4 and payload["command"].startswith("immp experiment")
    # What a bit-for-bit rerun needs: trained checkpoints depend on the thread count.
    assert payload["torch_threads"] == torch.get_num_threads()
    assert payload["openmp_waits"]
    with (tmp_path / "results.csv").open() as handle:
        assert [row["method"] for row in csv.DictReader(handle)] == ["immp", "ensemble_avg"]


def test_a_folder_written_before_the_last_seed_says_it_is_partial(tmp_path: Path) -> None:
    write_reports(_result(), tmp_path, command="immp experiment", wall_seconds=60, seeds_planned=3)
    assert "**Partial: 2 of 3 seeds done" in (tmp_path / "results.md").read_text()
    payload = json.loads((tmp_path / "results.json").read_text())
    assert payload["complete"] is False and payload["seeds_planned"] == 3
    write_reports(_result(), tmp_path, command="immp experiment", wall_seconds=60, seeds_planned=2)
    assert "Partial" not in (tmp_path / "results.md").read_text()
    assert json.loads((tmp_path / "results.json").read_text())["complete"] is True


def test_weight_heatmap_is_a_png(tmp_path: Path) -> None:
    weights = {
        "crowdnav:best_ade": {"ego": 0.2, "surr": -0.1, "inter": 0.3, "else": 0.05},
        "thor:epoch:4": {"ego": 0.1, "surr": 0.4, "inter": 0.0, "else": 0.2},
    }
    out = tmp_path / "w.png"
    plot_weight_heatmap(weights, out, "test")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_reports_rank_the_sources_by_summed_weight_beside_zero_shot_val_ade(
    tmp_path: Path,
) -> None:
    result = _result()
    result.sources = ["crowdnav", "thor"]
    result.source_val_ade = {"crowdnav": 0.8, "thor": 0.4}
    result.source_val_ade_per_seed = {0: result.source_val_ade, 1: result.source_val_ade}
    for run, thor_weight in zip(
        [r for r in result.runs if r.method == "immp"], (0.6, 0.1), strict=True
    ):
        run.weights = {
            "crowdnav/best_ade": {"ego": 0.2, "surr": 0.1},
            "thor/best_ade": {"ego": thor_weight, "surr": 0.0},
        }
    write_reports(result, tmp_path, command="immp experiment", wall_seconds=1)
    payload = json.loads((tmp_path / "results.json").read_text())
    assert payload["source_val_ade"] == {"crowdnav": 0.8, "thor": 0.4}
    rankings = payload["source_ranking"]
    assert [(r["method"], r["seed"], r["spearman"]) for r in rankings] == [
        ("immp", 0, pytest.approx(1.0)),
        ("immp", 1, pytest.approx(-1.0)),
    ]
    assert rankings[0]["total_weight"] == pytest.approx({"crowdnav": 0.3, "thor": 0.6})
    table = (tmp_path / "results.md").read_text()
    assert "| Source | Zero-shot val ADE ↓ | Σw seed 0 | Σw seed 1 |" in table
    assert "| thor | 0.4000 | 0.600 | 0.100 |" in table
    assert "seed 0 1.00, seed 1 -1.00; mean 0.00." in table
    # One checkpoint per source here, so per member ranks as the sums do.
    assert "not favoured; undefined at the uniform start): seed 0 1.00, seed 1 -1.00" in table
    out = tmp_path / "ranking.png"
    plot_source_ranking(rankings[0], out, "test")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # A ranking made before the weight per member (a committed folder) still plots.
    older = {k: v for k, v in rankings[0].items() if not k.endswith("per_member")}
    plot_source_ranking(older, tmp_path / "older.png", "test")
    assert (tmp_path / "older.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_reports_give_the_pool_interval_the_backbone_used(tmp_path: Path) -> None:
    result = _result()
    result.architecture, result.budget = "dtpp", Budget(interval=2)
    write_reports(result, tmp_path, command="immp experiment", wall_seconds=1)
    assert "interval=1 (dtpp's; the budget's 2)" in (tmp_path / "results.md").read_text()
    assert json.loads((tmp_path / "results.json").read_text())["pool_interval"] == 1


def test_results_md_says_what_each_seed_chose_on_val(tmp_path: Path) -> None:
    result = _result()
    metrics = {"ade": 0.6, "fde": 1.2, "cr": 0.01, "mr": 0.5, "jerk": 0.1}
    for seed, kept, blend in ((0, True, 1.0), (1, False, 1.0), (2, True, 0.5)):
        finetune = {
            "blend": blend,
            "val_ade": 0.5,
            "lr": 3e-4,
            "kept": kept,
            "refit_epochs": 4 if kept else 0,
            "val_gain": 0.0123 if kept else 0.0004,
            "val_gain_standard_error": 0.0051 if kept else None,
        }
        result.runs.append(
            MethodRun(
                "immp_finetune",
                "IMMP + Finetune",
                seed,
                metrics,
                1,
                1.0,
                None,
                {"finetune": finetune},
            )
        )
    result.runs[0].choices = {"best_epoch": 7, "val_ade": 0.51}
    write_reports(result, tmp_path, command="immp experiment", wall_seconds=1.0)
    text = (tmp_path / "results.md").read_text()
    assert "- IMMP: seed 0: weights of epoch 7\n" in text
    assert (
        "- IMMP + Finetune: seed 0: fine-tune kept at lr 0.0003 (val gain +0.0123 ± 0.0051 m); "
        "seed 1: fine-tune not kept (val gain +0.0004 m); seed 2: fine-tune kept at lr 0.0003, "
        "served at share 0.5 of its change (val gain +0.0123 ± 0.0051 m)\n"
    ) in text
    assert "Ensemble-AVG:" not in text
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["runs"][-2]["choices"]["finetune"]["kept"] is False
