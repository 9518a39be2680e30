"""The selection criterion every merge method shares: mean plan ADE on the target val split.

It is the criterion the rest of the table selects with too (the pool's best_ade
checkpoints, Target only, Domain Generalization, Ensemble-WTA), and it scores only what
`/plan` serves: a backbone's L_total may also hold other terms (DIPP's neighbour
predictions weigh as much as its plan), which would pick epochs for the wrong reason.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from immp_core.data.batch import Batch, iterate_batches
from immp_core.data.samples import SampleSet
from immp_core.errors import InvalidParameterError


def mean_plan_ade(
    plan: Callable[[Batch], torch.Tensor],
    samples: SampleSet,
    *,
    batch_size: int,
    max_neighbors: int | None,
    device: torch.device | str,
) -> float:
    """Mean over `samples` of the plan's average displacement error, without gradients."""
    if len(samples) == 0:
        raise InvalidParameterError("the target validation split has no samples to select with")
    total, count = 0.0, 0
    with torch.no_grad():
        for batch in iterate_batches(samples, batch_size, max_neighbors=max_neighbors):
            batch = batch.to(device)
            error = (plan(batch) - batch.ego_future).norm(dim=-1).mean(dim=-1)
            total += float(error.sum())
            count += len(batch)
    return total / count
