"""Table 1 across experiment folders: every method beside constant velocity, per setting.

Each `immp experiment` folder is one target and backbone; this puts their summaries side
by side, each method's ADE and FDE as the mean over seeds with its change against
constant velocity on the same test windows, and states the bar: IMMP + Finetune at least
`BAR_PERCENT` below constant velocity and below every other method of inference cost x1.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, replace
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from immp_core.errors import InvalidParameterError

BAR_PERCENT = 5.0
BAR_SEEDS = 3  # the bar is on the mean of this many seeds
REFERENCE = "constant_velocity"
CANDIDATE = "immp_finetune"
# IMMP's own merge rows (module level and the granularity ablation's): IMMP + Finetune is
# one of them fine-tuned, and is that merge itself wherever its fine-tune was not kept, so
# they are not rivals (the bar names Target only, the adaptation and merging baselines).
OWN_MERGE = "immp"


@dataclass(frozen=True)
class Setting:
    """One experiment folder: its name (target-backbone) and its results.json."""

    name: str
    payload: dict[str, Any]

    @cached_property
    def rows(self) -> dict[str, dict[str, Any]]:
        return {row["method"]: row for row in self.payload["summary"]}

    def change(self, method: str, metric: str) -> float:
        """`method`'s mean `metric` against constant velocity's, in percent."""
        rows = self.rows
        return 100.0 * (rows[method][metric] / rows[REFERENCE][metric] - 1.0)

    def seeds_text(self) -> str:
        seeds = self.payload["seeds"]
        planned = self.payload.get("seeds_planned", len(seeds))
        text = f"{len(seeds)} seed{'s' if len(seeds) != 1 else ''}"
        if len(seeds) < planned:
            text += f" of {planned} (partial)"
        if len(self.payload.get("pool_seeds", [])) > 1:
            text += ", a pool per seed"
        return text

    def spearman(self, key: str = "spearman") -> float | None:
        """Mean Spearman rho of module-level IMMP's summed weights over seeds (Fig. 3);
        `key="spearman_per_member"`: of its weight per member (rankings made before it
        have none)."""
        rhos = [
            r[key]
            for r in self.payload.get("source_ranking", [])
            if r["method"] == "immp" and r.get(key) is not None
        ]
        return float(np.mean(rhos)) if rhos else None


def load_setting(folder: Path) -> Setting:
    path = folder / "results.json"
    if not path.is_file():
        raise InvalidParameterError(f"results: {path} does not exist (not an experiment folder)")
    payload = json.loads(path.read_text())
    if REFERENCE not in {row["method"] for row in payload.get("summary", [])}:
        raise InvalidParameterError(f"results: {path} has no constant velocity row")
    return Setting(f"{payload['target']}-{payload['architecture']}", payload)


def load_settings(folders: Sequence[Path]) -> list[Setting]:
    """Each folder's setting, named target-backbone. Settings that share that name (the
    folders of an ablation) are told apart by the budget entries in which they differ, or,
    where two of them share a budget too, by their folders."""
    settings = [load_setting(folder) for folder in folders]
    groups: dict[str, list[int]] = {}
    for index, setting in enumerate(settings):
        groups.setdefault(setting.name, []).append(index)
    for name, indices in groups.items():
        if len(indices) < 2:
            continue
        budgets = [settings[i].payload.get("budget", {}) for i in indices]
        keys = list(dict.fromkeys(key for budget in budgets for key in budget))
        differing = [
            key for key in keys if len({json.dumps(budget.get(key)) for budget in budgets}) > 1
        ]
        labels = [", ".join(f"{key} {budget.get(key)}" for key in differing) for budget in budgets]
        if len(set(labels)) < len(labels):
            labels = [str(folders[i]) for i in indices]
        for index, label in zip(indices, labels, strict=True):
            settings[index] = replace(settings[index], name=f"{name} ({label})")
    return settings


def _cell(setting: Setting, method: str, metric: str) -> str:
    row = setting.rows.get(method)
    if row is None:
        return "-"
    text = f"{row[metric]:.4f}"
    if row["seeds"] > 1:
        text += f" ± {row[f'{metric}_std']:.4f}"
    if method != REFERENCE:
        text += f" ({setting.change(method, metric):+.1f} %)"
    return text


def bar_verdict(setting: Setting) -> str:
    """Whether IMMP + Finetune is `BAR_PERCENT` below CV (ADE and FDE) and below every
    other x1 method but IMMP's own merges on mean ADE; the rows that beat it, and by how
    much, where not."""
    rows = setting.rows
    if CANDIDATE not in rows:
        return f"{setting.name}: no IMMP + Finetune row"
    ade, fde = setting.change(CANDIDATE, "ade"), setting.change(CANDIDATE, "fde")
    rivals = [
        row
        for method, row in rows.items()
        if method not in (CANDIDATE, REFERENCE) and row["cost"] == 1
        if method != OWN_MERGE and not method.startswith(f"{OWN_MERGE}_")
        if row["ade"] <= rows[CANDIDATE]["ade"]
    ]
    met = ade <= -BAR_PERCENT and fde <= -BAR_PERCENT and not rivals
    text = (
        f"{setting.name} ({setting.seeds_text()}): IMMP + Finetune {ade:+.1f} % ADE, "
        f"{fde:+.1f} % FDE against constant velocity"
    )
    if rivals:
        text += "; at or below it on ADE: " + ", ".join(
            f"{row['label']} ({row['ade']:.4f} against {rows[CANDIDATE]['ade']:.4f})"
            for row in rivals
        )
    rho = setting.spearman()
    if rho is not None:
        text += f"; source ranking Spearman {rho:.2f}"
        per_member = setting.spearman("spearman_per_member")
        if per_member is not None:
            text += f" (per member {per_member:.2f})"
    if not met:
        return text + ": **bar missed**"
    if len(setting.payload["seeds"]) < BAR_SEEDS:
        return text + f": bar met on fewer than {BAR_SEEDS} seeds"
    return text + ": **bar met**"


def comparison_markdown(settings: list[Setting]) -> str:
    """One ADE and one FDE table (a column per setting), then the verdicts."""
    methods: dict[str, str] = {}
    for setting in settings:
        for row in setting.payload["summary"]:
            methods.setdefault(row["method"], row["label"])
    header = " | ".join(s.name for s in settings)
    lines = [
        "Target test split, mean ± std over seeds, metres; in brackets the change against "
        "constant velocity on the same windows.",
    ]
    for metric in ("ade", "fde"):
        lines += [
            "",
            f"| {metric.upper()} | {header} |",
            "|---|" + "---|" * len(settings),
        ]
        for method, label in methods.items():
            cells = " | ".join(_cell(s, method, metric) for s in settings)
            lines.append(f"| {label} | {cells} |")
    lines += ["", f"The bar ({BAR_PERCENT:.0f} % below constant velocity, best x1 row):", ""]
    lines += [f"- {bar_verdict(s)}" for s in settings]
    return "\n".join(lines) + "\n"
