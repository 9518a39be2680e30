"""Batches: samples as tensors, neighbours padded to the largest neighbourhood in the batch."""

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

    @property
    def neighbor_mask(self) -> torch.Tensor:
        """(B, K) True for a real neighbour, False for padding."""
        return self.neighbor_past_mask.any(-1)

    def __len__(self) -> int:
        return int(self.ego_past.shape[0])

    def to(self, device: torch.device | str) -> Batch:
        return Batch(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})


def collate(samples: SampleSet, indices: np.ndarray, max_neighbors: int | None = None) -> Batch:
    """A batch of `samples[indices]`; K = the largest neighbourhood among them (at least 1).

    With `max_neighbors`, each sample keeps its nearest neighbours at the last observed
    step (absent ones last), which bounds the cost on very crowded scenes.
    """
    indices = np.asarray(indices, dtype=np.int64)
    starts = samples.neighbor_offsets[indices]
    counts = samples.neighbor_offsets[indices + 1] - starts
    if max_neighbors is not None:
        counts = np.minimum(counts, max_neighbors)
    width = max(1, int(counts.max()) if len(counts) else 1)
    size = len(indices)
    past = np.zeros((size, width, samples.neighbor_past.shape[1], 2), np.float32)
    past_mask = np.zeros((size, width, samples.neighbor_past.shape[1]), bool)
    future = np.zeros((size, width, samples.neighbor_future.shape[1], 2), np.float32)
    future_mask = np.zeros((size, width, samples.neighbor_future.shape[1]), bool)
    for row, (start, count) in enumerate(zip(starts, counts, strict=True)):
        if count == 0:
            continue
        rows = np.arange(start, samples.neighbor_offsets[indices[row] + 1])
        if len(rows) > count:
            last = samples.neighbor_past[rows, -1]
            dist = np.where(samples.neighbor_past_mask[rows, -1], np.hypot(*last.T), np.inf)
            rows = rows[np.argsort(dist, kind="stable")[:count]]
        past[row, :count] = samples.neighbor_past[rows]
        past_mask[row, :count] = samples.neighbor_past_mask[rows]
        future[row, :count] = samples.neighbor_future[rows]
        future_mask[row, :count] = samples.neighbor_future_mask[rows]
    return Batch(
        ego_past=torch.from_numpy(samples.ego_past[indices]),
        ego_past_mask=torch.from_numpy(samples.ego_past_mask[indices]),
        ego_future=torch.from_numpy(samples.ego_future[indices]),
        neighbor_past=torch.from_numpy(past),
        neighbor_past_mask=torch.from_numpy(past_mask),
        neighbor_future=torch.from_numpy(future),
        neighbor_future_mask=torch.from_numpy(future_mask),
    )


def iterate_batches(
    samples: SampleSet,
    batch_size: int,
    *,
    shuffle: bool = False,
    generator: np.random.Generator | None = None,
    max_neighbors: int | None = None,
) -> Iterator[Batch]:
    """Batches over the whole set, optionally shuffled with a seeded generator."""
    order = np.arange(len(samples))
    if shuffle:
        (generator or np.random.default_rng(0)).shuffle(order)
    for lo in range(0, len(order), batch_size):
        yield collate(samples, order[lo : lo + batch_size], max_neighbors=max_neighbors)
