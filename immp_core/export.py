"""A planner as a self-contained TorchScript file that plans in the world frame.

The file needs only `torch` to run (`torch.jit.load(path)`), not this package. Its
`forward(ego_history, neighbor_histories)` takes

- `ego_history`: (S, 8, 2) float64 world-frame points, oldest first, 0.4 s apart;
  NaN marks a missing point; the last point must be present and at least two present,
- `neighbor_histories`: (S, K, 8, 2) float64 in the same frame, NaN for missing points
  and for padding rows (a scene with fewer neighbours than K); K may be 0,

and returns (S, 12, 2) float64 world-frame plans, 0.4 s apart: exactly what `/plan`
and `immp_core.planning.plan_world` answer for the same scenes. The frame handling is
inside the file: each scene is moved into its ego frame (origin at the last ego point,
+x along the observed heading, heading 0 below 0.2 m of observed motion), planned, and
mapped back. The file does not check its inputs the way `/plan` does.
"""

from __future__ import annotations

import io
import warnings

import numpy as np
import torch
from torch import nn

from immp_core import OBS_STEPS, PRED_STEPS
from immp_core.data.batch import Batch
from immp_core.data.samples import MIN_HEADING_DISPLACEMENT
from immp_core.models.base import Planner
from immp_core.planning import SceneArrays

PADDING_ROWS = 2


def _rotation(heading: torch.Tensor) -> torch.Tensor:
    """(S,) headings -> (S, 2, 2) matrices whose rows are the local x and y axes."""
    cos, sin = torch.cos(heading), torch.sin(heading)
    return torch.stack([torch.stack([cos, sin], -1), torch.stack([-sin, cos], -1)], -2)


class WorldFramePlanner(nn.Module):
    """World-frame histories (NaN = missing) in, world-frame plans out, around a planner."""

    def __init__(self, planner: Planner) -> None:
        super().__init__()
        self.planner = planner.eval().requires_grad_(False)

    def forward(self, ego_history: torch.Tensor, neighbor_histories: torch.Tensor) -> torch.Tensor:
        ego_mask = ~torch.isnan(ego_history).any(-1)
        origin = ego_history[:, -1, :]
        first = ego_mask.to(torch.int64).argmax(dim=1)
        start = ego_history.gather(1, first[:, None, None].expand(-1, 1, 2)).squeeze(1)
        delta = origin - start
        moved = torch.hypot(delta[:, 0], delta[:, 1]) >= MIN_HEADING_DISPLACEMENT
        heading = torch.where(moved, torch.atan2(delta[:, 1], delta[:, 0]), 0.0)
        rotation = _rotation(heading)
        # All-missing rows keep K >= 2 whatever was given (a traced transformer refuses a
        # width of 1 that it was not traced with); masked rows never reach a plan.
        padding = torch.full_like(
            ego_history[:, None].expand(-1, PADDING_ROWS, -1, -1), float("nan")
        )
        neighbors = torch.cat([neighbor_histories, padding], dim=1)
        neighbor_mask = ~torch.isnan(neighbors).any(-1)

        def local(points: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
            flat = points.reshape(points.shape[0], -1, 2) - origin[:, None, :]
            moved_points = (flat @ rotation.transpose(1, 2)).reshape(points.shape)
            return torch.where(mask[..., None], moved_points, 0.0).to(torch.float32)

        size, width = ego_history.shape[0], neighbors.shape[1]
        batch = Batch(
            ego_past=local(ego_history, ego_mask),
            ego_past_mask=ego_mask,
            ego_future=torch.zeros(size, PRED_STEPS, 2),
            neighbor_past=local(neighbors, neighbor_mask),
            neighbor_past_mask=neighbor_mask,
            neighbor_future=torch.zeros(size, width, PRED_STEPS, 2),
            neighbor_future_mask=torch.zeros(size, width, PRED_STEPS, dtype=torch.bool),
        )
        plan = self.planner(batch).to(torch.float64)
        return plan @ rotation + origin[:, None, :]


def example_inputs(scenes: int = 2, neighbors: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    """Walkers on straight lines: what the trace runs once (every neighbour present)."""
    steps = torch.arange(OBS_STEPS, dtype=torch.float64)
    ego = torch.stack([steps * 0.5, steps * 0.1], -1).expand(scenes, -1, -1).clone()
    offsets = torch.arange(1, neighbors + 1, dtype=torch.float64)[:, None, None]
    others = (ego[:, None] + offsets).clone()
    return ego, others


def traced_planner(planner: Planner) -> torch.jit.ScriptModule:
    """`planner` behind `WorldFramePlanner`, traced to TorchScript (in memory).

    One call runs the whole forward in TorchScript's interpreter instead of hundreds of
    Python-level operator calls, which is what a small batch's forward spends its time on.
    """
    wrapper = WorldFramePlanner(planner)
    with torch.no_grad(), warnings.catch_warnings():
        # The trace keeps `final_hidden`'s "some rows present" branch; an LSTM over zero
        # rows gives the same zeros, so scenes with no neighbours plan alike (tested).
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        # torch 2.13 marks TorchScript deprecated; the pinned torch still runs it fully.
        warnings.simplefilter("ignore", DeprecationWarning)
        return torch.jit.trace(wrapper, example_inputs(), check_trace=False)


def to_torchscript(planner: Planner) -> bytes:
    """The bytes of a TorchScript file of `planner` behind `WorldFramePlanner`."""
    buffer = io.BytesIO()
    torch.jit.save(traced_planner(planner), buffer)
    return buffer.getvalue()


def world_frame_inputs(arrays: SceneArrays) -> tuple[torch.Tensor, torch.Tensor]:
    """Checked scenes as the traced planner's inputs: NaN for every absent point."""
    ego = np.where(arrays.ego_mask[..., None], arrays.ego_points, np.nan)
    neighbors = np.where(arrays.neighbor_mask[..., None], arrays.neighbor_points, np.nan)
    return torch.from_numpy(ego), torch.from_numpy(neighbors)
