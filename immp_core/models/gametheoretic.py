"""GameTheoretic backbone (Kedia et al. 2023, as used by IMMP): a forecaster, then a planner.

The forecaster predicts every neighbour's 12 future positions from all agents'
histories (an LSTM per history, masked attention over agents, a displacement head).
The planner encodes the ego history, each neighbour's history and each neighbour's
FORECAST (never its ground-truth future), lets the ego attend to the neighbours, and
decodes 12 displacements. Training runs in two stages: the forecaster first (masked
imitation of the neighbours' futures), then the planner with the forecaster frozen
(imitation of the ego's future + 0.1 x CHOMP against the neighbours' futures); the
forecast is detached, so the planner stage never moves forecaster weights. IMMP's
risky-forecast game is left out, as in the paper (suppl. B). The imitation term is the
mean displacement (L2, the training form of ADE) by default, or the reference's MSE
with `imitation_loss="mse"`: on zara2, MSE-trained planners beat constant velocity on
MSE but not on ADE (README, "Imitation loss").

Both heads predict corrections to constant velocity: positions = constant-velocity
extrapolation + cumulative sum of the predicted displacements, and the heads start at
zero, so theta_0 plans exactly like the constant-velocity baseline and training only
has to learn the deviations from it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch
from torch import nn

from immp_core import PRED_STEPS
from immp_core.data.batch import Batch, collate, neighbor_slots
from immp_core.data.samples import SampleSet
from immp_core.errors import UnknownNameError
from immp_core.losses import check_imitation_loss, chomp_collision_cost, imitation_loss
from immp_core.models.base import ModuleGroup, Planner, check_stage
from immp_core.models.layers import (
    MaskedAttention,
    MaskedHistoryEncoder,
    constant_velocity,
    final_hidden,
    last_present,
    last_velocity,
    zero_linear,
)
from immp_core.models.limits import non_negative_float, positive_int
from immp_core.models.registry import register


@dataclass
class GameTheoreticConfig:
    hidden: int = 64
    collision_weight: float = 0.1
    # "displacement" (mean L2, the training form of ADE) or "mse" (the reference's).
    imitation_loss: str = "displacement"

    width_fields: ClassVar[tuple[str, ...]] = ("hidden",)
    depth_fields: ClassVar[tuple[str, ...]] = ()

    def __post_init__(self) -> None:
        positive_int("hidden", self.hidden)
        non_negative_float("collision_weight", self.collision_weight)
        check_imitation_loss(self.imitation_loss)


class Forecaster(nn.Module):
    """Neighbours' futures (B, K, 12, 2) from the histories of the ego and the neighbours."""

    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.encoder = MaskedHistoryEncoder(hidden)
        self.embed = nn.Sequential(nn.Linear(hidden, hidden), nn.ReLU())
        self.attention = MaskedAttention(hidden)
        self.head = zero_linear(2 * hidden, 2 * PRED_STEPS)

    def forward(self, batch: Batch) -> torch.Tensor:
        # The ego is one of the agents the neighbours react to; it also keeps every
        # query's key set non-empty.
        histories = torch.cat([batch.ego_past.unsqueeze(1), batch.neighbor_past], dim=1)
        masks = torch.cat([batch.ego_past_mask.unsqueeze(1), batch.neighbor_past_mask], dim=1)
        agents = self.embed(self.encoder(histories, masks))
        neighbors = agents[:, 1:]
        context = self.attention(neighbors, agents, masks.any(-1))
        steps = self.head(torch.cat([neighbors, context], dim=-1))
        steps = steps.unflatten(-1, (PRED_STEPS, 2))
        baseline = constant_velocity(batch.neighbor_past, batch.neighbor_past_mask, PRED_STEPS)
        return baseline + steps.cumsum(dim=-2)


class PlanningNetwork(nn.Module):
    """Ego plan (B, 12, 2) from the histories and the neighbours' forecasts."""

    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.ego_encoder = MaskedHistoryEncoder(hidden)
        self.surr_history_encoder = MaskedHistoryEncoder(hidden)
        # Forecasts are complete (every step predicted), so a plain LSTM reads them.
        self.surr_forecast_encoder = nn.LSTM(4, hidden, batch_first=True)
        self.surr_embed = nn.Sequential(nn.Linear(2 * hidden, hidden), nn.ReLU())
        self.robot_state = nn.Sequential(
            nn.Linear(4, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU()
        )
        self.ego_embed = nn.Sequential(nn.Linear(2 * hidden, hidden), nn.ReLU())
        self.attention = MaskedAttention(hidden)
        self.head = zero_linear(2 * hidden, 2 * PRED_STEPS)

    def forward(self, batch: Batch, forecast: torch.Tensor) -> torch.Tensor:
        _, position, velocity = last_velocity(batch.ego_past, batch.ego_past_mask)
        state = self.robot_state(torch.cat([position, velocity], dim=-1))
        ego = self.ego_embed(
            torch.cat([self.ego_encoder(batch.ego_past, batch.ego_past_mask), state], dim=-1)
        )
        history = self.surr_history_encoder(batch.neighbor_past, batch.neighbor_past_mask)
        _, last_point = last_present(batch.neighbor_past, batch.neighbor_past_mask)
        path = torch.cat([last_point.unsqueeze(-2), forecast], dim=-2)
        forecast_features = torch.cat([forecast, torch.diff(path, dim=-2)], dim=-1)
        future = final_hidden(self.surr_forecast_encoder, forecast_features, batch.neighbor_mask)
        neighbors = self.surr_embed(torch.cat([history, future], dim=-1))
        context = self.attention(ego.unsqueeze(1), neighbors, batch.neighbor_mask).squeeze(1)
        steps = self.head(torch.cat([ego, context], dim=-1)).unflatten(-1, (PRED_STEPS, 2))
        baseline = constant_velocity(batch.ego_past, batch.ego_past_mask, PRED_STEPS)
        return baseline + steps.cumsum(dim=-2)


# Parameter-name prefix -> module group (the paper's partition; suppl. B).
_GROUPS: dict[str, ModuleGroup] = {
    "forecaster.encoder.": ModuleGroup.SURR,
    "forecaster.embed.": ModuleGroup.ELSE,
    "forecaster.attention.": ModuleGroup.INTER,
    "forecaster.head.": ModuleGroup.ELSE,
    "planner.ego_encoder.": ModuleGroup.EGO,
    "planner.surr_history_encoder.": ModuleGroup.SURR,
    "planner.surr_forecast_encoder.": ModuleGroup.SURR,
    "planner.surr_embed.": ModuleGroup.ELSE,
    "planner.robot_state.": ModuleGroup.ELSE,
    "planner.ego_embed.": ModuleGroup.ELSE,
    "planner.attention.": ModuleGroup.INTER,
    "planner.head.": ModuleGroup.ELSE,
}


@register
class GameTheoretic(Planner):
    architecture = "gametheoretic"
    config_class = GameTheoreticConfig
    stages = ("forecaster", "planner")

    def __init__(self, config: GameTheoreticConfig) -> None:
        super().__init__(config)
        self.forecaster = Forecaster(config.hidden)
        self.planner = PlanningNetwork(config.hidden)

    def forecast(self, batch: Batch) -> torch.Tensor:
        """(B, K, 12, 2) predicted neighbour futures in the ego frame."""
        return self.forecaster(batch)

    def forward(self, batch: Batch) -> torch.Tensor:
        # The forecaster is frozen while the planner trains and the plan never sees its
        # gradient, so its forward is not recorded: plan and gradients are what a
        # recorded-then-detached forecast gives, and its LSTMs run their inference
        # kernels, about half the time of a recorded forward (README, "Benchmarks").
        # A batch that carries the frozen forecaster's output (`frozen_forecasts`) skips
        # even that.
        forecast = batch.neighbor_forecast
        if forecast is None:
            with torch.no_grad():
                forecast = self.forecast(batch)
        return self.planner(batch, forecast)

    def frozen_forecasts(
        self,
        samples: SampleSet,
        stage: str,
        *,
        batch_size: int,
        max_neighbors: int | None,
        device: torch.device | str,
    ) -> np.ndarray | None:
        """While the planner trains, the forecaster's forecast of every neighbour row.

        A neighbour's forecast reads only its own sample's agents, so it does not depend
        on which batch carries it; the forecaster has no dropout or batch statistics, so
        the model's mode does not change it either.
        """
        check_stage(self, stage)
        if stage != "planner":
            return None
        forecasts = np.zeros((len(samples.neighbor_past), PRED_STEPS, 2), np.float32)
        with torch.no_grad():
            for start in range(0, len(samples), batch_size):
                indices = np.arange(start, min(start + batch_size, len(samples)))
                slots = neighbor_slots(samples, indices, max_neighbors)
                batch = collate(samples, indices, max_neighbors).to(device)
                real = slots >= 0
                forecasts[slots[real]] = self.forecast(batch).cpu().numpy()[real]
        return forecasts

    def loss(self, batch: Batch, stage: str) -> torch.Tensor:
        if stage == "forecaster":
            return imitation_loss(
                self.config.imitation_loss,
                self.forecast(batch),
                batch.neighbor_future,
                batch.neighbor_future_mask,
            )
        if stage == "planner":
            return self.planning_loss(batch, self(batch))
        raise UnknownNameError(f"unknown stage '{stage}' (known: {', '.join(self.stages)})")

    def planning_loss(self, batch: Batch, plan: torch.Tensor) -> torch.Tensor:
        """The planner stage's objective (L_total) of a given plan (B, 12, 2)."""
        imitation = imitation_loss(self.config.imitation_loss, plan, batch.ego_future)
        collision = chomp_collision_cost(plan, batch.neighbor_future, batch.neighbor_future_mask)
        return imitation + self.config.collision_weight * collision

    def stage_prediction(
        self, batch: Batch, stage: str
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if stage == "forecaster":
            return self.forecast(batch), batch.neighbor_future, batch.neighbor_future_mask
        return super().stage_prediction(batch, stage)

    def stage_parameters(self, stage: str) -> list[str]:
        if stage not in self.stages:
            raise UnknownNameError(f"unknown stage '{stage}' (known: {', '.join(self.stages)})")
        return [name for name, _ in self.named_parameters() if name.startswith(f"{stage}.")]

    def module_group(self, parameter_name: str) -> ModuleGroup:
        for prefix, group in _GROUPS.items():
            if parameter_name.startswith(prefix):
                return group
        raise UnknownNameError(f"no module group for parameter '{parameter_name}'")
