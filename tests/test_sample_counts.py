"""`count_split_samples` counts exactly what `split_tracks` builds, at a cost set by rows.

The counts are compared with the samples actually built on the shipped recordings (ETH-UCY
on the grid, THÖR off it), on uploaded tables at frame rates whose instants fall between
grid steps, with holes longer than the interpolation gap, with robots, and at seeded
random clocks. Sparse spans that a dense grid could not hold are counted or refused.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from immp_core import STEP_SECONDS
from immp_core.data.domains import split_tracks
from immp_core.data.readers import read_ethucy, read_table, read_thor
from immp_core.data.sample_counts import MAX_GRID_STEPS, count_split_samples, grid_steps
from immp_core.data.tracks import Tracks
from immp_core.errors import DataFormatError

DATA = Path(__file__).resolve().parents[1] / "data"
HOTEL = DATA / "eth_ucy" / "files" / "biwi_hotel.txt"


def built_counts(recordings: list[Tracks]) -> dict[str, int]:
    return {split: len(samples) for split, samples in split_tracks(recordings).items()}


def hotel_table(fps: float, *, every: int = 1, robot: int | None = None, holes: int = 0) -> bytes:
    """biwi_hotel rows as an upload table; frame numbers rescaled to `fps` (25 fps source)."""
    lines = ["frame,agent_id,x,y,role"]
    for index, line in enumerate(HOTEL.read_text().splitlines()[:3000]):
        if index % every or (holes and index % holes in (1, 2, 3)):
            continue
        frame, agent, x, y = line.split()
        role = "robot" if robot is not None and int(float(agent)) == robot else "human"
        lines.append(f"{round(float(frame) * fps / 25)},{int(float(agent))},{x},{y},{role}")
    return ("\n".join(lines) + "\n").encode()


@pytest.mark.parametrize(
    "path", [HOTEL, DATA / "eth_ucy" / "files" / "biwi_eth.txt"], ids=lambda p: p.name
)
def test_counts_equal_the_built_samples_on_eth_ucy(path: Path) -> None:
    recordings = [read_ethucy(path)]
    assert count_split_samples(recordings) == built_counts(recordings)


@pytest.mark.parametrize("run", sorted((DATA / "thor").rglob("*.csv"))[:3], ids=lambda p: p.name)
def test_counts_equal_the_built_samples_off_the_grid(run: Path) -> None:
    recordings = [read_thor(run)]
    assert count_split_samples(recordings) == built_counts(recordings)


@pytest.mark.parametrize(
    ("fps", "every", "robot", "holes"),
    [(25, 1, None, 0), (7, 1, None, 0), (30, 2, None, 7), (2.5, 1, 38, 0), (11, 2, 106, 9)],
)
def test_counts_equal_the_built_samples_on_uploaded_tables(
    fps: float, every: int, robot: int | None, holes: int
) -> None:
    recordings = [read_table(hotel_table(fps, every=every, robot=robot, holes=holes), fps, "t")]
    counts = count_split_samples(recordings)
    assert counts == built_counts(recordings)
    assert sum(counts.values()) > 0


@pytest.mark.parametrize("seed", range(4))
def test_counts_equal_the_built_samples_at_random_clocks(seed: int) -> None:
    rng = np.random.default_rng(seed)
    agents, rows = [], []
    for agent in range(12):
        start = rng.uniform(0, 30)
        times = start + np.cumsum(rng.choice([0.1, 0.3, 0.4, 0.45, 1.3], size=80))
        agents.append(np.full(len(times), agent))
        rows.append(times)
    agent_id, t = np.concatenate(agents), np.concatenate(rows)
    xy = rng.normal(size=(2, len(t))).cumsum(axis=1) * 0.1
    recordings = [Tracks(agent_id, t, xy[0], xy[1], frozenset({2, 5}) if seed % 2 else frozenset())]
    assert count_split_samples(recordings) == built_counts(recordings)


def test_a_sparse_span_is_counted_without_a_grid() -> None:
    """20 rows 10^6 steps apart: a dense grid would hold 10^6 steps; the count is 0."""
    frames = np.arange(20) * 1_000_000
    tracks = Tracks(np.zeros(20, np.int64), frames * STEP_SECONDS, np.zeros(20), np.zeros(20))
    assert grid_steps(tracks) == 19_000_001
    assert count_split_samples([tracks]) == {"train": 0, "val": 0, "test": 0}


@pytest.mark.parametrize("last_frame", [10**13, 10**18])
def test_a_span_no_grid_can_index_is_a_data_format_error(last_frame: int) -> None:
    t = np.array([0.0, last_frame / 25.0])
    tracks = Tracks(np.array([1, 1]), t, np.zeros(2), np.zeros(2), source="huge.csv")
    with pytest.raises(DataFormatError, match=f"more than {MAX_GRID_STEPS} steps"):
        count_split_samples([tracks])
