"""Whether an uploaded table moves its agents at speeds people and ground robots move at.

A table in centimetres or millimetres, or one given an `fps` far too high for its clock
(25 for timestamps in seconds), parses cleanly and splits into windows, yet
every planner then meets agents moving 25 to 1,000 times their real speed: a merge job
would run to the end and serve a planner fit for nothing. The median speed over every
agent's consecutive points tells such a table apart at once, so the upload is refused
with a message naming the likely cause.
"""

from __future__ import annotations

import numpy as np

from immp_core.data.tracks import DEFAULT_MAX_GAP_SECONDS, Tracks
from immp_core.errors import ImplausibleSpeedError

# Metres per second: faster than any pedestrian, wheelchair or ground robot the backbones
# plan for (people walk at ~1.3, cars in towns stay below ~15), and slower than people
# recorded in centimetres (~130) or with a 25x fast clock (~33).
MAX_MEDIAN_SPEED = 20.0


def median_speed(tracks: Tracks, max_gap_seconds: float = DEFAULT_MAX_GAP_SECONDS) -> float | None:
    """Median speed (m/s) between each agent's consecutive points at most `max_gap_seconds`
    apart; None where no agent has two such points."""
    order = np.lexsort((tracks.t, tracks.agent_id))
    agent, t = tracks.agent_id[order], tracks.t[order]
    dt = np.diff(t)
    pairs = (agent[1:] == agent[:-1]) & (dt > 0) & (dt <= max_gap_seconds)
    if not pairs.any():
        return None
    step = np.hypot(np.diff(tracks.x[order]), np.diff(tracks.y[order]))
    return float(np.median(step[pairs] / dt[pairs]))


def check_plausible_speed(tracks: Tracks, name: str) -> None:
    """Refuse `tracks` (read from the file `name`) whose median speed exceeds
    `MAX_MEDIAN_SPEED`."""
    speed = median_speed(tracks)
    if speed is not None and speed > MAX_MEDIAN_SPEED:
        raise ImplausibleSpeedError(
            f"agents move at a median {speed:,.1f} m/s between consecutive points, faster "
            f"than people or ground robots move (at most {MAX_MEDIAN_SPEED:g} m/s): "
            "coordinates must be metres (centimetres or millimetres read 100 or 1,000 times "
            "too fast), and a point's time is frame / fps (timestamps in seconds need fps 1)",
            file=name,
        )
