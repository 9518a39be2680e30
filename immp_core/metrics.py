"""Planning metrics: the one definition of ADE, FDE, CR, MR and jerk used everywhere.

`plan_metrics` turns one batch into sums and counts; `MetricAccumulator` adds them up
over batches so that the result does not depend on how the samples were batched.

- ADE: mean over the 12 steps of the L2 distance between plan and ego ground truth,
  averaged over samples.
- FDE: L2 distance at the last step, averaged over samples.
- MR: fraction of samples whose final error exceeds 0.5 m.
- CR: for each sample, the number of (neighbour, step) pairs at which the plan comes
  closer than 0.6 m to that neighbour's ground-truth position, divided by the number
  of valid pairs (real neighbour, present at that step). This per-sample fraction is
  averaged over the samples that have at least one valid pair; samples with no
  neighbour in the future window are left out of the denominator. A split where no
  sample has any valid pair has CR 0 (nothing to collide with).
- jerk: mean norm of the third finite difference of the 12 plan points divided by
  0.4^3, in m/s^3 (9 values per plan), averaged over samples.
"""

from __future__ import annotations

import torch

from immp_core import STEP_SECONDS
from immp_core.data.batch import Batch
from immp_core.errors import ImmpError

COLLISION_DISTANCE = 0.6  # metres
MISS_DISTANCE = 0.5  # metres
METRIC_NAMES = ("ade", "fde", "cr", "mr", "jerk")


def plan_metrics(plan: torch.Tensor, batch: Batch) -> dict[str, float]:
    """Per-batch sums and counts of every metric for `plan` (B, 12, 2) in the ego frame.

    Keys: ade_sum, fde_sum, miss_sum, jerk_sum, samples (the ADE/FDE/MR/jerk
    denominator), cr_sum (sum of per-sample collision fractions) and cr_samples (its
    denominator: samples with at least one valid (neighbour, step) pair).
    """
    plan = plan.detach().to(batch.ego_future.device, torch.float32)
    error = torch.linalg.vector_norm(plan - batch.ego_future, dim=-1)  # (B, 12)
    final = error[:, -1]
    jerk = torch.linalg.vector_norm(torch.diff(plan, n=3, dim=1), dim=-1) / STEP_SECONDS**3
    distance = torch.linalg.vector_norm(plan.unsqueeze(1) - batch.neighbor_future, dim=-1)
    valid = batch.neighbor_future_mask
    collisions = ((distance < COLLISION_DISTANCE) & valid).sum(dim=(1, 2))
    pairs = valid.sum(dim=(1, 2))
    has_pairs = pairs > 0
    fractions = collisions[has_pairs].double() / pairs[has_pairs].double()
    return {
        "ade_sum": float(error.mean(dim=1).sum()),
        "fde_sum": float(final.sum()),
        "miss_sum": float((final > MISS_DISTANCE).sum()),
        "jerk_sum": float(jerk.mean(dim=1).sum()),
        "samples": float(len(plan)),
        "cr_sum": float(fractions.sum()),
        "cr_samples": float(has_pairs.sum()),
    }


class MetricAccumulator:
    """Adds `plan_metrics` over batches; `result()` gives {"ade","fde","cr","mr","jerk"}."""

    def __init__(self) -> None:
        self.totals: dict[str, float] = {}

    def update(self, plan: torch.Tensor, batch: Batch) -> None:
        for key, value in plan_metrics(plan, batch).items():
            self.totals[key] = self.totals.get(key, 0.0) + value

    def result(self) -> dict[str, float]:
        samples = self.totals.get("samples", 0.0)
        if samples == 0:
            raise ImmpError("no samples to compute metrics on", code="empty_split")
        cr_samples = self.totals["cr_samples"]
        return {
            "ade": self.totals["ade_sum"] / samples,
            "fde": self.totals["fde_sum"] / samples,
            "cr": self.totals["cr_sum"] / cr_samples if cr_samples else 0.0,
            "mr": self.totals["miss_sum"] / samples,
            "jerk": self.totals["jerk_sum"] / samples,
        }
