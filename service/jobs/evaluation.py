"""What a job's metrics say: the merged model beside what the user could have had instead.

On both target val and test: the merged planner, the merge before its fine-tune (when
there was one), constant velocity (doing nothing clever) and the pool's best member.
The best member is chosen on target VAL, never on test, so its test figure is one a user
could really have got; `change_vs` gives the merged ADE relative to each alternative.
A split's `in_sample` names the candidates that trained on it (the merged planner on val
once its fine-tune was refit on train and val): their figures there are not held out.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import torch

from immp_core.baselines.constant_velocity import constant_velocity_plan
from immp_core.checkpoints import Checkpoint
from immp_core.data.samples import SampleSet
from immp_core.evaluate import PlanFunction, evaluate
from immp_core.merge import MergeResult
from immp_core.models.base import Planner
from immp_core.models.registry import architecture_class

BEST_MEMBER_RULE = "the pool member with the lowest target-val ADE"
EVALUATED_SPLITS = ("val", "test")


def _finite(metrics: dict[str, float]) -> dict[str, float]:
    # JSON (and the checkpoint header) hold finite numbers only.
    return {key: float(value) for key, value in metrics.items() if math.isfinite(value)}


def _model(theta0: Checkpoint, state: Mapping[str, torch.Tensor]) -> Planner:
    return _loaded(theta0.build_model(), state)


def _loaded(model: Planner, state: Mapping[str, torch.Tensor]) -> Planner:
    model.load_state_dict(state)
    return model


def _relative(merged: float, other: float | None) -> float | None:
    if other is None or not math.isfinite(merged) or not math.isfinite(other) or other == 0:
        return None
    return merged / other - 1.0


def evaluate_job(
    theta0: Checkpoint,
    member_ids: Sequence[str],
    members: Sequence[Checkpoint],
    splits: Mapping[str, SampleSet],
    result: MergeResult,
) -> dict[str, Any]:
    """`{"best_member", "target_val", "target_test"}` of a finished merge (JSON-ready)."""
    labels = [member["label"] for member in result.lineage["members"]]
    # One model, each member's state loaded in turn: building 50 planners cost more than
    # loading 50 states (every build runs the random initialisation first).
    member_model = theta0.build_model()
    member_val = [
        _finite(evaluate(_loaded(member_model, member.state), splits["val"])) for member in members
    ]
    # Only a last-stage member is a trained planner; an earlier stage's (a GameTheoretic
    # forecaster checkpoint) plans with theta_0's planner.
    last_stage = architecture_class(theta0.architecture).stages[-1]
    planners = [i for i, member in enumerate(members) if member.meta.component == last_stage]
    best = min(planners, key=lambda i: member_val[i].get("ade", math.inf))
    candidates: dict[str, Planner | PlanFunction] = {"merged": _model(theta0, result.state)}
    if result.state_before_finetune is not None:
        candidates["merged_before_finetune"] = _model(theta0, result.state_before_finetune)
    candidates["constant_velocity"] = constant_velocity_plan
    best_model = _loaded(member_model, members[best].state)
    evaluation: dict[str, Any] = {
        "best_member": {
            "checkpoint_id": member_ids[best],
            "label": labels[best],
            "rule": BEST_MEMBER_RULE,
        },
        "members_val_ade": {
            checkpoint_id: metrics.get("ade")
            for checkpoint_id, metrics in zip(member_ids, member_val, strict=True)
        },
    }
    refit = result.lineage.get("selected", {}).get("finetune_refit_epochs", 0) > 0
    for split in EVALUATED_SPLITS:
        samples = splits[split]
        scores = {name: _finite(evaluate(model, samples)) for name, model in candidates.items()}
        scores["best_member"] = (
            member_val[best] if split == "val" else _finite(evaluate(best_model, samples))
        )
        merged_ade = scores["merged"].get("ade", math.nan)
        evaluation[f"target_{split}"] = {
            "samples": len(samples),
            **scores,
            "change_vs": {
                name: _relative(merged_ade, scores[name].get("ade"))
                for name in scores
                if name != "merged"
            },
            "in_sample": ["merged"] if refit and split == "val" else [],
        }
    return evaluation
