"""Do IMMP's learned weights rank the sources as their zero-shot target val ADE does?

The paper's Fig. 3: the merge weights summed per source domain are larger for the sources
whose planners already do well on the target. Here each source's zero-shot score is the
target VAL plan ADE of its best-ADE checkpoint (never the test split), and the agreement
is Spearman's rank correlation between "higher summed weight" and "lower zero-shot ADE".

A sum also counts checkpoints: a pool stores each distinct checkpoint once, so one source
may hold 4 and another 8, and even the uniform start (1/|P| each) ranks them by that
count. So each ranking also gives the weight per member: each stage's summed weight over
the source's checkpoints of that stage, divided by their number, added over the stages.
It is equal for every source at the uniform start, and ranks only what the merge learned.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from immp_core.checkpoints import Checkpoint
from immp_core.evaluate import evaluate


def average_ranks(values: Sequence[float]) -> np.ndarray:
    """Ranks 1..n of `values` (smallest first); tied values share the mean of their ranks."""
    array = np.asarray(values, dtype=float)
    order = np.argsort(array, kind="stable")
    ranks = np.empty(len(array))
    start = 0
    while start < len(array):
        end = start
        while end + 1 < len(array) and array[order[end + 1]] == array[order[start]]:
            end += 1
        ranks[order[start : end + 1]] = (start + end) / 2 + 1
        start = end + 1
    return ranks


def spearman(x: Sequence[float], y: Sequence[float]) -> float | None:
    """Spearman's rho: the Pearson correlation of the average ranks; None where undefined
    (fewer than two values, or one side constant)."""
    if len(x) != len(y):
        raise ValueError(f"spearman needs paired values, got {len(x)} and {len(y)}")
    if len(x) < 2:
        return None
    rx, ry = average_ranks(x) - (len(x) + 1) / 2, average_ranks(y) - (len(y) + 1) / 2
    denominator = float(np.sqrt((rx**2).sum() * (ry**2).sum()))
    return float((rx * ry).sum()) / denominator if denominator > 0 else None


def source_of(label: str) -> str:
    """The source domain of a merge-weight row (`member_label`: "<domain>/<selection>...")."""
    return label.split("/")[0]


def zero_shot_val_ade(
    best_members: Sequence[Checkpoint], splits: Mapping[str, Any], device: torch.device
) -> dict[str, float]:
    """Each source's best-ADE checkpoint, as it is, on the target VAL split: source -> ADE."""
    return {
        member.meta.domain: evaluate(member.build_model(), splits["val"], device=device)["ade"]
        for member in best_members
    }


def summed_weights(weights: Mapping[str, Mapping[str, float]]) -> dict[str, dict[str, float]]:
    """source -> weight column (module group, "forecaster/..." for an earlier stage's) ->
    the sum of that column over the source's checkpoints."""
    sums: dict[str, dict[str, float]] = {}
    for label, row in weights.items():
        per_group = sums.setdefault(source_of(label), {})
        for group, value in row.items():
            per_group[group] = per_group.get(group, 0.0) + value
    return sums


def _stage_of(group: str, last_stage: str) -> str:
    stage, sep, _ = group.partition("/")
    return stage if sep else last_stage


def checkpoints_per_stage(
    weights: Mapping[str, Mapping[str, float]], last_stage: str
) -> dict[str, dict[str, int]]:
    """stage -> source -> how many of the source's checkpoints carry weights of that stage."""
    counts: dict[str, dict[str, int]] = {}
    for label, row in weights.items():
        for stage in {_stage_of(group, last_stage) for group in row}:
            per_source = counts.setdefault(stage, {})
            per_source[source_of(label)] = per_source.get(source_of(label), 0) + 1
    return counts


def rho_text(rho: float | None) -> str:
    """A Spearman rho as reports and plots print it."""
    return "undefined" if rho is None else f"{rho:.2f}"


def source_ranking(
    weights: Mapping[str, Mapping[str, float]], val_ade: Mapping[str, float], last_stage: str
) -> dict[str, Any]:
    """Summed weights per source and group, per component and in total, and Spearman's rho
    between each source's summed weight and its negated zero-shot val ADE; the same rho
    for the weight per member, which member counts do not sway.

    A weight column "<stage>/<group>" belongs to that earlier stage (a GameTheoretic
    forecaster), a plain one to `last_stage`. rho is over the sources both sides know.
    """
    per_group = summed_weights(weights)
    ranked = [source for source in val_ade if source in per_group]
    negated_ade = [-val_ade[s] for s in ranked]
    components: dict[str, dict[str, float]] = {}
    for source, groups in per_group.items():
        for group, value in groups.items():
            per_source = components.setdefault(_stage_of(group, last_stage), {})
            per_source[source] = per_source.get(source, 0.0) + value
    total = {source: float(sum(groups.values())) for source, groups in per_group.items()}
    # The weight per member: each stage's sum over the source's checkpoints of that stage,
    # divided by their number, added over the stages.
    counts = checkpoints_per_stage(weights, last_stage)
    per_member: dict[str, float] = {}
    for stage, sums in components.items():
        for source, value in sums.items():
            per_member[source] = per_member.get(source, 0.0) + value / counts[stage][source]
    return {
        "summed_weights": per_group,
        "total_weight": total,
        "component_weight": components,
        "val_ade": {source: float(val_ade[source]) for source in ranked},
        "spearman": spearman([total[s] for s in ranked], negated_ade),
        "weight_per_member": per_member,
        "spearman_per_member": spearman([per_member[s] for s in ranked], negated_ade),
        "component_spearman": {
            stage: spearman([sums.get(s, 0.0) for s in ranked], negated_ade)
            for stage, sums in components.items()
        },
    }
