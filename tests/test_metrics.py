"""Metrics, losses and the constant-velocity baseline on trajectories computed by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from immp_core.baselines.constant_velocity import constant_velocity_plan
from immp_core.data.batch import Batch
from immp_core.data.samples import build_samples
from immp_core.data.tracks import GridTracks
from immp_core.errors import ImmpError
from immp_core.evaluate import evaluate
from immp_core.losses import chomp_collision_cost, imitation_loss, masked_displacement, masked_mse
from immp_core.metrics import MetricAccumulator, plan_metrics


def make_batch(
    ego_future: torch.Tensor, neighbor_future: torch.Tensor, neighbor_future_mask: torch.Tensor
) -> Batch:
    size, width = neighbor_future.shape[:2]
    return Batch(
        ego_past=torch.zeros(size, 8, 2),
        ego_past_mask=torch.ones(size, 8, dtype=torch.bool),
        ego_future=ego_future,
        neighbor_past=torch.zeros(size, width, 8, 2),
        neighbor_past_mask=neighbor_future_mask.any(-1, keepdim=True).expand(size, width, 8),
        neighbor_future=neighbor_future,
        neighbor_future_mask=neighbor_future_mask,
    )


def straight_plan() -> torch.Tensor:
    """Three identical plans along +x at 1 m per step: (1, 0), (2, 0), ..., (12, 0)."""
    line = torch.stack([torch.arange(1.0, 13.0), torch.zeros(12)], dim=-1)
    return line.expand(3, 12, 2).clone()


def hand_scene() -> tuple[torch.Tensor, Batch]:
    plan = straight_plan()
    truth = plan.clone()
    truth[0, :, 1] = 0.3  # sample 0: 0.3 m off at every step
    truth[1, -1, 1] = 0.6  # sample 1: exact except 0.6 m off at the end
    truth[2, :, 1] = -0.9  # sample 2: 0.9 m off at every step
    neighbors = torch.zeros(3, 2, 12, 2)
    mask = torch.zeros(3, 2, 12, dtype=torch.bool)
    # Sample 0: one neighbour present at steps 0-3; 0.5 m from the plan at steps 0 and 1
    # (collisions), 1.0 m at steps 2 and 3. Its absent steps sit exactly on the plan.
    neighbors[0, 0] = plan[0]
    neighbors[0, 0, :2, 1] = 0.5
    neighbors[0, 0, 2:4, 1] = 1.0
    mask[0, 0, :4] = True
    # Sample 1: no neighbour at all (left out of the CR denominator).
    # Sample 2: two neighbours, 24 valid pairs; 0.59 m away at 3 steps, 2 m elsewhere.
    neighbors[2] = plan[2] + torch.tensor([0.0, 2.0])
    neighbors[2, 1, 5:8, 1] = 0.59
    mask[2] = True
    return plan, make_batch(truth, neighbors, mask)


def test_plan_metrics_match_hand_computed_values():
    plan, batch = hand_scene()
    accumulator = MetricAccumulator()
    accumulator.update(plan, batch)
    result = accumulator.result()
    # ADE: (0.3 + 0.6 / 12 + 0.9) / 3; FDE: (0.3 + 0.6 + 0.9) / 3; MR: 2 of 3 beyond 0.5 m.
    assert result["ade"] == pytest.approx((0.3 + 0.05 + 0.9) / 3, abs=1e-6)
    assert result["fde"] == pytest.approx(0.6, abs=1e-6)
    assert result["mr"] == pytest.approx(2 / 3)
    # CR: sample 0 has 2 of 4 pairs colliding, sample 2 has 3 of 24; sample 1 has no pair.
    assert result["cr"] == pytest.approx((2 / 4 + 3 / 24) / 2)
    assert result["jerk"] == pytest.approx(0.0, abs=1e-4)


def test_plan_metrics_sums_and_counts():
    plan, batch = hand_scene()
    sums = plan_metrics(plan, batch)
    assert sums["samples"] == 3
    assert sums["cr_samples"] == 2
    assert sums["miss_sum"] == 2
    assert sums["cr_sum"] == pytest.approx(0.5 + 0.125)


def test_accumulator_does_not_depend_on_batching():
    plan, batch = hand_scene()
    whole = MetricAccumulator()
    whole.update(plan, batch)
    split = MetricAccumulator()
    for rows in (slice(0, 1), slice(1, 3)):
        part = Batch(**{k: v[rows] for k, v in vars(batch).items() if v is not None})
        split.update(plan[rows], part)
    assert split.result() == pytest.approx(whole.result())


def test_jerk_of_a_cubic_plan():
    # x = 0.01 t^3 has third difference 0.06 m at every step: jerk = 0.06 / 0.4^3 m/s^3.
    steps = torch.arange(12.0)
    plan = torch.stack([0.01 * steps**3, torch.zeros(12)], dim=-1).unsqueeze(0)
    nobody = torch.zeros(1, 1, 12, dtype=torch.bool)
    batch = make_batch(plan.clone(), torch.zeros(1, 1, 12, 2), nobody)
    accumulator = MetricAccumulator()
    accumulator.update(plan, batch)
    result = accumulator.result()
    assert result["jerk"] == pytest.approx(0.06 / 0.064, rel=1e-4)
    assert result["cr"] == 0.0  # no valid pair anywhere


def test_empty_accumulator_raises_a_domain_error():
    with pytest.raises(ImmpError) as info:
        MetricAccumulator().result()
    assert info.value.code == "empty_split"


def test_chomp_cost_by_hand():
    plan = torch.zeros(2, 3, 2)
    neighbors = torch.zeros(2, 2, 3, 2)
    mask = torch.zeros(2, 2, 3, dtype=torch.bool)
    # Sample 0, neighbour 0 at 0.5, 0.7, 1.0 m: costs 0.7 - 0.5, (0.7 - 0.8)^2 / 0.4, 0.
    neighbors[0, 0, :, 0] = torch.tensor([0.5, 0.7, 1.0])
    mask[0, 0] = True
    # Neighbour 1 at 0.9 m, 0.3 m (absent), 0.65 m: costs 0, -, (0.65 - 0.8)^2 / 0.4.
    neighbors[0, 1, :, 1] = torch.tensor([0.9, 0.3, 0.65])
    mask[0, 1] = torch.tensor([True, False, True])
    # Sample 1 has no neighbour: cost 0.
    cost = chomp_collision_cost(plan, neighbors, mask)
    worst = max(0.2 + 0.01 / 0.4, 0.0225 / 0.4)
    assert float(cost) == pytest.approx(worst / 2, rel=1e-5)


def test_chomp_cost_is_continuous_and_finite_on_masked_points():
    plan = torch.zeros(1, 1, 2, requires_grad=True)
    mask = torch.ones(1, 1, 1, dtype=torch.bool)

    def at(distance: float) -> float:
        neighbor = torch.tensor([[[[distance, 0.0]]]])
        return chomp_collision_cost(plan, neighbor, mask).item()

    for knot, value in ((0.6, 0.1), (0.8, 0.0)):
        assert at(knot - 1e-4) == pytest.approx(value, abs=2e-4)
        assert at(knot + 1e-4) == pytest.approx(value, abs=2e-4)
    # A padded neighbour exactly on the plan (distance 0) must not poison the gradient.
    on_plan = torch.zeros(1, 2, 1, 2)
    on_plan[0, 0, 0, 0] = 0.3
    mask_two = torch.tensor([[[True], [False]]])
    chomp_collision_cost(plan, on_plan, mask_two).backward()
    assert plan.grad is not None
    assert torch.isfinite(plan.grad).all()
    assert plan.grad[0, 0, 0] == pytest.approx(1.0)  # d(0.7 - |0.3 - x|)/dx at x = 0


def test_masked_mse_by_hand():
    prediction = torch.tensor([[0.0, 0.0], [1.0, 1.0]])
    target = torch.tensor([[0.0, 0.0], [0.0, 3.0]])
    both = torch.tensor([True, True])
    assert float(masked_mse(prediction, target, both)) == pytest.approx((1 + 4) / 4)
    assert float(masked_mse(prediction, target, torch.tensor([True, False]))) == 0.0
    assert float(masked_mse(prediction, target, torch.tensor([False, False]))) == 0.0


def test_masked_displacement_by_hand():
    prediction = torch.tensor([[0.0, 0.0], [3.0, 4.0], [9.0, 9.0]])
    target = torch.zeros(3, 2)
    assert float(masked_displacement(prediction, target, torch.tensor([True, True, False]))) == (
        pytest.approx((0 + 5) / 2)
    )
    assert float(masked_displacement(prediction, target, torch.zeros(3, dtype=torch.bool))) == 0.0
    # No mask: every point counts; equal to ADE on a plan.
    assert float(imitation_loss("displacement", prediction, target)) == pytest.approx(
        (0 + 5 + 9 * math.sqrt(2)) / 3
    )


def test_masked_displacement_gradient_is_finite_at_zero_error():
    prediction = torch.zeros(2, 2, requires_grad=True)
    masked_displacement(prediction, torch.zeros(2, 2), torch.ones(2, dtype=torch.bool)).backward()
    assert prediction.grad is not None and torch.isfinite(prediction.grad).all()


def straight_line_tracks() -> GridTracks:
    """Two pedestrians walking straight at constant speed (one diagonally), 30 steps."""
    steps = np.arange(30.0)
    walker = np.stack([0.5 * steps, np.full(30, 1.0)], axis=-1)
    diagonal = np.stack([10.0 - 0.3 * steps, -0.4 * steps], axis=-1)
    positions = np.stack([walker, diagonal], axis=1)
    present = np.ones((30, 2), dtype=bool)
    present[15, 1] = False  # a gap the diagonal walker's windows must step over
    return GridTracks(
        positions,
        present,
        positions,
        present,
        np.array([1, 2]),
        np.zeros(2, dtype=bool),
        0.0,
        0.4,
        "hand-made",
    )


def test_constant_velocity_is_exact_on_straight_lines():
    samples = build_samples([straight_line_tracks()])
    assert len(samples) > 0
    result = evaluate(constant_velocity_plan, samples)
    assert result["ade"] == pytest.approx(0.0, abs=1e-4)
    assert result["fde"] == pytest.approx(0.0, abs=1e-4)
    assert result["mr"] == 0.0
    assert result["jerk"] == pytest.approx(0.0, abs=1e-2)


def test_constant_velocity_over_gaps_and_single_points():
    past = torch.zeros(3, 8, 2)
    mask = torch.ones(3, 8, dtype=torch.bool)
    past[0, :, 0] = torch.arange(-7.0, 1.0)  # 1 m per step, all present
    past[1, :, 0] = torch.arange(-14.0, 2.0, 2.0)  # 2 m per step
    past[1, 6] = 99.0  # second-last absent: velocity from steps 5 and 7
    mask[1, 6] = False
    mask[2, :7] = False  # one point only: stay
    past[2, :7] = 5.0
    batch = Batch(
        past,
        mask,
        torch.zeros(3, 12, 2),
        torch.zeros(3, 1, 8, 2),
        torch.zeros(3, 1, 8, dtype=torch.bool),
        torch.zeros(3, 1, 12, 2),
        torch.zeros(3, 1, 12, dtype=torch.bool),
    )
    plan = constant_velocity_plan(batch)
    ahead = torch.arange(1.0, 13.0)
    assert torch.allclose(plan[0, :, 0], ahead)
    assert torch.allclose(plan[1, :, 0], 2 * ahead)
    assert torch.equal(plan[2], torch.zeros(12, 2))
    assert torch.equal(plan[:, :, 1], torch.zeros(3, 12))
    assert math.isfinite(float(plan.sum()))
