"""The upload table takes a recording as its tracker wrote it: any clock, any agent labels.

A real THÖR run has raw clocks of about 0.41 s, unaligned between agents. Uploaded with
its timestamps in seconds as `frame` (fps 1) and its agents under text labels, it must
read as the THÖR reader reads the raw file: the same samples, the same resampled grid.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from immp_core.data.domains import split_tracks
from immp_core.data.readers import read_thor
from immp_core.data.readers.table import _quick_tracks, _strict_tracks, read_table
from immp_core.data.tracks import Tracks, to_grid
from immp_core.errors import DataFormatError

THOR_RUN = Path(__file__).resolve().parents[1] / "data" / "thor" / "thor1" / "exp-1-run-2.csv"


def _table(tracks: Tracks, label: str, scale: float = 1.0) -> bytes:
    """`tracks` as an upload table: frame = t * scale written exactly, agents as `label`."""
    rows = [
        f"{float(t) * scale!r},{label.format(agent)},{float(x)!r},{float(y)!r}"
        for t, agent, x, y in zip(tracks.t, tracks.agent_id, tracks.x, tracks.y, strict=True)
    ]
    return ("frame,agent_id,x,y\n" + "\n".join(rows) + "\n").encode()


def _columns_of(read: Tracks, raw: Tracks) -> np.ndarray:
    """For each agent column of `to_grid(raw)`, the column of the same agent in `read`'s."""
    pairs = np.unique(np.stack([raw.agent_id, read.agent_id], axis=1), axis=0)
    # One label per agent and one agent per label: the relabelling is a bijection.
    assert len(np.unique(pairs[:, 0])) == len(np.unique(pairs[:, 1])) == len(pairs)
    read_agents = np.unique(read.agent_id)
    return np.searchsorted(read_agents, pairs[:, 1])  # pairs are sorted by the raw id


def test_timestamps_and_text_labels_read_as_the_thor_reader_reads_the_raw_run() -> None:
    raw = read_thor(THOR_RUN)
    assert len(np.unique(np.round(np.diff(np.unique(raw.t)), 3))) > 1  # an irregular clock
    read = read_table(_table(raw, "person-{}"), 1.0, "thor-seconds.csv")
    np.testing.assert_array_equal(read.t, raw.t)
    np.testing.assert_array_equal(read.x, raw.x)
    # "person-10" sorts before "person-2": the labels' numbering is not the raw ids'.
    assert not np.array_equal(read.agent_id, raw.agent_id)
    columns = _columns_of(read, raw)
    want, got = to_grid(raw), to_grid(read)
    assert got.t0 == want.t0 and got.num_steps == want.num_steps
    for field in ("positions", "present", "observed_positions", "observed_present"):
        np.testing.assert_array_equal(getattr(got, field)[:, columns], getattr(want, field))
    expected = {split: len(samples) for split, samples in split_tracks([raw]).items()}
    assert {split: len(s) for split, s in split_tracks([read]).items()} == expected
    assert min(expected.values()) > 0


def test_milliseconds_at_fps_1000_are_the_same_clock() -> None:
    raw = read_thor(THOR_RUN)
    read = read_table(_table(raw, "{}", scale=1000.0), 1000.0, "thor-ms.csv")
    np.testing.assert_allclose(read.t, raw.t, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(read.agent_id, raw.agent_id)  # integer ids stay numbers


def _ids_table(first: str, second: str) -> bytes:
    rows = [f"{frame},{agent},{0.1 * frame},0" for frame in range(12) for agent in (first, second)]
    rows[0] = f"0,{first}.0,0.0,0"  # the first agent's first row written as a float
    return ("frame,agent_id,x,y\n" + "\n".join(rows) + "\n").encode()


def test_integer_ids_are_numbers_text_labels_are_text() -> None:
    numeric = read_table(_ids_table("7", "8"), 2.5, "numbers.csv")
    assert numeric.agents.tolist() == [7, 8]  # "7.0" is agent 7
    labelled = read_table(_ids_table("7", "b"), 2.5, "labels.csv")
    assert len(labelled.agents) == 3  # among text labels, "7.0" and "7" are two labels


def test_a_robot_under_a_text_label_and_errors_that_quote_the_label() -> None:
    lines = ["frame,agent_id,x,y,role"]  # line 1; then robot-A on even lines, walker on odd
    for frame in range(12):
        lines += [f"{frame / 3},robot-A,{frame},0,robot", f"{frame / 3},walker,{frame},1,human"]
    tracks = read_table(("\n".join(lines) + "\n").encode(), 1.0, "labels.csv")
    assert tracks.agent_id[0] != tracks.agent_id[1]
    assert tracks.robot_ids == frozenset({int(tracks.agent_id[0])})
    np.testing.assert_allclose(np.unique(tracks.t), np.arange(12) / 3)
    role_changed = list(lines)
    role_changed[6] = role_changed[6].replace(",human", ",robot")  # line 7, walker
    with pytest.raises(DataFormatError) as caught:
        read_table(("\n".join(role_changed) + "\n").encode(), 1.0, "labels.csv")
    assert (caught.value.line, caught.value.field) == (7, "role")
    assert "agent walker is 'robot' here but 'human' on line 3" in str(caught.value)
    duplicated = list(lines)
    duplicated[6] = lines[2]  # line 7 repeats line 3
    with pytest.raises(DataFormatError) as caught:
        read_table(("\n".join(duplicated) + "\n").encode(), 1.0, "labels.csv")
    assert (caught.value.line, caught.value.field) == (7, "agent_id")
    assert "duplicate row for agent walker at frame 0.0: already on line 3" in str(caught.value)


def test_the_quick_path_reads_a_fractional_clock_as_the_strict_reader() -> None:
    text = _table(read_thor(THOR_RUN), "{}").decode()
    quick = _quick_tracks(text, 1.0, "thor-seconds.csv")
    assert quick is not None
    strict = _strict_tracks(text, 1.0, "thor-seconds.csv")
    for column in ("agent_id", "t", "x", "y"):
        np.testing.assert_array_equal(getattr(quick, column), getattr(strict, column))
