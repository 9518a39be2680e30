"""Ensembles over per-source members, the paper's Ensemble-AVG and Ensemble-WTA baselines.

- `ensemble_avg`: every member plans every sample and the plans are averaged point by
  point. Inference cost: x N (N = number of members).
- `ensemble_wta` (winner takes all): the ONE member with the lowest ADE on the target
  validation split is chosen once, before testing, and only it plans afterwards.
  Inference cost: x 1 (the choice costs N validation passes, once). A per-sample winner
  would need the ground truth to pick it, i.e. read the answer at test time, so no
  per-sample choice is made here. The paper lists WTA at x7, which suggests its members
  all run at inference; our WTA therefore reports x1 where the paper reports x N.

Merges (every method of `merge_methods()`) give one planner: x 1.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from immp_core.checkpoints import Checkpoint, state_sha256
from immp_core.data.batch import Batch
from immp_core.data.samples import SampleSet
from immp_core.errors import InvalidParameterError
from immp_core.evaluate import evaluate
from immp_core.merge.compatibility import member_labels


class PlanAverage(nn.Module):
    """A planner whose plan is the point-wise mean of its members' plans."""

    def __init__(self, members: Sequence[nn.Module]) -> None:
        super().__init__()
        self.members = nn.ModuleList(members)

    def forward(self, batch: Batch) -> torch.Tensor:
        return torch.stack([member(batch) for member in self.members]).mean(dim=0)


@dataclass
class Ensemble:
    """A planner built from several members, its inference cost and how it was built."""

    model: nn.Module
    inference_cost: int  # planner forward passes per plan, relative to one model
    lineage: dict[str, Any]


def _members_lineage(members: Sequence[Checkpoint]) -> list[dict[str, Any]]:
    if not members:
        raise InvalidParameterError("an ensemble needs at least one member")
    return [
        {
            "label": label,
            "domain": ckpt.meta.domain,
            "selection": ckpt.meta.selection,
            "epoch": ckpt.meta.epoch,
            "state_sha256": state_sha256(ckpt.state),
        }
        for label, ckpt in zip(member_labels(members), members, strict=True)
    ]


def ensemble_avg(members: Sequence[Checkpoint]) -> Ensemble:
    """All members, plans averaged: x N at inference."""
    lineage = {"method": "ensemble_avg", "members": _members_lineage(members)}
    model = PlanAverage([ckpt.build_model() for ckpt in members]).eval()
    return Ensemble(model, len(members), lineage)


def ensemble_wta(
    members: Sequence[Checkpoint],
    target_val: SampleSet,
    *,
    batch_size: int = 256,
    max_neighbors: int | None = None,
    device: torch.device | str = "cpu",
) -> Ensemble:
    """The member with the lowest target-validation ADE (first on ties): x 1 at inference."""
    entries = _members_lineage(members)
    scores = []
    for ckpt in members:
        model = ckpt.build_model()
        scores.append(
            evaluate(model, target_val, batch_size, max_neighbors=max_neighbors, device=device)[
                "ade"
            ]
        )
    winner = min(range(len(members)), key=scores.__getitem__)
    lineage = {
        "method": "ensemble_wta",
        "members": entries,
        "val_ade": {entry["label"]: score for entry, score in zip(entries, scores, strict=True)},
        "selected": entries[winner]["label"],
    }
    return Ensemble(members[winner].build_model().to(device), 1, lineage)
