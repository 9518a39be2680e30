"""The training fast paths compute what the slow ones did: same loss, same gradients (1e-5).

The references are kept here, frozen: GameTheoretic's planner step as it was before its
frozen forecaster ran outside autograd (forecast recorded, then detached); the CHOMP cost
and DTPP's proximity feature as they were before their maxima over the neighbours were
found without gradient (a graph over every neighbour).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from immp_core.data.batch import Batch, collate
from immp_core.data.domains import load_split
from immp_core.losses import chomp_collision_cost, chomp_collision_costs, imitation_loss
from immp_core.models.dtpp import COST_FEATURES, PROXIMITY_SIGMA, cost_features
from immp_core.models.gametheoretic import GameTheoretic
from immp_core.models.layers import mlp_of_concat
from immp_core.models.registry import build


@pytest.fixture(scope="module")
def batch() -> Batch:
    """32 real ETH-UCY training windows, neighbourhoods of every size up to the cap."""
    samples = load_split("ethucy-wo-zara2", "train")
    return collate(samples, np.random.default_rng(0).choice(len(samples), 32, replace=False))


def recorded_forecast_planner_loss(model: GameTheoretic, batch: Batch) -> torch.Tensor:
    """The planner stage's L_total as computed before the change: forecast recorded, detached."""
    plan = model.planner(batch, model.forecast(batch).detach())
    imitation = imitation_loss(model.config.imitation_loss, plan, batch.ego_future)
    collision = chomp_collision_cost(plan, batch.neighbor_future, batch.neighbor_future_mask)
    return imitation + model.config.collision_weight * collision


def loss_and_gradients(
    model: torch.nn.Module, loss: torch.Tensor
) -> tuple[torch.Tensor, dict[str, torch.Tensor | None]]:
    loss.backward()
    grads = {n: None if p.grad is None else p.grad.clone() for n, p in model.named_parameters()}
    model.zero_grad(set_to_none=True)
    return loss.detach(), grads


@pytest.mark.parametrize("imitation", ["displacement", "mse"])
def test_planner_step_equals_the_recorded_forecast_step(batch: Batch, imitation: str) -> None:
    torch.manual_seed(0)
    model = build("gametheoretic", {"imitation_loss": imitation})
    assert isinstance(model, GameTheoretic)
    with torch.no_grad():
        # Trained-looking weights: the zero-initialised heads would hide a wrong forecast.
        for parameter in model.parameters():
            parameter.add_(torch.randn_like(parameter) * 0.1)
    # Every parameter requires grad, as in learned merging: the forecaster gets none either way.
    fast_loss, fast = loss_and_gradients(model, model.loss(batch, "planner"))
    slow_loss, slow = loss_and_gradients(model, recorded_forecast_planner_loss(model, batch))
    torch.testing.assert_close(fast_loss, slow_loss, rtol=1e-5, atol=1e-5)
    assert {n for n, g in fast.items() if g is None} == {n for n, g in slow.items() if g is None}
    assert all(n.startswith("forecaster.") for n, g in fast.items() if g is None)
    for name, grad in fast.items():
        if grad is not None:
            torch.testing.assert_close(grad, slow[name], rtol=1e-5, atol=1e-5, msg=name)


def dense_chomp_costs(
    plan: torch.Tensor, future: torch.Tensor, mask: torch.Tensor, threshold: float = 0.6
) -> torch.Tensor:
    """`chomp_collision_costs` as it was: every neighbour's cost in the graph, then the max."""
    eps = 0.2
    distance = (plan.unsqueeze(-3) - future).square().sum(-1).clamp_min(1e-12).sqrt()
    depth = distance - threshold
    cost = torch.where(
        depth < 0,
        eps / 2 - depth,
        torch.where(depth < eps, (depth - eps).square() / (2 * eps), torch.zeros_like(depth)),
    )
    return (cost * mask.to(cost.dtype)).sum(-1).amax(dim=-1)


def dense_nearest_proximity(
    plans: torch.Tensor, predictions: torch.Tensor, neighbor_mask: torch.Tensor
) -> torch.Tensor:
    """DTPP's proximity feature as it was: every neighbour's closeness in the graph, then max."""
    gaps = plans.unsqueeze(3) - predictions.unsqueeze(2)
    closeness = torch.exp(-gaps.square().sum(-1) / (2 * PROXIMITY_SIGMA**2))
    real = neighbor_mask[:, None, None, :, None]
    return torch.where(real, closeness, 0.0).amax(dim=3).mean(-1).flatten(1, 2)


def value_and_gradients(
    value: torch.Tensor, inputs: tuple[torch.Tensor, ...], weights: torch.Tensor
) -> tuple[torch.Tensor, ...]:
    """The value and the gradients of (value * weights).sum() with respect to `inputs`."""
    return (value.detach(), *torch.autograd.grad((value * weights).sum(), inputs))


def crowded_leaves(batch: Batch, leaves: int) -> torch.Tensor:
    """(B, L, 12, 2) plans walking close by the batch's first neighbour: many collide."""
    generator = torch.Generator().manual_seed(0)
    near = batch.neighbor_future[:, :1].expand(-1, leaves, -1, -1)
    return (near + 0.4 * torch.randn(near.shape, generator=generator)).requires_grad_(True)


def test_chomp_cost_equals_the_dense_max_over_neighbours(batch: Batch) -> None:
    plans = crowded_leaves(batch, 6)
    future = batch.neighbor_future.unsqueeze(1).clone().requires_grad_(True)
    mask = batch.neighbor_future_mask.unsqueeze(1)
    weights = torch.rand(len(batch), 6, generator=torch.Generator().manual_seed(1))
    fast = value_and_gradients(chomp_collision_costs(plans, future, mask), (plans, future), weights)
    dense = value_and_gradients(dense_chomp_costs(plans, future, mask), (plans, future), weights)
    per_neighbor_max = dense_chomp_costs(plans, future, mask)
    # The data exercise the choice: many plans collide, and with more than one neighbour.
    assert float((per_neighbor_max > 0).float().mean()) > 0.5
    for got, want in zip(fast, dense, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    assert float(fast[2].abs().sum()) > 0  # the neighbours' futures get their gradient too


def test_chomp_cost_of_one_plan_per_sample_equals_the_dense_max(batch: Batch) -> None:
    plan = crowded_leaves(batch, 1)[:, 0].detach().requires_grad_(True)
    weights = torch.ones(len(batch))
    futures = (batch.neighbor_future, batch.neighbor_future_mask)
    fast = value_and_gradients(chomp_collision_costs(plan, *futures), (plan,), weights)
    dense = value_and_gradients(dense_chomp_costs(plan, *futures), (plan,), weights)
    for got, want in zip(fast, dense, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)


def test_dtpp_proximity_equals_the_dense_max_over_neighbours(batch: Batch) -> None:
    """Leaves near the neighbours, padded neighbours' predictions right on the leaves (so a
    mask ignored shows), and one sample without any real neighbour (proximity 0)."""
    branches, generator = 5, torch.Generator().manual_seed(2)
    neighbor_mask = batch.neighbor_mask.clone()
    neighbor_mask[0] = False
    plans = crowded_leaves(batch, branches * branches).unflatten(1, (branches, branches))
    residuals = torch.randn(plans.shape, generator=generator)
    near = batch.neighbor_future.unsqueeze(1).expand(-1, branches, -1, -1, -1)
    predictions = near + 0.3 * torch.randn(near.shape, generator=generator)
    padded = ~neighbor_mask[:, None, :, None, None]
    predictions = torch.where(padded, plans.detach()[:, :, :1], predictions).requires_grad_(True)
    column = COST_FEATURES.index("proximity")
    weights = torch.rand(len(batch), branches * branches, generator=generator)
    inputs = (plans, predictions)
    fast = value_and_gradients(
        cost_features(residuals, plans, predictions, neighbor_mask)[..., column], inputs, weights
    )
    dense = value_and_gradients(
        dense_nearest_proximity(plans, predictions, neighbor_mask), inputs, weights
    )
    assert float(fast[0][0].abs().max()) == 0.0  # no real neighbour: nothing is near
    assert float(fast[0].mean()) > 0.05  # the leaves pass close to their neighbours
    for got, want in zip(fast, dense, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)


def test_mlp_of_concat_equals_the_mlp_of_the_broadcast_concatenation() -> None:
    """DTPP's layers that read [shared token, candidate]: the token's product taken once."""
    torch.manual_seed(3)
    mlp = torch.nn.Sequential(torch.nn.Linear(7, 9), torch.nn.ReLU(), torch.nn.Linear(9, 4))
    shared = torch.randn(6, 1, 5, requires_grad=True)  # one token per scene
    candidates = torch.randn(3, 2, requires_grad=True)  # the same candidates in every scene
    concatenation = torch.cat([shared.expand(-1, 3, -1), candidates.expand(6, -1, -1)], dim=-1)
    weights = torch.randn(6, 3, 4)
    inputs = (shared, candidates, *mlp.parameters())
    fast = value_and_gradients(mlp_of_concat(mlp, shared, candidates), inputs, weights)
    dense = value_and_gradients(mlp(concatenation), inputs, weights)
    for got, want in zip(fast, dense, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
