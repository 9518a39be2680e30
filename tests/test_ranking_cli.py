"""`immp ranking` on a finished experiment folder and its (tiny, real) pool."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pytest

from immp_core.cli import main
from immp_core.data.domains import load_split
from immp_core.evaluate import evaluate
from immp_core.experiment.budget import Budget
from immp_core.experiment.report import write_reports
from immp_core.experiment.runner import ExperimentResult, MethodRun
from immp_core.pool import load_pool

SOURCES = ("eth", "hotel")


def test_ranking_of_an_experiment_folder_uses_target_val(
    tmp_path: Path, tiny_premerge: Callable[[str, Path, int], None]
) -> None:
    pool_dir = tmp_path / "pool"
    for source in SOURCES:
        tiny_premerge(source, pool_dir, 1)
    result = ExperimentResult("thor", "gametheoretic", [0], list(SOURCES), [], Budget())
    metrics = {"ade": 0.5, "fde": 1.0, "cr": 0.0, "mr": 0.1, "jerk": 0.1}
    weights = {"eth/best_ade": {"ego": 0.3}, "hotel/best_ade": {"ego": 0.1}}
    result.runs.append(MethodRun("immp", "IMMP", 0, metrics, 1, 1.0, weights))
    write_reports(result, tmp_path, command="immp experiment", wall_seconds=1)

    assert main(["ranking", "--results", str(tmp_path)]) == 0
    written = json.loads((tmp_path / "ranking.json").read_text())
    val = load_split("thor", "val")
    expected = {
        m.meta.domain: evaluate(m.build_model(), val)["ade"]
        for m in load_pool(pool_dir, selections=["best_ade"]).last_stage_members()
    }
    assert written["source_val_ade"] == pytest.approx(expected)
    better_first = 1.0 if expected["eth"] < expected["hotel"] else -1.0
    assert written["source_ranking"][0]["spearman"] == pytest.approx(better_first)
    assert (tmp_path / "ranking.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_ranking_without_a_pool_uses_the_scores_the_run_recorded(tmp_path: Path) -> None:
    # No pool on disk: each seed's sources are ranked by that seed's recorded zero-shot
    # val ADE (a pool per seed: seed 1's order is the reverse of seed 0's).
    result = ExperimentResult("thor", "dipp", [0, 1], list(SOURCES), [], Budget())
    result.source_val_ade_per_seed = {0: {"eth": 0.5, "hotel": 0.6}, 1: {"eth": 0.7, "hotel": 0.6}}
    result.source_val_ade = result.source_val_ade_per_seed[0]
    metrics = {"ade": 0.5, "fde": 1.0, "cr": 0.0, "mr": 0.1, "jerk": 0.1}
    weights = {
        "eth/best_ade": {"ego": 0.3},
        "eth/epoch@3": {"ego": 0.3},
        "hotel/best_ade": {"ego": 0.4},
    }
    for seed in (0, 1):
        result.runs.append(MethodRun("immp", "IMMP", seed, metrics, 1, 1.0, weights))
    write_reports(result, tmp_path, command="immp experiment", wall_seconds=1)

    assert main(["ranking", "--results", str(tmp_path)]) == 0
    written = json.loads((tmp_path / "ranking.json").read_text())
    assert written["source_val_ade"] == {"eth": 0.5, "hotel": 0.6}
    seed0, seed1 = written["source_ranking"]
    # eth's two checkpoints sum to more than hotel's one, yet weigh less each.
    assert (seed0["spearman"], seed0["spearman_per_member"]) == (1.0, -1.0)
    assert (seed1["spearman"], seed1["spearman_per_member"]) == (-1.0, 1.0)


def test_ranking_names_the_missing_results(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["ranking", "--results", str(tmp_path)]) == 2
    assert "--results" in capsys.readouterr().err
    assert not (tmp_path / "ranking.json").exists()
