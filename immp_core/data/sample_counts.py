"""How many samples each time split of a recording gives, in time linear in its rows.

`split_tracks` builds every sample on a dense (steps x agents) grid, so its cost grows
with the frame span times the agent count: fine for the shipped recordings, but an
upload of 20 rows whose frame numbers span 10^6 steps, or a long crowd with thousands
of agents coming and going, would cost seconds and gigabytes just to be counted. An
upload only needs the counts, and whether an ego is eligible in a window depends only on
its own presence, so this module counts from the grid cells an agent fills: at most a
few per raw row. The rules are `to_grid`'s and `build_samples`'s, evaluated on candidate
cells instead of on every grid step; `tests/test_sample_counts.py` checks the counts
equal `len(split_tracks(...)[split])` on real recordings.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from immp_core import OBS_STEPS, PRED_STEPS, STEP_SECONDS
from immp_core.data.domains import SPLITS, TIME_FRACTIONS
from immp_core.data.samples import MIN_EGO_OBSERVED
from immp_core.data.tracks import _SNAP, DEFAULT_MAX_GAP_SECONDS, Tracks
from immp_core.errors import DataFormatError

# Sample start steps are int32, and a cell key packs (agent, step) into one int64.
MAX_GRID_STEPS = 2**31 - 1
_STEP_BITS = 32


def count_split_samples(
    recordings: Sequence[Tracks], fractions: Sequence[float] = TIME_FRACTIONS
) -> dict[str, int]:
    """`{split: len(split_tracks(recordings, fractions)[split])}`, without building samples."""
    counts = dict.fromkeys(SPLITS, 0)
    for tracks in recordings:
        for split, count in _recording_counts(tracks, fractions).items():
            counts[split] += count
    return counts


def grid_steps(tracks: Tracks, step: float = STEP_SECONDS) -> int:
    """The number of steps `to_grid` gives `tracks`; a span no grid can index is an error."""
    if len(tracks) == 0:
        raise DataFormatError("no rows", file=tracks.source)
    t0, t1 = float(tracks.t.min()), float(tracks.t.max())
    span = (t1 - t0) / step
    if not (math.isfinite(t0) and math.isfinite(span)) or span + 1 > MAX_GRID_STEPS:
        raise DataFormatError(
            f"the rows span {t1 - t0:g} s, more than {MAX_GRID_STEPS} steps of {step} s: "
            "check the frame numbers and the frame rate",
            file=tracks.source,
        )
    return int(np.floor(span + 1e-6)) + 1


def _recording_counts(tracks: Tracks, fractions: Sequence[float]) -> dict[str, int]:
    num_steps = grid_steps(tracks)
    present, observed = _cells(tracks, num_steps)
    rank = np.searchsorted(np.unique(tracks.agent_id), np.fromiter(tracks.robot_ids, np.int64))
    egos = _eligible_last_observed(present, observed, rank if len(rank) else None)
    starts = (egos & ((1 << _STEP_BITS) - 1)) - (OBS_STEPS - 1)
    # split_grid's bounds; a window lies inside one split's span.
    bounds = np.floor(np.cumsum([0.0, *fractions]) * num_steps + 1e-9).astype(int)
    bounds[-1] = num_steps
    window = OBS_STEPS + PRED_STEPS
    return {
        split: int(((starts >= bounds[i]) & (starts + window <= bounds[i + 1])).sum())
        for i, split in enumerate(SPLITS)
    }


def _eligible_last_observed(
    present: np.ndarray, observed: np.ndarray, robot_ranks: np.ndarray | None
) -> np.ndarray:
    """Keys of the observed cells that end an eligible ego's past (see `build_samples`)."""
    keys = observed
    if robot_ranks is not None:
        keys = keys[np.isin(keys >> _STEP_BITS, robot_ranks)]
    step = keys & ((1 << _STEP_BITS) - 1)
    keys = keys[step >= OBS_STEPS - 1]
    # At least MIN_EGO_OBSERVED observed cells among the OBS_STEPS ending at this one.
    seen = np.searchsorted(observed, keys, side="right") - np.searchsorted(
        observed, keys - (OBS_STEPS - 1), side="left"
    )
    keys = keys[seen >= MIN_EGO_OBSERVED]
    # Present at each of the PRED_STEPS after it: the cells are unique and sorted, so the
    # run is complete when the first and the last expected keys are where they must be.
    first = np.searchsorted(present, keys + 1)
    last = first + PRED_STEPS - 1
    inside = last < len(present)
    complete = np.zeros(len(keys), dtype=bool)
    complete[inside] = (present[first[inside]] == keys[inside] + 1) & (
        present[last[inside]] == keys[inside] + PRED_STEPS
    )
    return keys[complete]


def _cells(tracks: Tracks, num_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Sorted unique keys (agent rank << 32 | step) of `to_grid`'s present and observed cells.

    Every cell `to_grid` fills lies at most `max_gap` steps after one of the agent's raw
    samples, so the candidates are the few steps after each row; each is kept or dropped
    by the conditions of `tracks._interpolated` and `tracks._observed`, written here for
    all agents at once.
    """
    max_gap = DEFAULT_MAX_GAP_SECONDS / STEP_SECONDS
    order = np.lexsort((tracks.t, tracks.agent_id))
    ids = tracks.agent_id[order]
    new_agent = np.concatenate([[True], ids[1:] != ids[:-1]])
    rank = np.cumsum(new_agent) - 1
    rel = (tracks.t[order] - float(tracks.t.min())) / STEP_SECONDS
    lo = np.searchsorted(rank, rank, side="left")  # each row's agent: first row
    hi = np.searchsorted(rank, rank, side="right")  # and one past its last row
    # A row's cells end where the next row's begin, and at most `reach` steps on.
    reach = math.ceil(max_gap) + 2
    begin = np.ceil(rel - _SNAP).astype(np.int64)
    last_row = np.append(new_agent[1:], True)
    upto = np.ceil(np.append(rel[1:], 0.0) + _SNAP).astype(np.int64)
    width = np.where(last_row, reach, np.clip(upto - begin + 1, 1, reach))
    row = np.repeat(np.arange(len(rel)), width)
    grid = begin[row] + np.arange(len(row)) - np.repeat(np.cumsum(width) - width, width)
    keep = grid < num_steps
    grid, row = grid[keep], row[keep]
    agent, lo, hi = rank[row], lo[row], hi[row]
    # Complex numbers sort lexicographically: (agent, time) keys for one searchsorted.
    key = rank + 1j * rel
    first = np.ceil(rel[lo] - _SNAP)

    # tracks._interpolated: the first sample at or after each step, and the one before.
    last = np.floor(rel[hi - 1] + _SNAP)
    right = np.clip(np.searchsorted(key, agent + 1j * (grid - _SNAP), side="left"), lo, hi - 1)
    on_sample = np.abs(rel[right] - grid) <= _SNAP
    left = np.where(on_sample, right, np.maximum(right - 1, lo))
    filled = on_sample | (rel[right] - rel[left] <= max_gap + _SNAP)
    present = (grid >= first) & (grid <= last) & filled

    # tracks._observed: the latest sample at or before each step, carried forward.
    latest = np.searchsorted(key, agent + 1j * (grid + _SNAP), side="right") - 1
    latest = np.maximum(latest, lo)
    on_sample = np.abs(rel[latest] - grid) <= _SNAP
    previous = np.maximum(latest - 1, lo)
    interval = rel[latest] - rel[previous]
    ahead = grid - rel[latest]
    carried = (
        (latest > lo)
        & (interval > _SNAP)
        & (interval <= max_gap + _SNAP)
        & (ahead < interval - _SNAP)
    )
    observed = (grid >= first) & (on_sample | carried)
    return _keys(agent[present], grid[present]), _keys(agent[observed], grid[observed])


def _keys(agent: np.ndarray, step: np.ndarray) -> np.ndarray:
    """Sorted unique cell keys; candidates come nearly sorted, so a stable sort is cheap."""
    keys = np.sort((agent.astype(np.int64) << _STEP_BITS) | step, kind="stable")
    return keys[np.concatenate([[True], keys[1:] != keys[:-1]])]
