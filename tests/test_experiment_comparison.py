"""`immp results`: Table 1 across folders, each method against constant velocity, and the bar."""

from __future__ import annotations

from pathlib import Path

import pytest

from immp_core.cli import main
from immp_core.errors import InvalidParameterError
from immp_core.experiment.budget import Budget
from immp_core.experiment.comparison import (
    bar_verdict,
    comparison_markdown,
    load_setting,
    load_settings,
)
from immp_core.experiment.report import write_reports
from immp_core.experiment.runner import ExperimentResult, MethodRun

CV_ADE, CV_FDE = 0.5, 1.0


def _folder(
    root: Path,
    target: str,
    ades: dict[str, tuple[float, int]],
    seeds: int,
    budget: Budget | None = None,
    name: str | None = None,
) -> Path:
    """A folder as `immp experiment` writes it: CV at 0.5 / 1.0, each method at its ADE
    (FDE twice it) and inference cost on every seed."""
    result = ExperimentResult(target, "dipp", list(range(seeds)), ["eth"], [], budget or Budget())
    for seed in range(seeds):
        for method, (ade, cost) in {"constant_velocity": (CV_ADE, 1), **ades}.items():
            metrics = {"ade": ade, "fde": 2 * ade, "cr": 0.01, "mr": 0.5, "jerk": 0.1}
            result.runs.append(MethodRun(method, method.title(), seed, metrics, cost, 1.0))
    folder = root / (name or f"{target}-dipp")
    write_reports(result, folder, command="immp experiment", wall_seconds=1)
    return folder


def test_every_method_is_given_against_constant_velocity(tmp_path: Path) -> None:
    folder = _folder(tmp_path, "thor", {"target_only": (0.45, 1), "immp_finetune": (0.4, 1)}, 3)
    table = comparison_markdown([load_setting(folder)])
    ade, fde = table.split("| FDE |")
    assert "| Target_Only | 0.4500 ± 0.0000 (-10.0 %) |" in ade
    assert "| Target_Only | 0.9000 ± 0.0000 (-10.0 %) |" in fde
    assert "| Immp_Finetune | 0.4000 ± 0.0000 (-20.0 %) |" in ade


def test_the_bar_needs_five_percent_the_best_x1_row_and_three_seeds(tmp_path: Path) -> None:
    met = _folder(tmp_path, "a", {"domain_adaptation": (0.47, 1), "immp_finetune": (0.46, 1)}, 3)
    assert bar_verdict(load_setting(met)).endswith("**bar met**")
    # an ensemble of x6 inference cost below it does not count against it
    costly = _folder(tmp_path, "b", {"ensemble_avg": (0.4, 6), "immp_finetune": (0.46, 1)}, 3)
    assert bar_verdict(load_setting(costly)).endswith("**bar met**")
    rival = _folder(tmp_path, "c", {"domain_adaptation": (0.45, 1), "immp_finetune": (0.46, 1)}, 3)
    verdict = bar_verdict(load_setting(rival))
    assert "Domain_Adaptation (0.4500 against 0.4600)" in verdict
    assert verdict.endswith("**bar missed**")
    short = _folder(tmp_path, "d", {"immp_finetune": (0.48, 1)}, 3)  # -4 %
    assert bar_verdict(load_setting(short)).endswith("**bar missed**")
    one_seed = _folder(tmp_path, "e", {"immp_finetune": (0.4, 1)}, 1)
    assert bar_verdict(load_setting(one_seed)).endswith("bar met on fewer than 3 seeds")
    # IMMP's own merges are not rivals: a fine-tune not kept leaves IMMP + Finetune equal
    # to the merge, and a granularity ablation's merges are IMMP too
    own = {"immp": (0.46, 1), "immp_parameter": (0.45, 1), "immp_finetune": (0.46, 1)}
    assert bar_verdict(load_setting(_folder(tmp_path, "f", own, 3))).endswith("**bar met**")
    # but a baseline whose name merely starts like it is one
    other = {"immpish": (0.45, 1), "immp_finetune": (0.46, 1)}
    assert bar_verdict(load_setting(_folder(tmp_path, "g", other, 3))).endswith("**bar missed**")


def test_the_verdict_gives_the_ranking_summed_and_per_member(tmp_path: Path) -> None:
    folder = _folder(tmp_path, "thor", {"immp_finetune": (0.4, 1)}, 1)
    setting = load_setting(folder)
    setting.payload["source_ranking"] = [
        {"method": "immp", "seed": 0, "spearman": 0.5, "spearman_per_member": -0.25},
        {"method": "immp_model", "seed": 0, "spearman": 0.9, "spearman_per_member": 0.9},
    ]
    assert "source ranking Spearman 0.50 (per member -0.25)" in bar_verdict(setting)
    setting.payload["source_ranking"][0]["spearman_per_member"] = None
    assert "source ranking Spearman 0.50: " in bar_verdict(setting)


def test_the_command_writes_the_table_and_the_plot(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    first = _folder(tmp_path, "thor", {"immp_finetune": (0.4, 1)}, 3)
    second = _folder(tmp_path, "zara2", {"immp_finetune": (0.49, 1)}, 2)
    out, plot = tmp_path / "table.md", tmp_path / "table.png"
    assert main(["results", str(first), str(second), "--out", str(out), "--plot", str(plot)]) == 0
    assert "| ADE | thor-dipp | zara2-dipp |" in out.read_text()
    assert out.read_text() == capsys.readouterr().out
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_folder_without_results_is_refused_by_name(tmp_path: Path) -> None:
    with pytest.raises(InvalidParameterError, match=r"results: .*results\.json does not exist"):
        load_setting(tmp_path)


def test_an_ablations_folders_are_told_apart_by_what_their_budgets_change(tmp_path: Path) -> None:
    ades = {"immp_finetune": (0.4, 1)}
    full = _folder(tmp_path, "thor", ades, 1, name="full")
    ade_only = _folder(tmp_path, "thor", ades, 1, Budget(pool="best_ade"), name="ade-only")
    other = _folder(tmp_path, "zara2", ades, 1)
    names = [setting.name for setting in load_settings([full, ade_only, other])]
    assert names == [
        "thor-dipp (pool all_metrics_epochs)",
        "thor-dipp (pool best_ade)",
        "zara2-dipp",
    ]
    # the same budget twice (another pool, another commit): the folders tell them apart
    again = _folder(tmp_path, "thor", ades, 1, name="again")
    names = [setting.name for setting in load_settings([full, again])]
    assert names == [f"thor-dipp ({full})", f"thor-dipp ({again})"]
