"""An upload whose agents move faster than people or robots is refused, naming the cause."""

from __future__ import annotations

import re

import numpy as np
import pytest

from immp_core.data.domains import data_root
from immp_core.data.readers.table import read_table
from immp_core.data.speeds import MAX_MEDIAN_SPEED, median_speed
from immp_core.data.tracks import Tracks
from immp_core.errors import ImplausibleSpeedError

ZARA = "eth_ucy/files/crowds_zara01.txt"


def tracks(rows: list[tuple[int, float, float, float]]) -> Tracks:
    agent, t, x, y = (np.array(column) for column in zip(*rows, strict=True))
    return Tracks(agent.astype(np.int64), t.astype(float), x.astype(float), y.astype(float))


def test_median_speed_is_over_each_agents_consecutive_points() -> None:
    # Agent 1 walks at 1 m/s and agent 2 stands still (two pairs each), then agent 2
    # reappears 10 s later 50 m away: a gap, not a step, so the median of 1, 1, 0, 0.
    rows = [(1, 0.4 * k, 0.4 * k, 0.0) for k in range(3)]
    rows += [(2, 0.0, 5.0, 5.0), (2, 0.4, 5.0, 5.0), (2, 0.8, 5.0, 5.0), (2, 10.8, 55.0, 5.0)]
    # Listed out of order, and agent 1's last point next to agent 2's first.
    shuffled = [rows[i] for i in (6, 2, 4, 0, 5, 3, 1)]
    assert median_speed(tracks(shuffled)) == pytest.approx(0.5)
    assert median_speed(tracks(rows[::-1])) == pytest.approx(0.5)
    # Agents that are never seen twice give no speed.
    assert median_speed(tracks([(1, 0.0, 0.0, 0.0), (2, 0.4, 900.0, 0.0)])) is None


def test_agent_boundaries_are_not_steps() -> None:
    # Each agent stands still; consecutive rows of different agents lie 100 m apart.
    rows = [(a, 0.4 * k, 100.0 * a, 0.0) for a in range(3) for k in range(3)]
    assert median_speed(tracks(rows)) == 0.0


def table(scale: float, rows: int = 1500) -> bytes:
    raw = np.loadtxt(data_root() / ZARA)[:rows]
    lines = [f"{int(f)},{int(a)},{x * scale:.4f},{y * scale:.4f}" for f, a, x, y in raw]
    return ("frame,agent_id,x,y\n" + "\n".join(lines) + "\n").encode()


def test_a_real_table_in_metres_passes_and_in_centimetres_is_refused() -> None:
    metres = read_table(table(1.0), 25.0, "zara.csv")
    speed = median_speed(metres)
    assert speed is not None and 0.5 < speed < 2.0
    with pytest.raises(ImplausibleSpeedError, match="centimetres or millimetres") as raised:
        read_table(table(100.0), 25.0, "zara.csv")
    assert raised.value.code == "implausible_speed" and raised.value.file == "zara.csv"
    quoted = re.search(r"median ([\d,.]+) m/s", str(raised.value))
    assert quoted and float(quoted[1].replace(",", "")) == pytest.approx(speed * 100, rel=1e-3)


def test_a_clock_read_too_fast_is_refused_and_the_bound_sits_between() -> None:
    speed = median_speed(read_table(table(1.0), 25.0, "zara.csv"))
    assert speed is not None
    # Frame numbers at 25 fps given as 25x that: every speed reads 25x too high.
    with pytest.raises(ImplausibleSpeedError, match="fps 1"):
        read_table(table(1.0), 625.0, "zara.csv")
    assert speed * 10 < MAX_MEDIAN_SPEED < speed * 25
