"""The training fast paths compute what the slow ones did: same loss, same gradients (1e-5).

The references are kept here, frozen: GameTheoretic's planner step as it was before its
frozen forecaster ran outside autograd (forecast recorded, then detached).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from immp_core.data.batch import Batch, collate
from immp_core.data.domains import load_split
from immp_core.losses import chomp_collision_cost, imitation_loss
from immp_core.models.gametheoretic import GameTheoretic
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
