"""World-frame planning: the ego frame round trip, rigid motions of a scene, missing points."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
import torch

from immp_core.data.batch import collate
from immp_core.data.domains import load_split
from immp_core.data.samples import to_world
from immp_core.models.registry import build
from immp_core.planning import Scene, SceneError, plan_world

TINY = {"hidden": 8}


@pytest.fixture(scope="module")
def trained_model() -> torch.nn.Module:
    """A tiny real planner with non-zero heads (a few steps on real THÖR samples)."""
    torch.manual_seed(0)
    model = build("gametheoretic", TINY)
    samples = load_split("thor", "train").subset(np.arange(64))
    batch = collate(samples, np.arange(len(samples)))
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    for stage in model.stages:
        for _ in range(5):
            optimizer.zero_grad()
            model.loss(batch, stage).backward()
            optimizer.step()
    return model.eval()


def walker(start: tuple[float, float], step: tuple[float, float]) -> list[list[float]]:
    return [[start[0] + k * step[0], start[1] + k * step[1]] for k in range(8)]


def transform(points: np.ndarray, angle: float, shift: tuple[float, float]) -> np.ndarray:
    rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    return points @ rot.T + np.asarray(shift)


def moved(scene: Scene, angle: float, shift: tuple[float, float]) -> Scene:
    def one(history: list) -> list:
        return [
            None if p is None else transform(np.asarray([p], float), angle, shift)[0].tolist()
            for p in history
        ]

    return Scene(one(list(scene.ego_history)), [one(list(n)) for n in scene.neighbors])


def test_untrained_planner_continues_a_straight_walk_in_the_world_frame() -> None:
    # Zero-initialised residual heads: a fresh planner is constant velocity in its ego frame.
    torch.manual_seed(0)
    model = build("gametheoretic", TINY)
    scene = Scene(walker((10.0, -3.0), (0.3, 0.4)), [walker((12.0, -1.0), (-0.2, 0.0))])
    plan = plan_world(model, [scene])
    expected = np.array([[10.0 + 0.3 * (7 + k), -3.0 + 0.4 * (7 + k)] for k in range(1, 13)])
    np.testing.assert_allclose(plan[0], expected, atol=1e-4)


def test_rigid_motion_of_the_scene_moves_the_plan_identically(trained_model) -> None:
    scene = Scene(
        walker((1.0, 2.0), (0.35, 0.1)),
        [walker((3.0, 2.5), (-0.3, 0.05)), walker((2.0, 0.0), (0.0, 0.3))],
    )
    plan = plan_world(trained_model, [scene])[0]
    straight = np.array(walker((1.0, 2.0), (0.35, 0.1)))[-1] + np.outer(
        np.arange(1, 13), (0.35, 0.1)
    )
    assert np.abs(plan - straight).max() > 1e-3  # the trained heads do change the plan
    for angle, shift in ((math.pi / 3, (5.0, -7.0)), (-2.5, (100.0, 40.0))):
        plan_moved = plan_world(trained_model, [moved(scene, angle, shift)])[0]
        np.testing.assert_allclose(plan_moved, transform(plan, angle, shift), atol=1e-4)


def test_batch_of_scenes_equals_scenes_one_by_one(trained_model) -> None:
    scenes = [
        Scene(walker((0.0, 0.0), (0.3, 0.0)), [walker((1.0, 1.0), (0.0, -0.2))]),
        Scene(walker((5.0, 5.0), (0.0, 0.4)), []),
        Scene(
            walker((-2.0, 1.0), (0.2, 0.2)),
            [walker((0.0, 0.0), (0.1, 0.1)), walker((-1.0, 2.0), (0.2, 0.0))],
        ),
    ]
    together = plan_world(trained_model, scenes)
    for i, scene in enumerate(scenes):
        np.testing.assert_allclose(together[i], plan_world(trained_model, [scene])[0], atol=1e-5)


def test_missing_points(trained_model) -> None:
    ego = walker((0.0, 0.0), (0.3, 0.1))
    gappy: list = [None, None, *ego[2:5], [math.nan, math.nan], *ego[6:]]
    neighbor = walker((1.0, 0.5), (-0.1, 0.2))
    plan = plan_world(trained_model, [Scene(gappy, [neighbor, [None] * 8])])
    assert plan.shape == (1, 12, 2) and np.isfinite(plan).all()
    # A neighbour with no present point is no neighbour at all.
    np.testing.assert_allclose(
        plan, plan_world(trained_model, [Scene(gappy, [neighbor])]), atol=1e-5
    )


@pytest.mark.parametrize(
    ("ego", "neighbors", "message"),
    [
        (walker((0, 0), (0.3, 0))[:7], [], "needs 8 points"),
        ([*walker((0, 0), (0.3, 0))[:7], None], [], "last (current) point is missing"),
        ([None] * 7 + [[1.0, 1.0]], [], "at least 2 present points"),
        ([*walker((0, 0), (0.3, 0))[:7], [math.inf, 0.0]], [], "finite"),
        ([*walker((0, 0), (0.3, 0))[:7], [1.0, None]], [], "both be numbers"),
        (walker((0, 0), (0.3, 0)), [[[0.0, 0.0]] * 9], "neighbors[0].history: needs 8"),
        (walker((0, 0), (0.3, 0)), [[[0.0, 0.0, 1.0]] * 8], "[x, y] or null"),
    ],
)
def test_bad_scenes_are_domain_errors(trained_model, ego, neighbors, message) -> None:
    with pytest.raises(SceneError, match=re.escape(message)):
        plan_world(trained_model, [Scene(ego, neighbors)])
    assert SceneError("x").code == "invalid_scene"


def test_no_scenes_is_an_error(trained_model) -> None:
    with pytest.raises(SceneError):
        plan_world(trained_model, [])


def test_round_trip_of_a_real_sample_matches_the_stored_frame(trained_model) -> None:
    # A real THÖR test sample given in world coordinates plans exactly like its stored
    # ego-frame batch: the service's frame handling equals the training data's.
    samples = load_split("thor", "test").subset(np.arange(4))
    batch = collate(samples, np.arange(4))
    with torch.no_grad():
        local = trained_model(batch).double().numpy()
    expected = to_world(local, samples.origin, samples.heading)
    scenes = []
    for i in range(4):
        ego = to_world(
            samples.ego_past[i : i + 1].astype(float),
            samples.origin[i : i + 1],
            samples.heading[i : i + 1],
        )[0]
        rows = range(samples.neighbor_offsets[i], samples.neighbor_offsets[i + 1])
        neighbors = []
        for r in rows:
            world = to_world(
                samples.neighbor_past[r : r + 1].astype(float),
                samples.origin[i : i + 1],
                samples.heading[i : i + 1],
            )[0]
            neighbors.append(
                [
                    p.tolist() if m else None
                    for p, m in zip(world, samples.neighbor_past_mask[r], strict=True)
                ]
            )
        scenes.append(
            Scene(
                [
                    p.tolist() if m else None
                    for p, m in zip(ego, samples.ego_past_mask[i], strict=True)
                ],
                neighbors,
            )
        )
    np.testing.assert_allclose(plan_world(trained_model, scenes), expected, atol=1e-3)
