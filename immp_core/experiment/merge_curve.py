"""How IMMP's learned merge moves each target split as its weights train, epoch by epoch.

Early stopping keeps the merge weights best on the target VAL split. Where val is small
(a few dozen agents) it may disagree with the splits around it in time, and the weights
then stay at their start (the budget's `merge_init`: the member best on val, or the
uniform start, = Averaging) whatever training would have reached. This measures that:
the merge trained with `keep="last"` (every epoch at the constant rate, val deciding
nothing) for each number of epochs asked, the runs sharing one trajectory (batch order
is seeded per epoch), and each state's plan ADE on train, val and test. The change
against the start comes with its agent-clustered standard error (`merge.significance`),
as the fine-tune's acceptance measures val's noise.

A diagnosis, not a choice: nothing here feeds back into any method, and the test split
is only read to report.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from immp_core.baselines.constant_velocity import constant_velocity_plan
from immp_core.data.samples import SampleSet
from immp_core.evaluate import evaluate
from immp_core.experiment.budget import Budget
from immp_core.merge import run_merge
from immp_core.merge.significance import agent_clusters, clustered_standard_error
from immp_core.merge.validation import plan_errors
from immp_core.pool import Pool

SPLITS = ("train", "val", "test")


@dataclass(frozen=True)
class SplitScore:
    """One split's plan ADE, and its change against the start with that change's
    agent-clustered standard error (negative: better than the start)."""

    ade: float
    change: float
    change_standard_error: float


@dataclass(frozen=True)
class CurvePoint:
    epochs: int  # merge-weight epochs trained (0: the start)
    scores: dict[str, SplitScore]  # split -> score


def merge_curve(
    pool: Pool,
    splits: Mapping[str, SampleSet],
    budget: Budget,
    epochs: Sequence[int],
    *,
    seed: int = 0,
    device: torch.device | str = "cpu",
    on_point: Callable[[CurvePoint], None] | None = None,
) -> list[CurvePoint]:
    """The merge after each of `epochs` (sorted, 0 first) merge-weight epochs, scored on
    every split of `splits` (train, val, test). The merge learns on train and val as any
    IMMP merge does (weights on train; val only recorded here); no fine-tune."""
    wanted = sorted(set(epochs) | {0})
    clusters = {name: agent_clusters(splits[name]) for name in SPLITS}
    architecture = pool.theta0.architecture
    base = {
        **budget.merge_params("immp", architecture),
        "seed": seed,
        "finetune_epochs": 0,
        "keep": "last",
    }
    start: dict[str, np.ndarray] = {}
    points = []
    for count in wanted:
        merged = run_merge(
            "immp",
            pool.theta0,
            pool.members,
            splits["train"],
            splits["val"],
            {**base, "epochs": count},
            device=device,
        )
        model = pool.theta0.build_model().to(device)
        model.load_state_dict(merged.state)
        scores = {}
        for name in SPLITS:
            errors = _errors(model, splits[name], device)
            start.setdefault(name, errors)
            change = errors - start[name]
            scores[name] = SplitScore(
                float(errors.mean()),
                float(change.mean()),
                clustered_standard_error(change, clusters[name]),
            )
        point = CurvePoint(count, scores)
        points.append(point)
        if on_point is not None:
            on_point(point)
    return points


def constant_velocity_ade(splits: Mapping[str, SampleSet]) -> dict[str, float]:
    """Each split's constant-velocity plan ADE, the floor every planner is read against."""
    return {name: evaluate(constant_velocity_plan, splits[name])["ade"] for name in SPLITS}


def curve_payload(points: Sequence[CurvePoint], constant_velocity: Mapping[str, float]) -> dict:
    """The curve as JSON: per point, per split, ADE, change and its standard error."""
    rows: list[dict[str, Any]] = [asdict(point) for point in points]
    return {"constant_velocity_ade": dict(constant_velocity), "points": rows}


def _errors(model: torch.nn.Module, samples: SampleSet, device: torch.device | str) -> np.ndarray:
    return plan_errors(model, samples, batch_size=256, max_neighbors=None, device=device)
