"""DTPP-style backbone (Huang et al. 2024, "DTPP: Differentiable Joint Conditional Prediction
and Cost Evaluation for Tree Policy Planning"), written from the paper's description for
ego-centric pedestrian scenes.

Kept from DTPP: LSTM history encoders for the ego and for the other agents, a Transformer
encoder over the [ego, agents] tokens for interaction, a TREE of candidate ego plans, a
prediction of every neighbour's future CONDITIONED on each first-stage branch of the
tree, and a learned cost that scores every leaf from interpretable features weighted by
scene-conditioned weights. Changed: the plan is the leaves' expectation under the cost, not
the cheapest leaf (below).

The tree: the first stage has one branch per manoeuvre (keep, speed up, slow down, turn
left, turn right: a constant acceleration of `lattice_acceleration` m/s^2 along or across
the ego's heading) over steps 1..`branch_steps`; each branch has one child per manoeuvre
over the remaining steps, continuing the branch's final velocity, so 5 x 5 = 25 leaves
share their parents' first steps. A branch decoder and a child decoder (conditioned on
its parent) refine every anchor with learned per-step corrections. Every candidate is a
residual over constant velocity (plan = constant-velocity extrapolation + residual).

The cost of a leaf is sum_f w_f(scene) * feature_f, with features: mean distance from
constant velocity, progress along the heading at the horizon, signed lateral offset at
the horizon (left of the heading positive), mean acceleration, mean jerk, and mean
proximity to the neighbours' futures predicted under the leaf's branch (exp(-d^2 / 2
sigma^2), sigma = 0.6 m, the closest neighbour per step); plus one learned latent
feature of the leaf's residual and the ego's token, which can tell apart leaves the six
hand-made features rate alike. The weights are learned offsets, conditioned on the ego's
interaction token, from a learned base that starts at (1, 0, 0, 0, 0, 0): an untrained
cost ranks leaves by their distance from constant velocity alone, and every head (the
latent feature's too) starts at zero.

The plan is the leaves' expectation under softmax(-cost), the scorer's distribution over
which leaf the ego will follow; the cheapest leaf (`Tree.cheapest`) is DTPP's own choice.
A choice of one leaf is a bet on one mode: with pedestrians' uncertain futures the
cheapest leaf of a trained tree planned no better than constant velocity (README,
"DTPP's cost and plan"), while the expectation is the estimate of least squared error
given the scorer's beliefs. At theta_0 the lattice is symmetric (each manoeuvre has its
mirror, with the same deviation), so the expectation is constant velocity up to rounding.

Loss (`planner`, the only stage; prediction and plan train jointly like DIPP):
  imitation of the leaf closest to the ego's future (by ADE, chosen without gradient):
      trains the tree decoders winner-take-all, so the leaves spread over the modes;
  + imitation of the plan, the expectation that is executed: it trains the leaves and the
      cost together;
  + `cost_weight` x DTPP's maximum-entropy cost learning: the cross-entropy of
      softmax(-cost) against the closest leaf as the expert, so the scorer's distribution
      is the probability that each leaf is the closest;
  + `prediction_weight` x masked imitation of the neighbours' futures predicted under
      the closest leaf's branch (the branch the ego actually took);
  + `collision_weight` x the CHOMP cost (threshold 0.6 m, as the other backbones) of the
      leaves against the neighbours' true futures, averaged under softmax(-cost): it
      pushes both the colliding leaves away and the scorer off them.
Left out, for robot scenes without maps: the route and map encoders, the query-centric
re-encoding per tree node, and the sampling of lattice trees from a reference path.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import nn

from immp_core import PRED_STEPS, STEP_SECONDS
from immp_core.data.batch import Batch
from immp_core.losses import check_imitation_loss, chomp_collision_costs, imitation_loss
from immp_core.models.base import ModuleGroup, Planner, check_stage, group_by_prefix
from immp_core.models.layers import (
    MaskedHistoryEncoder,
    constant_velocity,
    encode_interaction,
    interaction_transformer,
    mlp_of_concat,
    zero_linear,
)
from immp_core.models.limits import non_negative_float, positive_int
from immp_core.models.registry import register

# Unit accelerations in the ego frame (+x along the heading): keep, speed up, slow down,
# left, right. "Keep" first: leaf 0 (keep, keep) is constant velocity plus corrections.
MANOEUVRES = ((0.0, 0.0), (1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0))
COST_FEATURES = ("deviation", "progress", "lateral", "acceleration", "jerk", "proximity")
PROXIMITY_SIGMA = 0.6  # metres, the collision threshold of the metrics and of CHOMP
# Norms are floored before the square root (as in `losses`): a zero residual has no
# gradient direction, and the untrained keep-keep leaf is exactly that.
_MIN_SQUARED_NORM = 1e-12


@dataclass
class DtppConfig:
    hidden: int = 64
    heads: int = 4
    layers: int = 2
    feedforward: int = 128
    branch_steps: int = 6  # the first stage covers steps 1..branch_steps, children the rest
    lattice_acceleration: float = 0.5  # m/s^2 of every anchor manoeuvre
    collision_weight: float = 0.1
    prediction_weight: float = 1.0
    cost_weight: float = 1.0
    # "displacement" (mean L2, the training form of ADE) or "mse"; plan and prediction.
    imitation_loss: str = "displacement"

    width_fields: ClassVar[tuple[str, ...]] = ("hidden", "feedforward")
    depth_fields: ClassVar[tuple[str, ...]] = ("layers",)

    def __post_init__(self) -> None:
        for name in ("hidden", "heads", "layers", "feedforward", "branch_steps"):
            positive_int(name, getattr(self, name))
        if self.hidden % self.heads:
            raise ValueError(f"config 'heads' ({self.heads}) must divide 'hidden' ({self.hidden})")
        if self.branch_steps >= PRED_STEPS:
            raise ValueError(
                f"config 'branch_steps' must be below {PRED_STEPS}, got {self.branch_steps}"
            )
        non_negative_float("lattice_acceleration", self.lattice_acceleration)
        if self.lattice_acceleration == 0:
            # Every anchor would be constant velocity: the tree would have one plan 25 times.
            raise ValueError("config 'lattice_acceleration' must be above 0")
        for name in ("collision_weight", "prediction_weight", "cost_weight"):
            non_negative_float(name, getattr(self, name))
        check_imitation_loss(self.imitation_loss)


def _norm(vectors: torch.Tensor) -> torch.Tensor:
    return vectors.square().sum(-1).clamp_min(_MIN_SQUARED_NORM).sqrt()


def _mlp(inputs: int, hidden: int, outputs: int) -> nn.Sequential:
    """Linear + ReLU, then a zero-initialised head: the module's first output is zero."""
    return nn.Sequential(nn.Linear(inputs, hidden), nn.ReLU(), zero_linear(hidden, outputs))


class TreeDecoder(nn.Module):
    """Residuals over constant velocity of every leaf (B, M, M, 12, 2) and of every branch."""

    manoeuvres: torch.Tensor

    def __init__(self, config: DtppConfig) -> None:
        super().__init__()
        hidden, self.branch_steps = config.hidden, config.branch_steps
        child_steps = PRED_STEPS - config.branch_steps
        # Not learned and not saved: the lattice follows from the config.
        self.register_buffer(
            "manoeuvres",
            torch.tensor(MANOEUVRES) * config.lattice_acceleration,
            persistent=False,
        )
        self.branch_layer = nn.Sequential(nn.Linear(hidden + 2, 2 * hidden), nn.ReLU())
        self.branch_head = zero_linear(2 * hidden, 2 * config.branch_steps)
        self.child_layer = nn.Sequential(nn.Linear(2 * hidden + 2, 2 * hidden), nn.ReLU())
        self.child_head = zero_linear(2 * hidden, 2 * child_steps)

    def forward(self, ego: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, H) ego token -> leaf residuals (B, M, M, 12, 2), branch residuals (B, M, S, 2)."""
        manoeuvres = self.manoeuvres.to(ego.dtype)
        count = len(manoeuvres)
        branch_anchor = _accelerated(manoeuvres, self.branch_steps)  # (M, S, 2)
        # Each layer reads [shared token, manoeuvre]: the token's product is taken once.
        branch_features = mlp_of_concat(self.branch_layer, ego.unsqueeze(1), manoeuvres)
        corrections = self.branch_head(branch_features).unflatten(-1, (self.branch_steps, 2))
        branches = branch_anchor + corrections.cumsum(dim=-2)  # (B, M, S, 2)

        child_steps = PRED_STEPS - self.branch_steps
        child_features = mlp_of_concat(self.child_layer, branch_features.unsqueeze(2), manoeuvres)
        child_corrections = self.child_head(child_features).unflatten(
            -1, (child_steps, 2)
        )  # (B, M, M, C, 2)
        # A child continues its branch's last position at the branch's last velocity.
        padded = torch.cat([torch.zeros_like(branches[..., :1, :]), branches], dim=-2)
        end, velocity = padded[..., -1, :], padded[..., -1, :] - padded[..., -2, :]
        ahead = torch.arange(1, child_steps + 1, device=ego.device, dtype=ego.dtype)
        coasting = end.unsqueeze(-2) + ahead[:, None] * velocity.unsqueeze(-2)  # (B, M, C, 2)
        children = (
            coasting.unsqueeze(2)
            + _accelerated(manoeuvres, child_steps)
            + child_corrections.cumsum(dim=-2)
        )
        leaves = torch.cat([branches.unsqueeze(2).expand(-1, -1, count, -1, -1), children], -2)
        return leaves, branches


def _accelerated(accelerations: torch.Tensor, steps: int) -> torch.Tensor:
    """(M, 2) constant accelerations (m/s^2) -> (M, steps, 2) displacements from rest."""
    times = torch.arange(1, steps + 1, device=accelerations.device, dtype=accelerations.dtype)
    return 0.5 * accelerations.unsqueeze(-2) * (times * STEP_SECONDS).square()[:, None]


class ConditionalPredictor(nn.Module):
    """Neighbours' futures (B, M, K, 12, 2) under each first-stage branch of the ego's tree."""

    def __init__(self, config: DtppConfig) -> None:
        super().__init__()
        self.decoder = _mlp(
            config.hidden + 2 * config.branch_steps, 2 * config.hidden, 2 * PRED_STEPS
        )

    def forward(
        self, agents: torch.Tensor, branch_plans: torch.Tensor, baseline: torch.Tensor
    ) -> torch.Tensor:
        """agents (B, K, H), branch plans (B, M, S, 2), constant velocity (B, K, 12, 2)."""
        # [agent token, branch plan] per (branch, agent); each part's product is taken once.
        plans = branch_plans.flatten(-2).unsqueeze(2)  # (B, M, 1, 2S)
        steps = mlp_of_concat(self.decoder, agents.unsqueeze(1), plans)
        steps = steps.unflatten(-1, (PRED_STEPS, 2))
        return baseline.unsqueeze(1) + steps.cumsum(dim=-2)


class LearnedCost(nn.Module):
    """Cost (B, L) of every leaf: features weighted by scene-conditioned learned weights,
    plus a learned latent feature of the leaf's residual and the scene."""

    def __init__(self, hidden: int) -> None:
        super().__init__()
        prior = torch.zeros(len(COST_FEATURES))
        prior[COST_FEATURES.index("deviation")] = 1.0
        self.base = nn.Parameter(prior)
        self.head = _mlp(hidden, hidden, len(COST_FEATURES))
        self.latent = _mlp(hidden + 2 * PRED_STEPS, hidden, 1)

    def weights(self, ego: torch.Tensor) -> torch.Tensor:
        """(B, H) ego token -> (B, F) feature weights."""
        return self.base + self.head(ego)

    def forward(
        self, ego: torch.Tensor, features: torch.Tensor, residuals: torch.Tensor
    ) -> torch.Tensor:
        """ego (B, H), features (B, L, F), residuals (B, L, 12, 2) -> cost (B, L)."""
        weighted = (features * self.weights(ego).unsqueeze(1)).sum(-1)
        latent = mlp_of_concat(self.latent, ego.unsqueeze(1), residuals.flatten(-2))
        return weighted + latent.squeeze(-1)


def cost_features(
    residuals: torch.Tensor,
    plans: torch.Tensor,
    predictions: torch.Tensor,
    neighbor_mask: torch.Tensor,
) -> torch.Tensor:
    """Features (B, L, F) of `COST_FEATURES` for every leaf.

    residuals, plans (B, M, M, 12, 2) leaves; predictions (B, M, K, 12, 2) under each
    branch; neighbor_mask (B, K). Acceleration and jerk are those of the residual, the
    constant-velocity part having none, so the keep-keep anchor scores zero on both.
    """
    rest = torch.zeros_like(residuals[..., :3, :])
    path = torch.cat([rest, residuals], dim=-2)
    acceleration = torch.diff(path, n=2, dim=-2)[..., 1:, :] / STEP_SECONDS**2
    jerk = torch.diff(path, n=3, dim=-2) / STEP_SECONDS**3
    nearest = _nearest_proximity(plans, predictions, neighbor_mask)
    features = torch.stack(
        [
            _norm(residuals).mean(-1),
            plans[..., -1, 0],
            plans[..., -1, 1],
            _norm(acceleration).mean(-1),
            _norm(jerk).mean(-1),
            nearest.mean(-1),
        ],
        dim=-1,
    )
    return features.flatten(1, 2)


def _nearest_proximity(
    plans: torch.Tensor, predictions: torch.Tensor, neighbor_mask: torch.Tensor
) -> torch.Tensor:
    """(B, M, M, 12) exp(-d^2 / 2 sigma^2) of every leaf step to its closest real neighbour.

    Leaf (p, c) meets the neighbours as predicted under its branch p. The closest one is
    found without gradient over all K, then its proximity alone is computed with
    gradient: the value and gradient of a max over every neighbour's proximity (which
    passes gradient to the closest alone), without a graph over (B, M, M, K, 12, 2).
    No real neighbour gives 0.
    """
    with torch.no_grad():
        squared = (plans.unsqueeze(3) - predictions.unsqueeze(2)).square().sum(-1)
        real = neighbor_mask[:, None, None, :, None]
        closest = torch.where(real, squared, torch.inf).argmin(dim=3, keepdim=True)
    chosen = torch.take_along_dim(predictions.unsqueeze(2), closest.unsqueeze(-1), dim=3)
    closeness = torch.exp(-(plans - chosen.squeeze(3)).square().sum(-1) / (2 * PROXIMITY_SIGMA**2))
    any_real = neighbor_mask.any(dim=1)[:, None, None, None]
    return torch.where(any_real, closeness, 0.0)


@dataclass
class Tree:
    """One forward pass: every leaf, its cost, and the neighbours' conditional futures."""

    leaves: torch.Tensor  # (B, L, 12, 2) candidate plans, L = M x M, branch-major
    cost: torch.Tensor  # (B, L)
    predictions: torch.Tensor  # (B, M, K, 12, 2) neighbours' futures under each branch

    @property
    def beliefs(self) -> torch.Tensor:
        """(B, L) softmax(-cost): the scorer's probability that each leaf is followed."""
        return torch.softmax(-self.cost, dim=-1)

    @property
    def plan(self) -> torch.Tensor:
        """(B, 12, 2) the leaves' expectation under the scorer's beliefs."""
        return (self.beliefs[..., None, None] * self.leaves).sum(1)

    @property
    def cheapest(self) -> torch.Tensor:
        """(B, 12, 2) the cheapest leaf, DTPP's own choice of one plan."""
        best = self.cost.argmin(dim=-1)
        # shape[0], not len(): a traced export must not fix the batch size.
        return self.leaves[torch.arange(best.shape[0], device=best.device), best]


# Parameter-name prefix -> module group (IMMP suppl. B: robot, human, interaction, else).
_GROUPS: dict[str, ModuleGroup] = {
    "ego_encoder.": ModuleGroup.EGO,
    "agent_encoder.": ModuleGroup.SURR,
    "interaction.": ModuleGroup.INTER,
    "tree.": ModuleGroup.ELSE,
    "predictor.": ModuleGroup.ELSE,
    "cost.": ModuleGroup.ELSE,
}


@register
class Dtpp(Planner):
    architecture = "dtpp"
    config_class = DtppConfig
    stages = ("planner",)
    checkpoint_interval = 1  # the paper's DTPP pool keeps every epoch
    merge_lr = 1e-2

    def __init__(self, config: DtppConfig) -> None:
        super().__init__(config)
        self.ego_encoder = MaskedHistoryEncoder(config.hidden)
        self.agent_encoder = MaskedHistoryEncoder(config.hidden)
        self.interaction = interaction_transformer(
            config.hidden, config.heads, config.feedforward, config.layers
        )
        self.tree = TreeDecoder(config)
        self.predictor = ConditionalPredictor(config)
        self.cost = LearnedCost(config.hidden)

    def grow(self, batch: Batch) -> Tree:
        """Encode the scene, grow the tree, predict the neighbours under it, score the leaves."""
        ego = self.ego_encoder(batch.ego_past, batch.ego_past_mask)
        agents = self.agent_encoder(batch.neighbor_past, batch.neighbor_past_mask)
        encoded = encode_interaction(self.interaction, ego, agents, batch.neighbor_mask)
        scene = encoded[:, 0]
        residuals, branch_residuals = self.tree(scene)
        baseline = constant_velocity(batch.ego_past, batch.ego_past_mask, PRED_STEPS)
        plans = baseline[:, None, None] + residuals
        branch_plans = baseline[:, None, : self.config.branch_steps] + branch_residuals
        neighbor_baseline = constant_velocity(
            batch.neighbor_past, batch.neighbor_past_mask, PRED_STEPS
        )
        predictions = self.predictor(encoded[:, 1:], branch_plans, neighbor_baseline)
        features = cost_features(residuals, plans, predictions, batch.neighbor_mask)
        cost = self.cost(scene, features, residuals.flatten(1, 2))
        return Tree(plans.flatten(1, 2), cost, predictions)

    def forward(self, batch: Batch) -> torch.Tensor:
        return self.grow(batch).plan

    def loss(self, batch: Batch, stage: str) -> torch.Tensor:
        check_stage(self, stage)
        tree = self.grow(batch)
        rows = torch.arange(len(batch), device=tree.leaves.device)
        # Only the expert's index is needed, so its errors build no autograd graph.
        errors = _norm(tree.leaves.detach() - batch.ego_future.unsqueeze(1)).mean(-1)  # (B, L)
        closest = errors.argmin(dim=-1)  # (B,) the expert leaf
        imitation = imitation_loss(
            self.config.imitation_loss, tree.leaves[rows, closest], batch.ego_future
        ) + imitation_loss(self.config.imitation_loss, tree.plan, batch.ego_future)
        # DTPP's maximum-entropy cost learning, the closest leaf as the expert.
        expert = nn.functional.cross_entropy(-tree.cost, closest)
        branch = closest // len(MANOEUVRES)
        prediction = imitation_loss(
            self.config.imitation_loss,
            tree.predictions[rows, branch],
            batch.neighbor_future,
            batch.neighbor_future_mask,
        )
        collisions = chomp_collision_costs(
            tree.leaves, batch.neighbor_future.unsqueeze(1), batch.neighbor_future_mask.unsqueeze(1)
        )  # (B, L)
        collision = (tree.beliefs * collisions).sum(-1).mean()
        return (
            imitation
            + self.config.cost_weight * expert
            + self.config.prediction_weight * prediction
            + self.config.collision_weight * collision
        )

    def module_group(self, parameter_name: str) -> ModuleGroup:
        return group_by_prefix(_GROUPS, parameter_name)
