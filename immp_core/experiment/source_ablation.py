"""What each source is worth to IMMP's merge: the merge over the whole pool against the
merge over the pool less that source, and whether the learned weights know it.

The paper's Fig. 3 reads the weights summed per source as a ranking of the sources by
their zero-shot quality on the target. A merge weighs task vectors, not planners, so a
source that plans badly alone may still move the merge where the target needs it. Here
IMMP (no fine-tune) is learned over every source, then once more without each source in
turn, from the same start rule and seed; a source's worth is what the merge loses on the
target val split without it (the ADE without it minus the ADE with all). Spearman's rho
then says whether the full merge's summed weights, and the sources' zero-shot val ADE,
rank the sources by that worth. Test figures are reported, never chosen with.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import torch

from immp_core.data.samples import SampleSet
from immp_core.evaluate import evaluate
from immp_core.experiment.budget import Budget
from immp_core.experiment.ranking import source_ranking, spearman
from immp_core.merge import run_merge
from immp_core.pool import Pool

SPLITS = ("val", "test")


def _merge_scores(
    pool: Pool,
    left_out: str | None,
    splits: Mapping[str, SampleSet],
    params: dict[str, Any],
    device: torch.device | str,
) -> tuple[dict[str, float], dict[str, dict[str, float]]]:
    """IMMP over the pool's members but `left_out`'s: plan ADE per split, and its weights."""
    members = [m for m in pool.members if m.meta.domain != left_out]
    merged = run_merge(
        "immp", pool.theta0, members, splits["train"], splits["val"], params, device=device
    )
    model = pool.theta0.build_model().to(device)
    model.load_state_dict(merged.state)
    scores = {name: evaluate(model, splits[name], device=device)["ade"] for name in SPLITS}
    return scores, merged.weights or {}


def source_ablation(
    pool: Pool,
    splits: Mapping[str, SampleSet],
    budget: Budget,
    zero_shot_val_ade: Mapping[str, float],
    *,
    seed: int = 0,
    device: torch.device | str = "cpu",
    on_merge: Callable[[str | None, dict[str, float]], None] | None = None,
) -> dict[str, Any]:
    """The full merge's and each leave-one-source-out merge's val and test ADE, each
    source's worth on both splits, its summed weight in the full merge, and the rhos of
    the module docstring. `splits`: the target's train, val and test; `on_merge(left_out,
    scores)` after each merge (None: the full one)."""
    sources = sorted({m.meta.domain for m in pool.members})
    if len(sources) < 2:
        raise ValueError(f"a source ablation needs at least 2 sources, the pool holds {sources}")
    params = {
        **budget.merge_params("immp", pool.theta0.architecture),
        "seed": seed,
        "finetune_epochs": 0,
    }
    full, weights = _merge_scores(pool, None, splits, params, device)
    if on_merge is not None:
        on_merge(None, full)
    without: dict[str, dict[str, float]] = {}
    for source in sources:
        without[source], _ = _merge_scores(pool, source, splits, params, device)
        if on_merge is not None:
            on_merge(source, without[source])
    worth = {name: {s: without[s][name] - full[name] for s in sources} for name in SPLITS}
    # Fig. 3's sums, and the weight per member (which member counts do not sway).
    ranking = source_ranking(weights, zero_shot_val_ade, pool.last_stage)
    total_weight, per_member = ranking["total_weight"], ranking["weight_per_member"]
    worth_on_val = [worth["val"][s] for s in sources]
    scored = [s for s in sources if s in zero_shot_val_ade]
    return {
        "sources": sources,
        "full": full,
        "without": without,
        "worth": worth,
        "total_weight": total_weight,
        "weight_per_member": per_member,
        "zero_shot_val_ade": {s: float(zero_shot_val_ade[s]) for s in scored},
        # Higher weight against more worth; lower zero-shot ADE against more worth.
        "weight_vs_worth": spearman([total_weight.get(s, 0.0) for s in sources], worth_on_val),
        "weight_per_member_vs_worth": spearman(
            [per_member.get(s, 0.0) for s in sources], worth_on_val
        ),
        "zero_shot_vs_worth": spearman(
            [-zero_shot_val_ade[s] for s in scored], [worth["val"][s] for s in scored]
        ),
        "weight_vs_zero_shot": ranking["spearman"],
        "val_worth_vs_test_worth": spearman(worth_on_val, [worth["test"][s] for s in sources]),
        "merge_params": {k: v for k, v in params.items() if isinstance(v, int | float | str)},
    }
