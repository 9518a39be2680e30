"""Constant velocity: the ego keeps the velocity of its last two observed points."""

from __future__ import annotations

import torch

from immp_core import PRED_STEPS
from immp_core.data.batch import Batch
from immp_core.models.layers import constant_velocity


def constant_velocity_plan(batch: Batch) -> torch.Tensor:
    """(B, 12, 2) plan in the ego frame.

    The velocity is the displacement between the last two present ego points per step
    (when the second-last step is absent, the two latest present points and the gap
    between them); an ego with a single present point stays where it is.
    """
    return constant_velocity(batch.ego_past, batch.ego_past_mask, PRED_STEPS)
