"""Evaluation of a planner (or any plan function, e.g. a baseline) on a sample set."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np
import torch
from torch import nn

from immp_core.data.batch import Batch, iterate_batches
from immp_core.data.samples import SampleSet
from immp_core.metrics import MetricAccumulator

PlanFunction = Callable[[Batch], torch.Tensor]


def planned_batches(
    model: nn.Module | PlanFunction,
    samples: SampleSet,
    batch_size: int = 256,
    max_neighbors: int | None = None,
    device: str | torch.device = "cpu",
    neighbor_forecast: np.ndarray | None = None,
) -> Iterator[tuple[torch.Tensor, Batch]]:
    """(plan, batch) over `samples` in order, in eval mode without gradients.

    `model` is a planner (an `nn.Module`: moved to `device`, put in eval mode and
    returned to its previous mode afterwards) or a plain function from a Batch to a
    (B, 12, 2) plan, such as `constant_velocity_plan`. `neighbor_forecast`: a frozen
    forecaster's output for `samples` (`Planner.frozen_forecasts`, same `max_neighbors`),
    which the batches carry.
    """
    was_training = isinstance(model, nn.Module) and model.training
    if isinstance(model, nn.Module):
        model.to(device).eval()
    try:
        with torch.no_grad():
            for batch in iterate_batches(
                samples,
                batch_size,
                max_neighbors=max_neighbors,
                neighbor_forecast=neighbor_forecast,
            ):
                batch = batch.to(device)
                yield model(batch), batch
    finally:
        if isinstance(model, nn.Module):
            model.train(was_training)


def evaluate(
    model: nn.Module | PlanFunction,
    samples: SampleSet,
    batch_size: int = 256,
    max_neighbors: int | None = None,
    device: str | torch.device = "cpu",
    neighbor_forecast: np.ndarray | None = None,
) -> dict[str, float]:
    """{"ade","fde","cr","mr","jerk"} of `model` on `samples` (`planned_batches`). With
    `max_neighbors`, CR counts only the neighbours each batch keeps (the nearest ones)."""
    accumulator = MetricAccumulator()
    for plan, batch in planned_batches(
        model, samples, batch_size, max_neighbors, device, neighbor_forecast
    ):
        accumulator.update(plan, batch)
    return accumulator.result()
