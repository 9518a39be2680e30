"""TorchScript export: the file plans in the world frame exactly as `plan_world` does."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch

from immp_core.export import to_torchscript
from immp_core.models.registry import build
from immp_core.planning import Scene, plan_world

CONFIGS = {
    "gametheoretic": {"hidden": 8},
    "dipp": {"hidden": 8, "heads": 2, "feedforward": 16},
    "dtpp": {"hidden": 8, "heads": 2, "feedforward": 16},
}


def perturbed(architecture: str):
    """A planner off its zero-initialised heads, so plans are not just constant velocity."""
    torch.manual_seed(0)
    model = build(architecture, CONFIGS[architecture])
    with torch.no_grad():
        for parameter in model.parameters():
            parameter += 0.05 * torch.randn_like(parameter)
    return model


def walks(count: int, seed: int) -> list[Scene]:
    """Scenes of 0..count-1 neighbours, with a missing ego point and a missing neighbour point."""
    rng = np.random.default_rng(seed)
    scenes = []
    for i in range(count):
        ego: list = np.cumsum(rng.normal(0.3, 0.1, (8, 2)), 0).tolist()
        neighbors = [
            (np.cumsum(rng.normal(-0.2, 0.2, (8, 2)), 0) + rng.normal(0, 2, 2)).tolist()
            for _ in range(i)
        ]
        if i == 2:
            neighbors[1][0] = None
        if i == 3:
            ego[0] = None
        scenes.append(Scene(ego, neighbors))
    return scenes


def as_arrays(scenes: list[Scene]) -> tuple[torch.Tensor, torch.Tensor]:
    """The file's inputs: NaN for every missing point and padding row."""
    width = max(len(s.neighbors) for s in scenes)
    ego = np.full((len(scenes), 8, 2), np.nan)
    neighbors = np.full((len(scenes), width, 8, 2), np.nan)
    for i, scene in enumerate(scenes):
        for t, point in enumerate(scene.ego_history):
            if point is not None:
                ego[i, t] = point
        for j, history in enumerate(scene.neighbors):
            for t, point in enumerate(history):
                if point is not None:
                    neighbors[i, j, t] = point
    return torch.from_numpy(ego), torch.from_numpy(neighbors)


@pytest.mark.parametrize("architecture", sorted(CONFIGS))
def test_torchscript_plans_match_plan_world(architecture: str) -> None:
    model = perturbed(architecture)
    scripted = torch.jit.load(io.BytesIO(to_torchscript(model)))
    for scenes in (walks(5, 0), walks(1, 1), [Scene(s.ego_history) for s in walks(3, 2)]):
        expected = plan_world(model, scenes)
        assert not np.allclose(
            expected, plan_world(build(architecture, CONFIGS[architecture]), scenes)
        )
        got = scripted(*as_arrays(scenes)).numpy()
        assert got.shape == expected.shape
        np.testing.assert_allclose(got, expected, atol=1e-6)
