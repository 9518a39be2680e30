"""Batches: samples as tensors, neighbours padded to the largest neighbourhood in the batch.

A batch can also carry the neighbours' forecasts of a frozen forecaster
(`neighbor_forecast`), computed once per sample set by `Planner.frozen_forecasts`, so a
stage trained on top of a frozen one does not recompute the frozen part every step.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, fields

import numpy as np
import torch

from immp_core.data.samples import SampleSet


@dataclass
class Batch:
    """Model input and targets in the ego frame; masks are True where a point exists."""

    ego_past: torch.Tensor  # (B, 8, 2)
    ego_past_mask: torch.Tensor  # (B, 8) bool
    ego_future: torch.Tensor  # (B, 12, 2) target only, never a model input
    neighbor_past: torch.Tensor  # (B, K, 8, 2)
    neighbor_past_mask: torch.Tensor  # (B, K, 8) bool
    neighbor_future: torch.Tensor  # (B, K, 12, 2) targets and collision terms only
    neighbor_future_mask: torch.Tensor  # (B, K, 12) bool
    # (B, K, 12, 2) a frozen forecaster's output for these neighbours, or None: computed
    neighbor_forecast: torch.Tensor | None = None

    @property
    def neighbor_mask(self) -> torch.Tensor:
        """(B, K) True for a real neighbour, False for padding."""
        return self.neighbor_past_mask.any(-1)

    def __len__(self) -> int:
        return int(self.ego_past.shape[0])

    def to(self, device: torch.device | str) -> Batch:
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        # An absent `neighbor_forecast` stays absent.
        return Batch(**{name: v.to(device) for name, v in values.items() if v is not None})


def neighbor_slots(
    samples: SampleSet, indices: np.ndarray, max_neighbors: int | None = None
) -> np.ndarray:
    """(B, K) the neighbour row of `samples` in each slot of `collate`'s batch; -1 is padding.

    With `max_neighbors`, each sample keeps its nearest neighbours at the last observed
    step (absent ones last), which bounds the cost on very crowded scenes.
    """
    indices = np.asarray(indices, dtype=np.int64)
    starts = samples.neighbor_offsets[indices]
    counts = samples.neighbor_offsets[indices + 1] - starts
    if max_neighbors is not None:
        counts = np.minimum(counts, max_neighbors)
    width = max(1, int(counts.max()) if len(counts) else 1)
    slots = np.full((len(indices), width), -1, np.int64)
    for row, (start, count) in enumerate(zip(starts, counts, strict=True)):
        if count == 0:
            continue
        rows = np.arange(start, samples.neighbor_offsets[indices[row] + 1])
        if len(rows) > count:
            last = samples.neighbor_past[rows, -1]
            dist = np.where(samples.neighbor_past_mask[rows, -1], np.hypot(*last.T), np.inf)
            rows = rows[np.argsort(dist, kind="stable")[:count]]
        slots[row, :count] = rows
    return slots


def collate(
    samples: SampleSet,
    indices: np.ndarray,
    max_neighbors: int | None = None,
    neighbor_forecast: np.ndarray | None = None,
) -> Batch:
    """A batch of `samples[indices]`; K = the largest neighbourhood among them (at least 1).

    Neighbours as `neighbor_slots` picks them. `neighbor_forecast` (M, 12, 2), one row per
    neighbour row of `samples`, is padded the same way into the batch's `neighbor_forecast`.
    """
    indices = np.asarray(indices, dtype=np.int64)
    slots = neighbor_slots(samples, indices, max_neighbors)
    real = slots >= 0
    taken = np.where(real, slots, 0)

    def padded(rows: np.ndarray, dtype: type) -> torch.Tensor:
        """`rows[slots]` as `dtype`, zero (or False) where a slot is padding."""
        if len(rows) == 0:  # no sample of the set has a neighbour: every slot is padding
            return torch.from_numpy(np.zeros((*slots.shape, *rows.shape[1:]), dtype))
        values: np.ndarray = rows[taken].astype(dtype, copy=False)
        values[~real] = 0
        return torch.from_numpy(values)

    return Batch(
        ego_past=torch.from_numpy(samples.ego_past[indices]),
        ego_past_mask=torch.from_numpy(samples.ego_past_mask[indices]),
        ego_future=torch.from_numpy(samples.ego_future[indices]),
        neighbor_past=padded(samples.neighbor_past, np.float32),
        neighbor_past_mask=padded(samples.neighbor_past_mask, np.bool_),
        neighbor_future=padded(samples.neighbor_future, np.float32),
        neighbor_future_mask=padded(samples.neighbor_future_mask, np.bool_),
        neighbor_forecast=(
            None if neighbor_forecast is None else padded(neighbor_forecast, np.float32)
        ),
    )


def iterate_batches(
    samples: SampleSet,
    batch_size: int,
    *,
    shuffle: bool = False,
    generator: np.random.Generator | None = None,
    max_neighbors: int | None = None,
    neighbor_forecast: np.ndarray | None = None,
) -> Iterator[Batch]:
    """Batches over the whole set, optionally shuffled with a seeded generator (and, if
    given, carrying `neighbor_forecast`: see `collate`)."""
    order = np.arange(len(samples))
    if shuffle:
        (generator or np.random.default_rng(0)).shuffle(order)
    for lo in range(0, len(order), batch_size):
        yield collate(
            samples,
            order[lo : lo + batch_size],
            max_neighbors=max_neighbors,
            neighbor_forecast=neighbor_forecast,
        )
