"""DIPP-style backbone (Huang et al. 2023, "Differentiable Integrated Motion Prediction and
Planning"), written from the paper's description for ego-centric pedestrian scenes.

Kept from DIPP: an LSTM history encoder for the ego and one shared by the other agents,
a Transformer encoder over the [ego, agents] tokens for agent-agent interaction, and a
joint decoder that predicts every neighbour's future and an ego plan from the same
interaction features, trained together (plan imitation + prediction).
Left out, for robot scenes without maps: the map encoder and agent-map attention, the
multi-modal prediction with mode scores (one mode here), and the differentiable
nonlinear optimiser that refines the initial plan under a learned cost; the decoded
plan is the output. The collision awareness the optimiser's safety cost provided comes
from the 0.1 x CHOMP term of the loss instead, as for the other backbones.

Loss = imitation(plan, ego future) + 0.1 x CHOMP(plan, neighbours' futures)
       + 1.0 x masked imitation(predictions, neighbours' futures); the prediction weight
1.0 gives both decoders the same scale of error signal (the same term, in the same
unit). The imitation term is the mean displacement (L2, the training form of ADE) by
default, or the reference's MSE with `imitation_loss="mse"`.
Both decoders predict corrections to constant velocity (positions = constant-velocity
extrapolation + cumulative displacements) and start at zero, like the GameTheoretic
heads: theta_0 plans exactly like the constant-velocity baseline.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import nn

from immp_core import PRED_STEPS
from immp_core.data.batch import Batch
from immp_core.losses import check_imitation_loss, chomp_collision_cost, imitation_loss
from immp_core.models.base import ModuleGroup, Planner, check_stage, group_by_prefix
from immp_core.models.layers import (
    MaskedHistoryEncoder,
    constant_velocity,
    encode_interaction,
    interaction_transformer,
    zero_linear,
)
from immp_core.models.limits import non_negative_float, positive_int
from immp_core.models.registry import register


@dataclass
class DippConfig:
    hidden: int = 64
    heads: int = 4
    layers: int = 2
    feedforward: int = 128
    collision_weight: float = 0.1
    prediction_weight: float = 1.0
    # "displacement" (mean L2, the training form of ADE) or "mse"; plan and prediction.
    imitation_loss: str = "displacement"

    width_fields: ClassVar[tuple[str, ...]] = ("hidden", "feedforward")
    depth_fields: ClassVar[tuple[str, ...]] = ("layers",)

    def __post_init__(self) -> None:
        for name in ("hidden", "heads", "layers", "feedforward"):
            positive_int(name, getattr(self, name))
        if self.hidden % self.heads:
            raise ValueError(f"config 'heads' ({self.heads}) must divide 'hidden' ({self.hidden})")
        non_negative_float("collision_weight", self.collision_weight)
        non_negative_float("prediction_weight", self.prediction_weight)
        check_imitation_loss(self.imitation_loss)


def _decoder(hidden: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(hidden, 2 * hidden), nn.ReLU(), zero_linear(2 * hidden, 2 * PRED_STEPS)
    )


# Parameter-name prefix -> module group (IMMP suppl. B: robot, human, interaction, else).
_GROUPS: dict[str, ModuleGroup] = {
    "ego_encoder.": ModuleGroup.EGO,
    "agent_encoder.": ModuleGroup.SURR,
    "interaction.": ModuleGroup.INTER,
    "plan_decoder.": ModuleGroup.ELSE,
    "prediction_decoder.": ModuleGroup.ELSE,
}


@register
class Dipp(Planner):
    architecture = "dipp"
    config_class = DippConfig
    stages = ("planner",)

    def __init__(self, config: DippConfig) -> None:
        super().__init__(config)
        self.ego_encoder = MaskedHistoryEncoder(config.hidden)
        self.agent_encoder = MaskedHistoryEncoder(config.hidden)
        self.interaction = interaction_transformer(
            config.hidden, config.heads, config.feedforward, config.layers
        )
        self.plan_decoder = _decoder(config.hidden)
        self.prediction_decoder = _decoder(config.hidden)

    def plan_and_predict(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        """The ego plan (B, 12, 2) and the neighbours' predicted futures (B, K, 12, 2)."""
        ego = self.ego_encoder(batch.ego_past, batch.ego_past_mask)
        agents = self.agent_encoder(batch.neighbor_past, batch.neighbor_past_mask)
        encoded = encode_interaction(self.interaction, ego, agents, batch.neighbor_mask)
        plan_steps = self.plan_decoder(encoded[:, 0]).unflatten(-1, (PRED_STEPS, 2))
        agent_steps = self.prediction_decoder(encoded[:, 1:]).unflatten(-1, (PRED_STEPS, 2))
        plan = constant_velocity(batch.ego_past, batch.ego_past_mask, PRED_STEPS)
        predictions = constant_velocity(batch.neighbor_past, batch.neighbor_past_mask, PRED_STEPS)
        return plan + plan_steps.cumsum(dim=-2), predictions + agent_steps.cumsum(dim=-2)

    def forward(self, batch: Batch) -> torch.Tensor:
        return self.plan_and_predict(batch)[0]

    def loss(self, batch: Batch, stage: str) -> torch.Tensor:
        check_stage(self, stage)
        plan, predictions = self.plan_and_predict(batch)
        imitation = imitation_loss(self.config.imitation_loss, plan, batch.ego_future)
        collision = chomp_collision_cost(plan, batch.neighbor_future, batch.neighbor_future_mask)
        prediction = imitation_loss(
            self.config.imitation_loss,
            predictions,
            batch.neighbor_future,
            batch.neighbor_future_mask,
        )
        return (
            imitation
            + self.config.collision_weight * collision
            + self.config.prediction_weight * prediction
        )

    def module_group(self, parameter_name: str) -> ModuleGroup:
        return group_by_prefix(_GROUPS, parameter_name)
