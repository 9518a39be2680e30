"""Samples: 8 observed + 12 future steps around one ego, in the ego's own frame.

Inputs are built from the grid's observed estimate (raw samples at or before each
instant, `GridTracks`), futures from its interpolated one, so no raw sample recorded
after the last observed instant reaches the model, whatever the raw clocks.

Frame choice: the origin is the ego's LAST OBSERVED position (never a future point, so
nothing of the answer reaches the input), and the axes are rotated so that +x points
along the ego's observed heading (last observed position minus the earliest observed
one). An ego that moved less than `MIN_HEADING_DISPLACEMENT` over its past has no
reliable heading and keeps the world axes. `origin` and `heading` are stored with each
sample so plans map back to the world frame exactly.

Neighbourhoods are ragged: sample i owns neighbour rows
`neighbor_offsets[i]:neighbor_offsets[i + 1]`; batches pad them to the largest
neighbourhood of the batch (see `batch.py`), never to a fixed count.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np

from immp_core import OBS_STEPS, PRED_STEPS
from immp_core.data.tracks import GridTracks

MIN_HEADING_DISPLACEMENT = 0.2  # metres over the observed past
MIN_EGO_OBSERVED = 2  # an ego needs a velocity, so at least two observed points
# Each ego keeps its nearest neighbours (distance at their last observed point): this
# bounds memory on dense crowds (univ has ~50 people in view) while a batch still pads
# only to its own largest neighbourhood.
MAX_NEIGHBORS = 32


@dataclass
class SampleSet:
    """A set of windows; every array's first axis is samples or neighbour rows."""

    ego_past: np.ndarray  # float32 (N, 8, 2), local frame, 0 where absent
    ego_past_mask: np.ndarray  # bool (N, 8)
    ego_future: np.ndarray  # float32 (N, 12, 2), local frame, always complete
    origin: np.ndarray  # float64 (N, 2), world position of the ego at the last observed step
    heading: np.ndarray  # float64 (N,), radians, world angle of the local +x axis
    neighbor_offsets: np.ndarray  # int64 (N + 1,)
    neighbor_past: np.ndarray  # float32 (M, 8, 2)
    neighbor_past_mask: np.ndarray  # bool (M, 8)
    neighbor_future: np.ndarray  # float32 (M, 12, 2)
    neighbor_future_mask: np.ndarray  # bool (M, 12)
    recording: np.ndarray  # int32 (N,), index of the source recording
    ego_id: np.ndarray  # int64 (N,)
    start_step: np.ndarray  # int32 (N,), first observed step on the recording's clock

    def __len__(self) -> int:
        return int(self.ego_past.shape[0])

    @property
    def neighbor_counts(self) -> np.ndarray:
        return np.diff(self.neighbor_offsets)

    def neighbor_rows(self, indices: np.ndarray) -> np.ndarray:
        """The neighbour rows of the samples at `indices`, in their order (int64)."""
        indices = np.asarray(indices, dtype=np.int64)
        starts, stops = self.neighbor_offsets[indices], self.neighbor_offsets[indices + 1]
        return (
            np.concatenate([np.arange(a, b) for a, b in zip(starts, stops, strict=True)])
            if len(indices)
            else np.zeros(0, dtype=np.int64)
        ).astype(np.int64)

    def subset(self, indices: np.ndarray) -> SampleSet:
        """The samples at `indices`, neighbour rows carried along."""
        indices = np.asarray(indices, dtype=np.int64)
        rows = self.neighbor_rows(indices)
        counts = self.neighbor_offsets[indices + 1] - self.neighbor_offsets[indices]
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        return SampleSet(
            ego_past=self.ego_past[indices],
            ego_past_mask=self.ego_past_mask[indices],
            ego_future=self.ego_future[indices],
            origin=self.origin[indices],
            heading=self.heading[indices],
            neighbor_offsets=offsets,
            neighbor_past=self.neighbor_past[rows],
            neighbor_past_mask=self.neighbor_past_mask[rows],
            neighbor_future=self.neighbor_future[rows],
            neighbor_future_mask=self.neighbor_future_mask[rows],
            recording=self.recording[indices],
            ego_id=self.ego_id[indices],
            start_step=self.start_step[indices],
        )

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> SampleSet:
        return cls(**{f.name: np.asarray(arrays[f.name]) for f in fields(cls)})


def rotation_matrices(heading: np.ndarray) -> np.ndarray:
    """(N, 2, 2) matrices taking world offsets into the local frame (rotate by -heading)."""
    cos, sin = np.cos(heading), np.sin(heading)
    return np.stack([np.stack([cos, sin], -1), np.stack([-sin, cos], -1)], -2)


def to_local(points: np.ndarray, origin: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """World points (N, ..., 2) into each sample's local frame."""
    rot = rotation_matrices(heading)
    shape = points.shape
    flat = (points.reshape(shape[0], -1, 2) - origin[:, None, :]) @ np.swapaxes(rot, 1, 2)
    return flat.reshape(shape)


def to_world(points: np.ndarray, origin: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Local points (N, ..., 2) back into the world frame."""
    rot = rotation_matrices(heading)
    shape = points.shape
    flat = points.reshape(shape[0], -1, 2) @ rot + origin[:, None, :]
    return flat.reshape(shape)


def ego_frame(past: np.ndarray, past_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Origin and heading for egos with world pasts (N, 8, 2) whose last step is present."""
    origin = past[:, -1, :].astype(np.float64)
    first = np.argmax(past_mask, axis=1)
    start = past[np.arange(len(past)), first].astype(np.float64)
    delta = origin - start
    moved = np.hypot(delta[:, 0], delta[:, 1]) >= MIN_HEADING_DISPLACEMENT
    heading = np.where(moved, np.arctan2(delta[:, 1], delta[:, 0]), 0.0)
    return origin, heading


def build_samples(recordings: Sequence[GridTracks], stride: int = 1) -> SampleSet:
    """Every window of 8 + 12 steps, one sample per eligible ego.

    An ego is eligible when it is present at the last observed step, at
    `MIN_EGO_OBSERVED` or more observed steps, and at every future step (the training
    target must be complete). If a recording marks robots, only robots are egos;
    otherwise every agent takes a turn. Neighbours are all other agents observed at
    least once in the past window (the `MAX_NEIGHBORS` nearest); absent steps are masked.
    """
    window = OBS_STEPS + PRED_STEPS
    parts: dict[str, list[np.ndarray]] = {f.name: [] for f in fields(SampleSet)}
    counts: list[np.ndarray] = []
    for rec_index, rec in enumerate(recordings):
        for start in range(0, rec.num_steps - window + 1, stride):
            # The past as it was known at each instant, the future as best estimated.
            past_steps = slice(start, start + OBS_STEPS)
            future_steps = slice(start + OBS_STEPS, start + window)
            present = np.concatenate([rec.observed_present[past_steps], rec.present[future_steps]])
            pos = np.concatenate([rec.observed_positions[past_steps], rec.positions[future_steps]])
            candidates = rec.is_robot if rec.is_robot.any() else np.ones_like(rec.is_robot)
            eligible = (
                candidates
                & present[OBS_STEPS - 1]
                & (present[:OBS_STEPS].sum(0) >= MIN_EGO_OBSERVED)
                & present[OBS_STEPS:].all(0)
            )
            egos = np.flatnonzero(eligible)
            if len(egos) == 0:
                continue
            observed = np.flatnonzero(present[:OBS_STEPS].any(0))
            ego_past_world = np.swapaxes(pos[:OBS_STEPS, egos], 0, 1)
            ego_mask = present[:OBS_STEPS, egos].T
            origin, heading = ego_frame(ego_past_world, ego_mask)
            # Every observed agent in every ego's frame at once, then drop each ego itself.
            world = np.swapaxes(pos[:, observed], 0, 1)  # (O, 20, 2)
            local = to_local(np.broadcast_to(world, (len(egos), *world.shape)), origin, heading)
            keep = _nearest_neighbors(local, present[:OBS_STEPS, observed], observed, egos)
            mask = np.broadcast_to(present[:, observed].T, (*keep.shape, window))[keep]
            local = np.where(mask[..., None], local[keep], 0.0)
            parts["neighbor_past"].append(local[:, :OBS_STEPS].astype(np.float32))
            parts["neighbor_future"].append(local[:, OBS_STEPS:].astype(np.float32))
            parts["neighbor_past_mask"].append(mask[:, :OBS_STEPS])
            parts["neighbor_future_mask"].append(mask[:, OBS_STEPS:])
            counts.append(keep.sum(1))
            ego_world = np.swapaxes(pos[:, egos], 0, 1)
            ego_local = to_local(ego_world, origin, heading)
            parts["ego_past"].append(
                np.where(ego_mask[..., None], ego_local[:, :OBS_STEPS], 0.0).astype(np.float32)
            )
            parts["ego_past_mask"].append(ego_mask)
            parts["ego_future"].append(ego_local[:, OBS_STEPS:].astype(np.float32))
            parts["origin"].append(origin)
            parts["heading"].append(heading)
            parts["recording"].append(np.full(len(egos), rec_index, dtype=np.int32))
            parts["ego_id"].append(rec.agent_ids[egos].astype(np.int64))
            parts["start_step"].append(np.full(len(egos), start, dtype=np.int32))
    return _assemble(parts, counts)


def _nearest_neighbors(
    local: np.ndarray, past_present: np.ndarray, observed: np.ndarray, egos: np.ndarray
) -> np.ndarray:
    """(E, O) True where observed agent o is one of ego e's MAX_NEIGHBORS nearest others."""
    last = OBS_STEPS - 1 - np.argmax(past_present[::-1], axis=0)  # (O,) last observed step
    at_last = local[:, np.arange(len(observed)), last]  # (E, O, 2)
    distance = np.hypot(at_last[..., 0], at_last[..., 1])
    distance[observed[None, :] == egos[:, None]] = np.inf
    rank = np.argsort(np.argsort(distance, axis=1, kind="stable"), axis=1)
    return (rank < MAX_NEIGHBORS) & np.isfinite(distance)


def _assemble(parts: dict[str, list[np.ndarray]], counts: list[np.ndarray]) -> SampleSet:
    empty = {
        "ego_past": np.zeros((0, OBS_STEPS, 2), np.float32),
        "ego_past_mask": np.zeros((0, OBS_STEPS), bool),
        "ego_future": np.zeros((0, PRED_STEPS, 2), np.float32),
        "origin": np.zeros((0, 2)),
        "heading": np.zeros(0),
        "neighbor_past": np.zeros((0, OBS_STEPS, 2), np.float32),
        "neighbor_past_mask": np.zeros((0, OBS_STEPS), bool),
        "neighbor_future": np.zeros((0, PRED_STEPS, 2), np.float32),
        "neighbor_future_mask": np.zeros((0, PRED_STEPS), bool),
        "recording": np.zeros(0, np.int32),
        "ego_id": np.zeros(0, np.int64),
        "start_step": np.zeros(0, np.int32),
    }
    arrays = {
        name: (np.concatenate(chunks) if chunks else empty[name])
        for name, chunks in parts.items()
        if name != "neighbor_offsets"
    }
    per_sample = np.concatenate(counts) if counts else np.zeros(0, np.int64)
    arrays["neighbor_offsets"] = np.concatenate([[0], np.cumsum(per_sample)]).astype(np.int64)
    return SampleSet.from_arrays(arrays)


def concat(sets: Sequence[SampleSet]) -> SampleSet:
    """One set from several (recording indices are kept as they are)."""
    parts: dict[str, list[np.ndarray]] = {f.name: [] for f in fields(SampleSet)}
    counts = []
    for s in sets:
        for name in parts:
            if name != "neighbor_offsets":
                parts[name].append(getattr(s, name))
        counts.append(s.neighbor_counts)
    return _assemble(parts, counts)
