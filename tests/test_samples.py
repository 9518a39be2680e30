"""Windows, masks and ego-frame coordinates on hand-made tracks, written out by hand."""

from __future__ import annotations

import numpy as np
import pytest

from immp_core.data.batch import collate
from immp_core.data.samples import build_samples, to_world
from immp_core.data.tracks import Tracks, to_grid


def _tracks(
    rows: list[tuple[int, int, float, float]], robots: frozenset[int] = frozenset()
) -> Tracks:
    """Rows of (agent, step, x, y) with steps 0.4 s apart."""
    a = np.array(rows, dtype=np.float64)
    return Tracks(a[:, 0].astype(np.int64), a[:, 1] * 0.4, a[:, 2], a[:, 3], robots, "hand")


def _walkers() -> Tracks:
    # Agent 1 walks +x at 1 m/s along y=5 for 20 steps; agent 2 walks beside it along y=7
    # from step 3 on; agent 3 appears only in the future (steps 10..19).
    rows = [(1, k, 10 + 0.4 * k, 5.0) for k in range(20)]
    rows += [(2, k, 10 + 0.4 * k, 7.0) for k in range(3, 20)]
    rows += [(3, k, 20.0, 0.0) for k in range(10, 20)]
    return _tracks(rows)


def test_every_agent_takes_a_turn_and_windows_are_written_out() -> None:
    samples = build_samples([to_grid(_walkers())])
    # One window (20 steps); agents 1 and 2 are eligible, agent 3 is not observed at step 7.
    assert list(samples.ego_id) == [1, 2]
    ego = 0
    np.testing.assert_allclose(samples.origin[ego], [12.8, 5.0])
    assert samples.heading[ego] == pytest.approx(0.0)
    expected_past = [
        [-2.8, 0],
        [-2.4, 0],
        [-2.0, 0],
        [-1.6, 0],
        [-1.2, 0],
        [-0.8, 0],
        [-0.4, 0],
        [0, 0],
    ]
    np.testing.assert_allclose(samples.ego_past[ego], expected_past, atol=1e-5)
    assert samples.ego_past_mask[ego].all()
    np.testing.assert_allclose(samples.ego_future[ego][:, 0], 0.4 * np.arange(1, 13), atol=1e-5)
    np.testing.assert_allclose(samples.ego_future[ego][:, 1], 0.0, atol=1e-5)
    # Ego 1 has exactly one neighbour (agent 2); agent 3 has no past and is not one.
    assert list(samples.neighbor_counts) == [1, 1]
    row = samples.neighbor_offsets[ego]
    assert list(samples.neighbor_past_mask[row]) == [
        False,
        False,
        False,
        True,
        True,
        True,
        True,
        True,
    ]
    np.testing.assert_allclose(
        samples.neighbor_past[row],
        [[0, 0], [0, 0], [0, 0], [-1.6, 2], [-1.2, 2], [-0.8, 2], [-0.4, 2], [0, 2]],
        atol=1e-5,
    )
    assert samples.neighbor_future_mask[row].all()
    np.testing.assert_allclose(samples.neighbor_future[row][-1], [4.8, 2.0], atol=1e-5)


def test_heading_rotation_and_the_way_back_to_the_world() -> None:
    # The ego walks +y; a neighbour walks beside it at x=1, i.e. on its right.
    rows = [(1, k, 0.0, 0.5 * k) for k in range(20)] + [(2, k, 1.0, 0.5 * k) for k in range(20)]
    samples = build_samples([to_grid(_tracks(rows))])
    ego = int(np.flatnonzero(samples.ego_id == 1)[0])
    assert samples.heading[ego] == pytest.approx(np.pi / 2)
    np.testing.assert_allclose(samples.ego_past[ego][0], [-3.5, 0.0], atol=1e-5)
    row = samples.neighbor_offsets[ego]
    np.testing.assert_allclose(samples.neighbor_past[row][-1], [0.0, -1.0], atol=1e-5)
    world = to_world(
        samples.ego_future[ego : ego + 1],
        samples.origin[ego : ego + 1],
        samples.heading[ego : ego + 1],
    )
    np.testing.assert_allclose(world[0][:, 1], 0.5 * np.arange(8, 20), atol=1e-5)


def test_no_future_point_of_the_ego_reaches_the_model_input() -> None:
    base = build_samples([to_grid(_walkers())])
    rows = [(1, k, 10 + 0.4 * k, 5.0 + (3.0 if k >= 8 else 0.0)) for k in range(20)]
    rows += [(2, k, 10 + 0.4 * k, 7.0) for k in range(3, 20)]
    moved = build_samples([to_grid(_tracks(rows))])
    ego = 0
    for name in ("ego_past", "ego_past_mask", "origin", "heading"):
        np.testing.assert_array_equal(getattr(base, name)[ego], getattr(moved, name)[ego])
    row = base.neighbor_offsets[ego]
    np.testing.assert_array_equal(base.neighbor_past[row], moved.neighbor_past[row])
    assert not np.allclose(base.ego_future[ego], moved.ego_future[ego])


def test_a_marked_robot_is_the_only_ego() -> None:
    samples = build_samples(
        [to_grid(Tracks(**{**_walkers().__dict__, "robot_ids": frozenset({2})}))]
    )
    assert list(samples.ego_id) == [2]


def test_missing_past_point_is_masked_and_long_gaps_are_not_bridged() -> None:
    rows = [(1, k, 0.4 * k, 0.0) for k in range(20) if k != 2]
    rows += [(2, k, 0.4 * k, 3.0) for k in range(20) if k not in (1, 2, 3, 4)]
    grid = to_grid(_tracks(rows))
    # A one-step hole (0.8 s between samples) is interpolated; a four-step hole is not.
    assert grid.present[:, 0].all()
    np.testing.assert_allclose(grid.positions[2, 0], [0.8, 0.0])
    assert list(grid.present[:6, 1]) == [True, False, False, False, False, True]


def test_unaligned_clocks_are_resampled_onto_one_grid() -> None:
    # Agent 2's clock runs 0.1 s late: its positions at grid times are interpolated.
    ts = np.arange(25) * 0.4
    tracks = Tracks(
        np.r_[np.ones(25), np.full(25, 2)].astype(np.int64),
        np.r_[ts, ts + 0.1],
        np.r_[ts, ts + 0.1],
        np.r_[np.zeros(25), np.ones(25)],
    )
    grid = to_grid(tracks)
    assert grid.num_steps == 25
    np.testing.assert_allclose(grid.positions[1:25, 1, 0], ts[1:25], atol=1e-9)
    assert not grid.present[0, 1]


def test_batches_pad_to_the_largest_neighbourhood_in_the_batch() -> None:
    rows = [(a, k, 0.4 * k, float(a)) for a in range(1, 6) for k in range(20)]
    rows += [(9, k, 0.4 * k, 30.0) for k in range(20, 40)] + [
        (8, k, 0.4 * k, 31.0) for k in range(20, 40)
    ]
    samples = build_samples([to_grid(_tracks(rows))])
    crowded = int(np.flatnonzero(samples.neighbor_counts == 4)[0])
    lonely = int(np.flatnonzero(samples.neighbor_counts == 1)[0])
    assert collate(samples, np.array([lonely])).neighbor_past.shape == (1, 1, 8, 2)
    batch = collate(samples, np.array([lonely, crowded]))
    assert batch.neighbor_past.shape == (2, 4, 8, 2)
    assert batch.neighbor_mask.sum(1).tolist() == [1, 4]
    nearest = collate(samples, np.array([crowded]), max_neighbors=2)
    assert nearest.neighbor_past.shape[1] == 2
