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


def scenes_to_batch(scenes: Sequence[Scene]) -> tuple[Batch, np.ndarray, np.ndarray]:
    """The scenes as an ego-frame Batch (no future targets) with each scene's origin, heading."""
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
    origin, heading = ego_frame(ego_points, ego_mask)
    width = max(1, max(len(s.neighbors) for s in scenes))
    neighbor_points = np.zeros((len(scenes), width, OBS_STEPS, 2))
    neighbor_mask = np.zeros((len(scenes), width, OBS_STEPS), dtype=bool)
    for i, scene in enumerate(scenes):
        for j, history in enumerate(scene.neighbors):
            where = f"scenes[{i}].neighbors[{j}].history"
            neighbor_points[i, j], neighbor_mask[i, j] = history_array(history, where)
    local_ego = to_local(ego_points, origin, heading) * ego_mask[..., None]
    local_neighbors = to_local(neighbor_points, origin, heading) * neighbor_mask[..., None]
    size = len(scenes)
    batch = Batch(
        ego_past=torch.from_numpy(local_ego.astype(np.float32)),
        ego_past_mask=torch.from_numpy(ego_mask),
        # Futures are training targets only; a forward pass never reads them.
        ego_future=torch.zeros(size, PRED_STEPS, 2),
        neighbor_past=torch.from_numpy(local_neighbors.astype(np.float32)),
        neighbor_past_mask=torch.from_numpy(neighbor_mask),
        neighbor_future=torch.zeros(size, width, PRED_STEPS, 2),
        neighbor_future_mask=torch.zeros(size, width, PRED_STEPS, dtype=torch.bool),
    )
    return batch, origin, heading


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
    plans = to_world(local, origin, heading)
    # Bounded inputs keep float32 finite; a model that still overflows must not answer null.
    bad = ~np.isfinite(plans).all(axis=(1, 2))
    if bad.any():
        raise SceneError(f"scenes[{int(np.argmax(bad))}]: the model's plan is not finite")
    return plans


def concat_batches(batches: Sequence[Batch]) -> Batch:
    """One batch of every scene of `batches`, in order, neighbours padded to the widest."""
    width = max(batch.neighbor_past.shape[1] for batch in batches)

    def widened(tensor: torch.Tensor) -> torch.Tensor:
        missing = width - tensor.shape[1]
        if missing == 0:
            return tensor
        padding = tensor.new_zeros((tensor.shape[0], missing, *tensor.shape[2:]))
        return torch.cat([tensor, padding], dim=1)

    return Batch(
        ego_past=torch.cat([b.ego_past for b in batches]),
        ego_past_mask=torch.cat([b.ego_past_mask for b in batches]),
        ego_future=torch.cat([b.ego_future for b in batches]),
        neighbor_past=torch.cat([widened(b.neighbor_past) for b in batches]),
        neighbor_past_mask=torch.cat([widened(b.neighbor_past_mask) for b in batches]),
        neighbor_future=torch.cat([widened(b.neighbor_future) for b in batches]),
        neighbor_future_mask=torch.cat([widened(b.neighbor_future_mask) for b in batches]),
    )
