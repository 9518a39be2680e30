"""No model input depends on a raw sample recorded after the last observed instant.

Each reader gets a file whose raw clocks are off the 0.4 s grid (unaligned per agent,
with holes). The rows recorded after one grid instant are then moved far away; every
sample whose last observed instant is at or before it must keep its inputs bit for bit,
while the futures of the samples ending there must change (so the check is not empty).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from immp_core import OBS_STEPS, STEP_SECONDS
from immp_core.data.readers import read_ethucy, read_sit, read_table, read_thor
from immp_core.data.samples import SampleSet, build_samples
from immp_core.data.tracks import Tracks, to_grid

INPUTS = ("ego_past", "ego_past_mask", "origin", "heading")
NEIGHBOR_INPUTS = ("neighbor_past", "neighbor_past_mask")
CUT_STEP = 14  # the grid instant after which rows are moved

Row = tuple[int, float, float, float]  # (agent, t seconds, x, y)


def _rows(period: float, offsets: tuple[float, ...], seconds: float = 16.0) -> list[Row]:
    """Agents on curved walks, each sampled every `period` s from its own offset, with holes."""
    rows = []
    for agent, offset in enumerate(offsets):
        for index, t in enumerate(np.arange(offset, seconds, period)):
            if index % 11 == 5:  # a missing raw sample
                continue
            angle = 0.15 * t + agent
            rows.append((agent, float(t), 3.0 * np.cos(angle) + agent, 3.0 * np.sin(angle)))
    return rows


def _write_ethucy(rows: list[Row], path: Path) -> Tracks:
    lines = [f"{round(t * 25)}\t{agent}\t{x:.6f}\t{y:.6f}" for agent, t, x, y in rows]
    path.write_text("\n".join(lines) + "\n")
    return read_ethucy(path)


def _write_thor(rows: list[Row], path: Path) -> Tracks:
    lines = [f"{t:.2f},{agent + 12001},{x:.4f},{y:.4f},1.0,0.0" for agent, t, x, y in rows]
    path.write_text("\n".join(lines) + "\n")
    return read_thor(path)


def _write_sit(rows: list[Row], path: Path) -> Tracks:
    lines = [
        f"{round(t * 10)} {'husky' if agent == 0 else 'pedestrian'} {agent} {x:.4f} {y:.4f} 0.0"
        for agent, t, x, y in rows
    ]
    path.write_text("\n".join(lines) + "\n")
    return read_sit(path)


def _table_writer(fps: float, first_frame: int) -> Callable[[list[Row], Path], Tracks]:
    """The upload table (the service's path) at `fps`, frames counted from `first_frame`."""

    def write(rows: list[Row], path: Path) -> Tracks:
        lines = ["frame,agent_id,x,y"]
        lines += [
            f"{first_frame + round(t * fps)},{agent},{x:.5f},{y:.5f}" for agent, t, x, y in rows
        ]
        path.write_text("\n".join(lines) + "\n")
        return read_table(path, fps, path.name)

    return write


# Raw periods and per-agent offsets in each format's own clock resolution.
READERS: dict[str, tuple[Callable[[list[Row], Path], Tracks], list[Row]]] = {
    "ethucy": (_write_ethucy, _rows(0.28, (0.0, 0.12, 0.2, 0.32))),
    "thor": (_write_thor, _rows(0.41, (0.02, 0.15, 0.29, 0.36))),
    "sit": (_write_sit, _rows(0.3, (0.0, 0.1, 0.2, 0.1))),
    "table-7fps": (_table_writer(7.0, 1234), _rows(2 / 7, (0.0, 1 / 7, 3 / 7, 0.0))),
    "table-2fps": (_table_writer(2.0, 3), _rows(0.5, (0.0, 0.5, 1.0, 0.0))),
    "table-30fps": (_table_writer(30.0, 17), _rows(0.1, (0.0, 1 / 30, 0.2, 0.0))),
}


def _moved_after(rows: list[Row], cut: float) -> list[Row]:
    return [(a, t, x + 4.0, y - 3.0) if t > cut + 1e-9 else (a, t, x, y) for a, t, x, y in rows]


def _by_window(samples: SampleSet) -> dict[tuple[int, int], int]:
    return {
        (int(ego), int(start)): index
        for index, (ego, start) in enumerate(zip(samples.ego_id, samples.start_step, strict=True))
    }


@pytest.mark.parametrize("reader", sorted(READERS))
def test_rows_after_the_last_observed_instant_never_reach_an_input(
    reader: str, tmp_path: Path
) -> None:
    write, rows = READERS[reader]
    tracks = write(rows, tmp_path / "base")
    times = (tracks.t - tracks.t.min()) / STEP_SECONDS
    assert np.abs(times - np.round(times)).max() > 0.2  # the raw clocks are off the grid
    # The readers' clocks are the rows' own, shifted by the first frame of the file.
    cut = min(t for _, t, _, _ in rows) + CUT_STEP * STEP_SECONDS
    moved_tracks = write(_moved_after(rows, cut), tmp_path / "moved")
    base = build_samples([to_grid(tracks)])
    moved = build_samples([to_grid(moved_tracks)])

    moved_index = _by_window(moved)
    compared = 0
    for (ego, start), i in _by_window(base).items():
        last_observed = start + OBS_STEPS - 1
        if last_observed > CUT_STEP:
            continue
        j = moved_index[(ego, start)]
        for name in INPUTS:
            np.testing.assert_array_equal(getattr(base, name)[i], getattr(moved, name)[j], name)
        rows_i = slice(base.neighbor_offsets[i], base.neighbor_offsets[i + 1])
        rows_j = slice(moved.neighbor_offsets[j], moved.neighbor_offsets[j + 1])
        for name in NEIGHBOR_INPUTS:
            np.testing.assert_array_equal(
                getattr(base, name)[rows_i], getattr(moved, name)[rows_j], name
            )
        if last_observed == CUT_STEP:
            assert not np.allclose(base.ego_future[i], moved.ego_future[j])
            compared += 1  # SIT: only the robot is an ego
    assert compared >= 1
