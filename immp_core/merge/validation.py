"""The selection criterion every merge method shares: mean plan ADE on the target val split.

It is the criterion the rest of the table selects with too (the pool's best_ade
checkpoints, Target only, Domain Generalization, Ensemble-WTA), and it scores only what
`/plan` serves: a backbone's L_total may also hold other terms (DIPP's neighbour
predictions weigh as much as its plan), which would pick epochs for the wrong reason.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from immp_core.data.samples import SampleSet
from immp_core.errors import InvalidParameterError
from immp_core.evaluate import PlanFunction, evaluate, planned_batches


def mean_plan_ade(
    plan: nn.Module | PlanFunction,
    samples: SampleSet,
    *,
    batch_size: int,
    max_neighbors: int | None,
    device: torch.device | str,
    neighbor_forecast: np.ndarray | None = None,
) -> float:
    """The plan's ADE over `samples` (`evaluate`'s, with its `neighbor_forecast`), refusing
    an empty split."""
    if len(samples) == 0:
        raise InvalidParameterError("the target validation split has no samples to select with")
    metrics = evaluate(
        plan,
        samples,
        batch_size=batch_size,
        max_neighbors=max_neighbors,
        device=device,
        neighbor_forecast=neighbor_forecast,
    )
    return metrics["ade"]


def plan_errors(
    model: nn.Module,
    samples: SampleSet,
    *,
    batch_size: int,
    max_neighbors: int | None,
    device: torch.device | str,
    neighbor_forecast: np.ndarray | None = None,
) -> np.ndarray:
    """(N,) each window's plan ADE, in sample order (`planned_batches`)."""
    errors = [
        (plan - batch.ego_future).norm(dim=-1).mean(-1).cpu()
        for plan, batch in planned_batches(
            model, samples, batch_size, max_neighbors, device, neighbor_forecast
        )
    ]
    return torch.cat(errors).numpy() if errors else np.zeros(0)
