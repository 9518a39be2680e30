"""The selection criterion every merge method shares: mean L_total on a sample set."""

from __future__ import annotations

from collections.abc import Callable

import torch

from immp_core.data.batch import Batch, iterate_batches
from immp_core.data.samples import SampleSet
from immp_core.errors import InvalidParameterError


def mean_loss(
    loss: Callable[[Batch], torch.Tensor],
    samples: SampleSet,
    *,
    batch_size: int,
    max_neighbors: int | None,
    device: torch.device | str,
) -> float:
    """Sample-weighted mean of `loss` over `samples`, without gradients."""
    if len(samples) == 0:
        raise InvalidParameterError("the target validation split has no samples to select with")
    total, count = 0.0, 0
    with torch.no_grad():
        for batch in iterate_batches(samples, batch_size, max_neighbors=max_neighbors):
            total += float(loss(batch.to(device))) * len(batch)
            count += len(batch)
    return total / count
