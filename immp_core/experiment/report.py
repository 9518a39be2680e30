"""Table 1 files: results.json (everything), results.csv and results.md (mean ± std over seeds)."""

from __future__ import annotations

import csv
import json
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from immp_core.experiment.ranking import rho_text, source_ranking
from immp_core.experiment.runner import ExperimentResult, MethodRun
from immp_core.models.registry import architecture_class
from immp_core.run_conditions import run_conditions

TABLE_METRICS = ("ade", "cr", "fde", "mr", "jerk")  # the paper's column order, then jerk
CR_NOTE = (
    "CR = colliding (neighbour, step) pairs (plan to the neighbour's ground-truth position "
    "closer than 0.6 m) / valid (neighbour, step) pairs, averaged over test samples that "
    "have at least one valid pair."
)


def summarise(result: ExperimentResult) -> list[dict[str, Any]]:
    """One row per method in run order: mean and std of each metric over seeds."""
    grouped: dict[str, list[Any]] = defaultdict(list)
    for run in result.runs:
        grouped[run.method].append(run)
    rows = []
    for method, runs in grouped.items():
        row: dict[str, Any] = {
            "method": method,
            "label": runs[0].label,
            "cost": runs[0].cost,
            "seeds": len(runs),
            "seconds": float(np.mean([r.seconds for r in runs])),
        }
        for metric in TABLE_METRICS:
            values = np.array([r.metrics[metric] for r in runs])
            row[metric] = float(values.mean())
            row[f"{metric}_std"] = float(values.std(ddof=1)) if len(values) > 1 else 0.0
        rows.append(row)
    return rows


def source_rankings(
    runs: Sequence[MethodRun],
    val_ade_per_seed: Mapping[int, Mapping[str, float]],
    architecture: str,
) -> list[dict[str, Any]]:
    """For every run with learned weights (IMMP, each seed and granularity): its weights
    summed per source and rho against the zero-shot target val ADE of its seed's sources."""
    last_stage = architecture_class(architecture).stages[-1]
    return [
        {"method": run.method, "seed": run.seed}
        | source_ranking(run.weights, val_ade_per_seed.get(run.seed, {}), last_stage)
        for run in runs
        if run.weights
    ]


def ranking_lines(rankings: list[dict[str, Any]], val_ade: Mapping[str, float]) -> list[str]:
    """The Fig. 3 section of results.md: module-level IMMP, one weight column per seed.

    `val_ade` is the first seed's; where a seed's pool was its own (so were its sources'
    zero-shot scores), its cells give that seed's val ADE in brackets.
    """
    runs = [r for r in rankings if r["method"] == "immp"]
    if not runs or not val_ade:
        return []
    shared = all(r["val_ade"] == runs[0]["val_ade"] for r in runs)
    columns = " | ".join(f"Σw seed {r['seed']}" for r in runs)
    lines = [
        "## Source ranking (the paper's Fig. 3)",
        "",
        "IMMP's learned weights summed per source (all module groups and stages) beside each "
        "source's zero-shot target VAL ADE (its best-ADE checkpoint as it is).",
        "",
        f"| Source | Zero-shot val ADE ↓ | {columns} |",
        "|---|---|" + "---|" * len(runs),
    ]
    for source in sorted(val_ade, key=val_ade.__getitem__):
        weights = " | ".join(
            f"{r['total_weight'].get(source, 0.0):.3f}"
            + ("" if shared else f" ({r['val_ade'].get(source, float('nan')):.4f})")
            for r in runs
        )
        lines.append(f"| {source} | {val_ade[source]:.4f} | {weights} |")
    lines += [
        "",
        f"Spearman rho (higher Σw vs lower zero-shot val ADE): {_rhos_text(runs, 'spearman')}.",
        "",
        "Per member (each stage's weight averaged over the source's checkpoints, so a source "
        "holding more distinct checkpoints is not favoured; undefined at the uniform start): "
        f"{_rhos_text(runs, 'spearman_per_member')}.",
        "",
    ]
    return lines


def _rhos_text(runs: Sequence[Mapping[str, Any]], key: str) -> str:
    rhos = [r.get(key) for r in runs]
    per_seed = ", ".join(
        f"seed {r['seed']} {rho_text(rho)}" for r, rho in zip(runs, rhos, strict=True)
    )
    defined = [rho for rho in rhos if rho is not None]
    return per_seed + (f"; mean {np.mean(defined):.2f}" if defined else "")


def choice_lines(runs: Sequence[MethodRun]) -> list[str]:
    """Per row that chooses on target val, what it chose on each seed, in run order."""
    chosen: dict[str, list[str]] = {}
    for run in runs:
        if run.choices:
            chosen.setdefault(run.label, []).append(f"seed {run.seed}: {_choice_text(run.choices)}")
    if not chosen:
        return []
    lines = ["Chosen on target val:", ""]
    lines += [f"- {label}: {'; '.join(seeds)}" for label, seeds in chosen.items()]
    return [*lines, ""]


def _choice_text(choices: Mapping[str, Any]) -> str:
    parts = []
    if "best_epoch" in choices:
        start = choices.get("start_member")
        started = "" if start is None else f" from {start}"
        parts.append(f"weights of epoch {choices['best_epoch']}{started}")
    if "lambda" in choices:
        parts.append(f"lambda {choices['lambda']:g}")
    finetune = choices.get("finetune")
    if finetune is not None:
        error = finetune["val_gain_standard_error"]
        noise = "" if error is None else f" ± {error:.4f}"
        verdict = f"kept at lr {finetune['lr']:g}" if finetune["kept"] else "not kept"
        if finetune["kept"] and finetune.get("blend", 1.0) != 1.0:
            verdict += f", served at share {finetune['blend']:g} of its change"
        parts.append(f"fine-tune {verdict} (val gain {finetune['val_gain']:+.4f}{noise} m)")
    return ", ".join(parts) or "-"


def _budget_text(result: ExperimentResult) -> str:
    """The budget as run: `interval` is the one the pool kept (`Budget.pool_interval`)."""
    fields = asdict(result.budget)
    used = result.budget.pool_interval(result.architecture)
    if used != fields["interval"]:
        fields["interval"] = f"{used} ({result.architecture}'s; the budget's {fields['interval']})"
    return ", ".join(f"{k}={v}" for k, v in fields.items())


def _cell(row: dict[str, Any], metric: str) -> str:
    fmt = "{:.2e}" if metric == "cr" else "{:.4f}"
    text = fmt.format(row[metric])
    return text + (" ± " + fmt.format(row[f"{metric}_std"]) if row["seeds"] > 1 else "")


def write_reports(
    result: ExperimentResult,
    out_dir: Path,
    *,
    command: str,
    wall_seconds: float,
    seeds_planned: int | None = None,
) -> list[dict[str, Any]]:
    """The folder's tables; with fewer seeds done than `seeds_planned`, marked partial."""
    out_dir.mkdir(parents=True, exist_ok=True)
    planned = len(result.seeds) if seeds_planned is None else seeds_planned
    complete = len(result.seeds) >= planned
    rows = summarise(result)
    rankings = source_rankings(result.runs, result.source_val_ade_per_seed, result.architecture)
    payload = {
        "target": result.target,
        "architecture": result.architecture,
        "seeds": result.seeds,
        "seeds_planned": planned,
        "complete": complete,
        "sources": result.sources,
        "pool_members": result.pool_members,
        "budget": asdict(result.budget),
        "config": result.config,
        "command": command,
        "wall_seconds": wall_seconds,
        # A rerun reproduces these figures bit for bit only under the same conditions.
        **run_conditions(),
        "pool_seconds": result.pool_seconds,
        "pool_seeds": result.pool_seeds,
        "pool_interval": result.budget.pool_interval(result.architecture),
        "cr_definition": CR_NOTE,
        "summary": rows,
        "runs": [asdict(run) for run in result.runs],
        "source_val_ade": result.source_val_ade,
        "source_val_ade_per_seed": result.source_val_ade_per_seed,
        "source_ranking": rankings,
    }
    (out_dir / "results.json").write_text(json.dumps(payload, indent=1))
    with (out_dir / "results.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    best = {m: min(r[m] for r in rows) for m in TABLE_METRICS}
    lines = [
        f"# {result.target} / {result.architecture}: target test split",
        "",
        *(
            []
            if complete
            else [
                f"**Partial: {len(result.seeds)} of {planned} seeds done when this was "
                "written (the last seed rewrites this folder).**",
                "",
            ]
        ),
        f"Seeds {result.seeds}; sources {', '.join(result.sources)}; "
        f"pool of {len(result.pool_members)} checkpoints ({result.budget.pool}"
        + (
            f", forecaster {result.budget.forecaster_pool}"
            if any("/forecaster/" in label for label in result.pool_members)
            else ""
        )
        + ")"
        + (
            f", one pool per seed (built under seeds {result.pool_seeds})."
            if len(result.pool_seeds) > 1
            else f", one pool (seed {result.pool_seeds[0]}) shared by every seed."
        ),
        "",
        "| Method | ADE ↓ | Col. Rate ↓ | FDE ↓ | Miss Rate ↓ | Jerk ↓ | Cost | s/seed |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        cells = [
            f"**{_cell(row, m)}**" if row[m] == best[m] else _cell(row, m) for m in TABLE_METRICS
        ]
        lines.append(
            f"| {row['label']} | {' | '.join(cells)} | x{row['cost']} | {row['seconds']:.0f} |"
        )
    lines += [
        "",
        CR_NOTE,
        "",
        *ranking_lines(rankings, result.source_val_ade),
        *choice_lines(result.runs),
        f"Command: `{command}`",
        "",
        f"Wall time: {wall_seconds / 60:.1f} min (pool building {result.pool_seconds / 60:.1f} "
        "min of it). Budget: " + _budget_text(result),
        "",
        "Backbone config: " + ", ".join(f"{k}={v}" for k, v in sorted(result.config.items())),
        "",
    ]
    (out_dir / "results.md").write_text("\n".join(lines))
    return rows
