"""Planning in the world frame: scenes of world-frame histories in, world-frame plans out.

A scene is the ego's last 8 positions and its neighbours' last 8 positions, oldest first,
0.4 s apart, in any fixed world frame. A missing point is `None` (or NaN coordinates); a
coordinate is a number (not a boolean) within +-MAX_COORDINATE metres.
Each scene is moved into its ego frame exactly as training samples are (`ego_frame`:
origin at the last observed ego point, +x along the observed heading), planned there,
and the 12 planned points are mapped back with `to_world`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from immp_core import MAX_COORDINATE, OBS_STEPS, PRED_STEPS
from immp_core.data.batch import Batch
from immp_core.data.samples import MIN_EGO_OBSERVED, ego_frame, to_local, to_world
from immp_core.errors import ImmpError
from immp_core.models.base import Planner

Point = Sequence[float | None] | None


class SceneError(ImmpError):
    """A scene that cannot be planned for: wrong history length, bad or missing points."""

    code = "invalid_scene"


@dataclass
class Scene:
    """World-frame histories of one planning request, oldest point first."""

    ego_history: Sequence[Point]
    neighbors: Sequence[Sequence[Point]] = field(default_factory=list)


def history_array(history: Sequence[Point], where: str) -> tuple[np.ndarray, np.ndarray]:
    """(8, 2) float64 points (0 where absent) and their (8,) presence mask."""
    if len(history) != OBS_STEPS:
        raise SceneError(f"{where}: needs {OBS_STEPS} points, got {len(history)}")
    points = np.zeros((OBS_STEPS, 2))
    mask = np.zeros(OBS_STEPS, dtype=bool)
    for step, point in enumerate(history):
        if point is None:
            continue
        if len(point) != 2:
            raise SceneError(f"{where}[{step}]: a point is [x, y] or null, got {list(point)}")
        x, y = point
        if x is None and y is None:
            continue
        if x is None or y is None:
            raise SceneError(f"{where}[{step}]: x and y must both be numbers or both be null")
        if isinstance(x, bool) or isinstance(y, bool):
            raise SceneError(f"{where}[{step}]: coordinates must be numbers, not booleans")
        try:
            xf, yf = float(x), float(y)
        except (TypeError, ValueError) as exc:
            raise SceneError(f"{where}[{step}]: coordinates must be numbers") from exc
        if math.isnan(xf) and math.isnan(yf):
            continue
        if not (abs(xf) <= MAX_COORDINATE and abs(yf) <= MAX_COORDINATE):
            raise SceneError(
                f"{where}[{step}]: coordinates must be finite and within "
                f"+-{MAX_COORDINATE:g} m, got [{xf!r}, {yf!r}]"
            )
        points[step] = (xf, yf)
        mask[step] = True
    return points, mask


@dataclass
class SceneArrays:
    """Checked world-frame histories of scenes: (S, 8, 2) ego, (S, W, 8, 2) neighbours."""

    ego_points: np.ndarray
    ego_mask: np.ndarray  # bool (S, 8)
    neighbor_points: np.ndarray  # zeros where absent, W >= 1
    neighbor_mask: np.ndarray  # bool (S, W, 8)

    def __len__(self) -> int:
        return len(self.ego_points)


def scene_arrays(scenes: Sequence[Scene]) -> SceneArrays:
    """The scenes' histories as arrays; SceneError (naming the scene) if one is bad."""
    if not scenes:
        raise SceneError("no scenes to plan for")
    ego = [history_array(s.ego_history, f"scenes[{i}].ego_history") for i, s in enumerate(scenes)]
    ego_points = np.stack([points for points, _ in ego])
    ego_mask = np.stack([mask for _, mask in ego])
    for i, mask in enumerate(ego_mask):
        # The frame's origin is the last ego point, and a heading and velocity need another.
        if not mask[-1]:
            raise SceneError(f"scenes[{i}].ego_history: the last (current) point is missing")
        if mask.sum() < MIN_EGO_OBSERVED:
            raise SceneError(
                f"scenes[{i}].ego_history: needs at least {MIN_EGO_OBSERVED} present points"
            )
    width = max(1, max(len(s.neighbors) for s in scenes))
    neighbor_points = np.zeros((len(scenes), width, OBS_STEPS, 2))
    neighbor_mask = np.zeros((len(scenes), width, OBS_STEPS), dtype=bool)
    for i, scene in enumerate(scenes):
        for j, history in enumerate(scene.neighbors):
            where = f"scenes[{i}].neighbors[{j}].history"
            neighbor_points[i, j], neighbor_mask[i, j] = history_array(history, where)
    return SceneArrays(ego_points, ego_mask, neighbor_points, neighbor_mask)


def concat_scene_arrays(parts: Sequence[SceneArrays]) -> SceneArrays:
    """The scenes of every part, in order, neighbours padded (absent) to the widest."""
    if len(parts) == 1:
        return parts[0]
    size = sum(len(part) for part in parts)
    width = max(part.neighbor_points.shape[1] for part in parts)
    neighbor_points = np.zeros((size, width, OBS_STEPS, 2))
    neighbor_mask = np.zeros((size, width, OBS_STEPS), dtype=bool)
    start = 0
    for part in parts:
        stop, part_width = start + len(part), part.neighbor_points.shape[1]
        neighbor_points[start:stop, :part_width] = part.neighbor_points
        neighbor_mask[start:stop, :part_width] = part.neighbor_mask
        start = stop
    return SceneArrays(
        np.concatenate([part.ego_points for part in parts]),
        np.concatenate([part.ego_mask for part in parts]),
        neighbor_points,
        neighbor_mask,
    )


def arrays_to_batch(arrays: SceneArrays) -> tuple[Batch, np.ndarray, np.ndarray]:
    """The scenes as an ego-frame Batch (no future targets) with each scene's origin, heading."""
    ego_points, ego_mask = arrays.ego_points, arrays.ego_mask
    origin, heading = ego_frame(ego_points, ego_mask)
    local_ego = to_local(ego_points, origin, heading) * ego_mask[..., None]
    local_neighbors = (
        to_local(arrays.neighbor_points, origin, heading) * arrays.neighbor_mask[..., None]
    )
    size, width = arrays.neighbor_mask.shape[:2]
    batch = Batch(
        ego_past=torch.from_numpy(local_ego.astype(np.float32)),
        ego_past_mask=torch.from_numpy(ego_mask),
        # Futures are training targets only; a forward pass never reads them.
        ego_future=torch.zeros(size, PRED_STEPS, 2),
        neighbor_past=torch.from_numpy(local_neighbors.astype(np.float32)),
        neighbor_past_mask=torch.from_numpy(arrays.neighbor_mask),
        neighbor_future=torch.zeros(size, width, PRED_STEPS, 2),
        neighbor_future_mask=torch.zeros(size, width, PRED_STEPS, dtype=torch.bool),
    )
    return batch, origin, heading


def scenes_to_batch(scenes: Sequence[Scene]) -> tuple[Batch, np.ndarray, np.ndarray]:
    """`arrays_to_batch` of the checked scenes."""
    return arrays_to_batch(scene_arrays(scenes))


def plan_world(model: Planner, scenes: Sequence[Scene]) -> np.ndarray:
    """(S, 12, 2) float64 world-frame plans, one per scene, 0.4 s apart."""
    batch, origin, heading = scenes_to_batch(scenes)
    return world_plans(local_plans(model, batch), origin, heading)


def local_plans(model: Planner, batch: Batch) -> np.ndarray:
    """(B, 12, 2) float64 ego-frame plans of the model in eval mode, outside autograd."""
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            return model(batch).double().numpy()
    finally:
        model.train(was_training)


def world_plans(local: np.ndarray, origin: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Ego-frame plans mapped back to the world; SceneError if one is not finite."""
    return finite_plans(to_world(local, origin, heading))


def finite_plans(plans: np.ndarray) -> np.ndarray:
    """(S, 12, 2) world-frame plans as they are; SceneError naming a scene whose plan is not
    finite (bounded inputs keep float32 finite; a model that still overflows must not
    answer null)."""
    bad = ~np.isfinite(plans).all(axis=(1, 2))
    if bad.any():
        raise SceneError(f"scenes[{int(np.argmax(bad))}]: the model's plan is not finite")
    return plans
