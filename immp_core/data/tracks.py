"""Tracks: one recording on one clock, as columns of (agent, time, x, y)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from immp_core import STEP_SECONDS
from immp_core.errors import DataFormatError

# A gap in an agent's raw samples longer than this is left missing, not interpolated.
DEFAULT_MAX_GAP_SECONDS = 2.5 * STEP_SECONDS


@dataclass(frozen=True)
class Tracks:
    """Rows of (agent_id, t, x, y) in metres and seconds; `robot_ids` marks robot agents."""

    agent_id: np.ndarray  # int64 (N,)
    t: np.ndarray  # float64 (N,) seconds
    x: np.ndarray  # float64 (N,) metres, world frame
    y: np.ndarray  # float64 (N,)
    robot_ids: frozenset[int] = field(default_factory=frozenset)
    source: str = "<memory>"

    def __post_init__(self) -> None:
        n = len(self.agent_id)
        if not (len(self.t) == len(self.x) == len(self.y) == n):
            raise ValueError("Tracks columns must have equal lengths")

    def __len__(self) -> int:
        return len(self.agent_id)

    @property
    def agents(self) -> np.ndarray:
        return np.unique(self.agent_id)

    def select(self, keep: np.ndarray) -> Tracks:
        """The rows where `keep` is true, same robots and source."""
        return Tracks(
            self.agent_id[keep],
            self.t[keep],
            self.x[keep],
            self.y[keep],
            self.robot_ids,
            self.source,
        )


@dataclass(frozen=True)
class GridTracks:
    """Tracks on a regular clock: dense (steps, agents) positions with a presence mask."""

    positions: np.ndarray  # float64 (T, A, 2)
    present: np.ndarray  # bool (T, A)
    agent_ids: np.ndarray  # int64 (A,)
    is_robot: np.ndarray  # bool (A,)
    t0: float  # time of step 0, seconds
    step: float  # seconds between steps
    source: str

    @property
    def num_steps(self) -> int:
        return int(self.positions.shape[0])

    def slice_steps(self, start: int, stop: int) -> GridTracks:
        """Steps [start, stop) as their own recording (used for time splits)."""
        return GridTracks(
            self.positions[start:stop],
            self.present[start:stop],
            self.agent_ids,
            self.is_robot,
            self.t0 + start * self.step,
            self.step,
            self.source,
        )


def to_grid(
    tracks: Tracks,
    step: float = STEP_SECONDS,
    max_gap: float = DEFAULT_MAX_GAP_SECONDS,
) -> GridTracks:
    """Resample every agent onto one clock t0 + k * step by linear interpolation.

    The clock starts at the earliest sample of the recording, so data already on a
    0.4 s grid passes through unchanged. A grid point is filled only when it lies
    between two raw samples of that agent no more than `max_gap` apart; gaps longer
    than that stay missing (present = False) instead of being bridged by a straight line.
    """
    if len(tracks) == 0:
        raise DataFormatError("no rows", file=tracks.source)
    t0 = float(tracks.t.min())
    num_steps = int(np.floor((float(tracks.t.max()) - t0) / step + 1e-6)) + 1
    agent_ids = tracks.agents
    positions = np.zeros((num_steps, len(agent_ids), 2))
    present = np.zeros((num_steps, len(agent_ids)), dtype=bool)
    order = np.lexsort((tracks.t, tracks.agent_id))
    ids, ts = tracks.agent_id[order], tracks.t[order]
    xs, ys = tracks.x[order], tracks.y[order]
    bounds = np.searchsorted(ids, agent_ids, side="left")
    ends = np.searchsorted(ids, agent_ids, side="right")
    for column, (lo, hi) in enumerate(zip(bounds, ends, strict=True)):
        agent_t = ts[lo:hi]
        # Steps at or inside the agent's raw time span, snapped so on-grid samples are exact.
        rel = (agent_t - t0) / step
        first = int(np.ceil(rel[0] - 1e-6))
        last = int(np.floor(rel[-1] + 1e-6))
        if last < first:
            continue
        grid_steps = np.arange(first, last + 1)
        grid_rel = grid_steps.astype(np.float64)
        right = np.clip(np.searchsorted(rel, grid_rel - 1e-6, side="left"), 0, len(rel) - 1)
        left = np.clip(right - 1, 0, len(rel) - 1)
        on_sample = np.abs(rel[right] - grid_rel) <= 1e-6
        left = np.where(on_sample, right, left)
        gap = (rel[right] - rel[left]) * step
        ok = on_sample | (gap <= max_gap + 1e-9)
        span = np.where(rel[right] > rel[left], rel[right] - rel[left], 1.0)
        frac = np.where(on_sample, 0.0, (grid_rel - rel[left]) / span)
        px = xs[lo:hi][left] + frac * (xs[lo:hi][right] - xs[lo:hi][left])
        py = ys[lo:hi][left] + frac * (ys[lo:hi][right] - ys[lo:hi][left])
        steps_ok = grid_steps[ok]
        positions[steps_ok, column, 0] = px[ok]
        positions[steps_ok, column, 1] = py[ok]
        present[steps_ok, column] = True
    is_robot = np.isin(agent_ids, np.fromiter(tracks.robot_ids, dtype=np.int64))
    return GridTracks(positions, present, agent_ids, is_robot, t0, step, tracks.source)
