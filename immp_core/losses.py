"""Training objectives shared by the backbones: imitation terms and the CHOMP collision cost."""

from __future__ import annotations

import torch

# Distances are floored here before the square root: the gradient of a norm at zero is
# undefined, and a plan sitting on a zero-filled absent point would otherwise turn the
# whole gradient into NaN even though the mask removes that term's value.
_MIN_SQUARED_DISTANCE = 1e-12


def masked_mse(prediction: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean squared error over the coordinates of the points where `mask` is True.

    `prediction` and `target` are (..., 2) points, `mask` (...) booleans. Like
    `torch.nn.functional.mse_loss`, the mean runs over coordinates (x and y each count
    once). Nothing valid gives 0, not NaN.
    """
    weight = mask.to(prediction.dtype).unsqueeze(-1)
    squared = (prediction - target).square() * weight
    count = weight.sum() * prediction.shape[-1]
    return squared.sum() / count.clamp_min(1.0)


def masked_displacement(
    prediction: torch.Tensor, target: torch.Tensor, mask: torch.Tensor
) -> torch.Tensor:
    """Mean Euclidean distance between `prediction` and `target` over the points in `mask`.

    The training form of ADE: a planner trained on it aims at the conditional median of
    the future (what ADE rewards), where MSE aims at the mean and lets a few far-off
    futures pull every plan. Shapes as in `masked_mse`; nothing valid gives 0.
    """
    squared = (prediction - target).square().sum(-1).clamp_min(_MIN_SQUARED_DISTANCE)
    weight = mask.to(prediction.dtype)
    return (squared.sqrt() * weight).sum() / weight.sum().clamp_min(1.0)


# The imitation terms a backbone config may name (`imitation_loss`).
IMITATION_LOSSES = {"displacement": masked_displacement, "mse": masked_mse}


def imitation_loss(
    name: str, prediction: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """The imitation term `name` of `IMITATION_LOSSES`; no mask means every point counts."""
    if mask is None:
        mask = torch.ones(prediction.shape[:-1], dtype=torch.bool, device=prediction.device)
    return IMITATION_LOSSES[name](prediction, target, mask)


def check_imitation_loss(name: str) -> None:
    """Refuse an unknown `imitation_loss` config value, naming the known ones."""
    if name not in IMITATION_LOSSES:
        known = ", ".join(IMITATION_LOSSES)
        raise ValueError(f"imitation_loss must be one of {known}, not {name!r}")


def chomp_collision_cost(
    plan: torch.Tensor,
    neighbor_future: torch.Tensor,
    neighbor_future_mask: torch.Tensor,
    threshold: float = 0.6,
    eps: float = 0.2,
) -> torch.Tensor:
    """The batch mean of `chomp_collision_costs`: plan (B, T, 2), neighbours (B, K, T, 2)."""
    return chomp_collision_costs(plan, neighbor_future, neighbor_future_mask, threshold, eps).mean()


def chomp_collision_costs(
    plan: torch.Tensor,
    neighbor_future: torch.Tensor,
    neighbor_future_mask: torch.Tensor,
    threshold: float = 0.6,
    eps: float = 0.2,
) -> torch.Tensor:
    """CHOMP obstacle cost of each plan against the neighbours' future positions.

    With d the plan-to-neighbour distance at one step and D = d - threshold:
    cost = -D + eps/2 for D < 0; (D - eps)^2 / (2 eps) for 0 <= D < eps; 0 beyond.
    With the defaults (0.6 m, 0.2 m) that is 0.7 - d below 0.6 m, (d - 0.8)^2 / 0.4
    between 0.6 and 0.8 m, and 0 from 0.8 m on: the pieces meet at 0.6 m (value 0.1,
    slope -1) and at 0.8 m (value 0, slope 0), so the cost and its gradient are
    continuous. It is summed over the steps where the neighbour exists and maxed over
    neighbours (the worst one; a plan without neighbours costs 0).

    plan (..., T, 2), neighbor_future (..., K, T, 2), neighbor_future_mask (..., K, T),
    leading axes broadcast against each other -> (...) one cost per plan.
    """
    if neighbor_future.shape[-3] == 0:
        return plan.new_zeros(torch.broadcast_shapes(plan.shape[:-2], neighbor_future.shape[:-3]))
    # Only the worst neighbour's cost is the result (and the only one a max passes
    # gradient to), so find it without building a graph over every neighbour, then
    # compute that neighbour's cost alone with gradient: the same value and gradient,
    # at a small share of the autograd memory and backward work.
    with torch.no_grad():
        worst = per_neighbor_chomp_costs(
            plan.unsqueeze(-3), neighbor_future, neighbor_future_mask, threshold, eps
        ).argmax(dim=-1)
    index = worst[..., None, None]
    future = torch.take_along_dim(neighbor_future, index[..., None], dim=-3).squeeze(-3)
    mask = torch.take_along_dim(neighbor_future_mask, index, dim=-2).squeeze(-2)
    return per_neighbor_chomp_costs(plan, future, mask, threshold, eps)


def per_neighbor_chomp_costs(
    plan: torch.Tensor, future: torch.Tensor, mask: torch.Tensor, threshold: float, eps: float
) -> torch.Tensor:
    """The CHOMP cost of `plan` against `future` (..., T, 2), summed over the masked steps."""
    squared = (plan - future).square().sum(-1)
    distance = squared.clamp_min(_MIN_SQUARED_DISTANCE).sqrt()
    depth = distance - threshold
    cost = torch.where(
        depth < 0,
        eps / 2 - depth,
        torch.where(depth < eps, (depth - eps).square() / (2 * eps), torch.zeros_like(depth)),
    )
    return (cost * mask.to(cost.dtype)).sum(-1)
