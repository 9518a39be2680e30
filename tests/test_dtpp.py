"""DTPP on real THÖR slices: the tree, the learned cost, its loss, checkpoints, pool and merge.

The properties every backbone shares (groups, shapes, masks, no future input, untrained
= constant velocity) are in test_models.py; these are the ones only a tree planner has.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from immp_core.baselines.constant_velocity import constant_velocity_plan
from immp_core.checkpoints import Checkpoint, CheckpointMeta, load_checkpoint, save_checkpoint
from immp_core.cli import main
from immp_core.data.batch import Batch, collate
from immp_core.data.domains import load_split
from immp_core.data.samples import SampleSet
from immp_core.errors import UnknownNameError
from immp_core.losses import chomp_collision_cost, chomp_collision_costs
from immp_core.models.dtpp import COST_FEATURES, MANOEUVRES, Dtpp
from immp_core.models.registry import build
from immp_core.pool import load_pool, read_manifest
from immp_core.pretrain import initial_checkpoint

TINY = {"hidden": 16, "heads": 2, "feedforward": 32, "layers": 1}
LEAVES = len(MANOEUVRES) ** 2


@pytest.fixture(scope="module")
def samples() -> SampleSet:
    train = load_split("thor", "train")
    return train.subset(np.sort(np.random.default_rng(0).choice(len(train), 96, replace=False)))


@pytest.fixture(scope="module")
def batch(samples: SampleSet) -> Batch:
    return collate(samples, np.arange(48))


def random_dtpp(config: dict | None = None) -> Dtpp:
    torch.manual_seed(1)
    model = build("dtpp", {**TINY, **(config or {})})
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.normal_(0.0, 0.3)
    assert isinstance(model, Dtpp)
    return model.eval()


def test_children_share_their_branch_and_the_plan_is_the_leaves_expectation(batch: Batch):
    model = random_dtpp()
    with torch.no_grad():
        tree = model.grow(batch)
    steps = model.config.branch_steps
    assert tree.leaves.shape == (len(batch), LEAVES, 12, 2)
    assert tree.cost.shape == (len(batch), LEAVES)
    assert tree.predictions.shape == (len(batch), len(MANOEUVRES), *batch.neighbor_future.shape[1:])
    by_branch = tree.leaves.unflatten(1, (len(MANOEUVRES), len(MANOEUVRES)))
    # Every child of a branch starts along the same first steps, and children differ after.
    torch.testing.assert_close(
        by_branch[:, :, :, :steps], by_branch[:, :, :1, :steps].expand_as(by_branch[..., :steps, :])
    )
    assert (by_branch[:, :, 0, steps:] - by_branch[:, :, 1, steps:]).abs().amax() > 1e-3
    assert (by_branch[:, 0, 0, :steps] - by_branch[:, 1, 0, :steps]).abs().amax() > 1e-3
    cheapest = tree.cost.argmin(-1)
    assert len(set(cheapest.tolist())) > 1  # the random cost does not always pick one leaf
    torch.testing.assert_close(tree.cheapest, tree.leaves[torch.arange(len(batch)), cheapest])
    beliefs = torch.softmax(-tree.cost, -1)
    expectation = torch.einsum("bl,blti->bti", beliefs, tree.leaves)
    torch.testing.assert_close(model(batch), expectation, atol=1e-4, rtol=1e-4)
    # The scorer is unsure on some windows, so the plan is not the cheapest leaf there.
    assert (model(batch) - tree.cheapest).abs().amax() > 1e-2


def test_untrained_tree_is_the_lattice_around_constant_velocity(batch: Batch):
    model = build("dtpp", TINY)
    with torch.no_grad():
        tree = model.grow(batch)
    baseline = constant_velocity_plan(batch)
    # The keep-keep leaf is constant velocity and the only leaf with zero deviation.
    assert torch.equal(tree.leaves[:, 0], baseline)
    assert torch.equal(tree.cost.argmin(-1), torch.zeros(len(batch), dtype=torch.long))
    assert (tree.cost[:, 1:] > tree.cost[:, :1] + 1e-3).all()
    # Slowing down (branch 2, child 2) ends behind, speeding up (1, 1) ahead, along +x.
    leaves = tree.leaves - baseline.unsqueeze(1)
    slow, fast = leaves[:, 2 * len(MANOEUVRES) + 2, -1, 0], leaves[:, len(MANOEUVRES) + 1, -1, 0]
    torch.testing.assert_close(slow, -fast)
    # 0.5 a t^2 over the branch (6 steps of 0.4 s), then on at the branch's last step
    # velocity, plus the child's own 0.5 a t^2.
    accel, step = model.config.lattice_acceleration, 0.4
    branch_end = 0.5 * accel * (6 * step) ** 2
    velocity = 0.5 * accel * step**2 * (6**2 - 5**2)
    torch.testing.assert_close(fast, torch.full_like(fast, 2 * branch_end + 6 * velocity))


def test_the_cost_can_prefer_a_side(batch: Batch):
    """The signed lateral feature lets a scene-conditioned weight choose left over right."""
    model = build("dtpp", TINY)
    left, right = MANOEUVRES.index((0.0, 1.0)), MANOEUVRES.index((0.0, -1.0))
    lateral = COST_FEATURES.index("lateral")
    with torch.no_grad():
        for sign, side in ((-1.0, left), (1.0, right)):
            model.cost.base.zero_()
            model.cost.base[lateral] = sign  # cost = -lateral: the leftmost leaf is cheapest
            cheapest = model.grow(batch).cost.argmin(-1)
            assert torch.equal(cheapest, torch.full_like(cheapest, side * len(MANOEUVRES) + side))


def test_padded_neighbours_never_come_close(batch: Batch):
    # A padded slot holds junk at the ego's own position; the proximity feature must not see it.
    model = random_dtpp()
    grown = replace(
        batch,
        neighbor_past=torch.cat(
            [batch.neighbor_past, torch.zeros_like(batch.neighbor_past[:, :1])], 1
        ),
        neighbor_past_mask=torch.cat(
            [batch.neighbor_past_mask, torch.zeros_like(batch.neighbor_past_mask[:, :1])], 1
        ),
        neighbor_future=torch.cat(
            [batch.neighbor_future, torch.zeros_like(batch.neighbor_future[:, :1])], 1
        ),
        neighbor_future_mask=torch.cat(
            [batch.neighbor_future_mask, torch.zeros_like(batch.neighbor_future_mask[:, :1])], 1
        ),
    )
    with torch.no_grad():
        torch.testing.assert_close(
            model.grow(grown).cost, model.grow(batch).cost, atol=1e-5, rtol=0
        )


def test_every_term_of_the_loss_reaches_its_module(batch: Batch):
    """At theta_0 the heads are zero, so each term is seen through the head it trains."""
    model = build("dtpp", TINY)
    model.loss(batch, "planner").backward()
    grads = {name: p.grad for name, p in model.named_parameters()}
    heads = ("tree.branch_head", "tree.child_head", "predictor.decoder.2", "cost.head.2")
    for head in (*heads, "cost.latent.2"):
        assert grads[f"{head}.weight"].abs().sum() > 0, head
    # The cross-entropy term moves the base weights of every cost feature.
    assert (grads["cost.base"].abs() > 0).all()
    assert len(COST_FEATURES) == grads["cost.base"].numel()


def test_collision_term_is_the_expected_chomp_cost_of_the_leaves(batch: Batch):
    model = random_dtpp()
    with torch.no_grad():
        without = model.loss(batch, "planner")
        weighted = Dtpp(replace(model.config, collision_weight=1.0))
        weighted.load_state_dict(model.state_dict())
        tree = model.grow(batch)
        gap = weighted.eval().loss(batch, "planner") - without
        leaves = tree.leaves.flatten(0, 1)
        per_leaf = torch.stack(
            [
                chomp_collision_cost(
                    leaves[i : i + 1],
                    batch.neighbor_future[i // LEAVES : i // LEAVES + 1],
                    batch.neighbor_future_mask[i // LEAVES : i // LEAVES + 1],
                )
                for i in range(len(leaves))
            ]
        ).unflatten(0, (len(batch), LEAVES))
    expected = (torch.softmax(-tree.cost, -1) * per_leaf).sum(-1).mean()
    assert float(expected) > 0  # THÖR's neighbours do come within 0.8 m of some leaves
    torch.testing.assert_close(gap, (1.0 - model.config.collision_weight) * expected)


def test_cost_term_is_the_cross_entropy_against_the_closest_leaf(batch: Batch):
    """DTPP's maximum-entropy cost learning: -log softmax(-cost) of the expert leaf."""
    model = random_dtpp()
    doubled = Dtpp(replace(model.config, cost_weight=2 * model.config.cost_weight))
    doubled.load_state_dict(model.state_dict())
    with torch.no_grad():
        tree = model.grow(batch)
        errors = (tree.leaves - batch.ego_future.unsqueeze(1)).norm(dim=-1).mean(-1)
        expert = errors.argmin(-1)
        log_beliefs = torch.log_softmax(-tree.cost, -1)
        expected = -log_beliefs[torch.arange(len(batch)), expert].mean()
        gap = doubled.eval().loss(batch, "planner") - model.loss(batch, "planner")
    torch.testing.assert_close(gap, model.config.cost_weight * expected)


def test_the_executed_plan_is_imitated_beside_the_closest_leaf(batch: Batch):
    model = random_dtpp({"cost_weight": 0.0, "prediction_weight": 0.0, "collision_weight": 0.0})
    with torch.no_grad():
        tree = model.grow(batch)
        errors = (tree.leaves - batch.ego_future.unsqueeze(1)).norm(dim=-1).mean(-1)
        closest = errors.min(-1).values.mean()
        executed = (tree.plan - batch.ego_future).norm(dim=-1).mean()
        assert float(executed) > float(closest)  # random scorer: not the closest leaf
        torch.testing.assert_close(model.loss(batch, "planner"), closest + executed)


def test_per_plan_chomp_costs_average_to_the_batch_cost(batch: Batch):
    plan = constant_velocity_plan(batch)
    costs = chomp_collision_costs(plan, batch.neighbor_future, batch.neighbor_future_mask)
    assert costs.shape == (len(batch),)
    torch.testing.assert_close(
        costs.mean(), chomp_collision_cost(plan, batch.neighbor_future, batch.neighbor_future_mask)
    )


def test_a_few_adam_steps_lower_the_loss(samples: SampleSet):
    torch.manual_seed(0)
    model = build("dtpp", TINY).train()
    batch = collate(samples, np.arange(64))
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    losses = []
    # 12 steps: on THÖR's causal inputs the first six stay on a plateau (3.77 -> 3.78).
    for _ in range(12):
        loss = model.loss(batch, "planner")
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.95 * losses[0]


def test_bad_tree_configs_are_refused():
    for config, field in (
        ({"branch_steps": 12}, "branch_steps"),
        ({"lattice_acceleration": 0}, "lattice"),
    ):
        with pytest.raises(UnknownNameError, match=field):
            build("dtpp", config)
    with pytest.raises(UnknownNameError, match="stage"):
        build("dtpp", TINY).loss(None, "forecaster")  # type: ignore[arg-type]


def test_checkpoint_roundtrip_plans_identically(batch: Batch, tmp_path: Path):
    model = random_dtpp({"lattice_acceleration": 0.8, "branch_steps": 4})
    theta0 = initial_checkpoint("dtpp", {**TINY, "lattice_acceleration": 0.8, "branch_steps": 4})
    meta = CheckpointMeta("planner", "thor", "best_ade", 2, {}, theta0.meta.theta0_sha256)
    ckpt = Checkpoint.from_model(model, meta)
    assert "tree.manoeuvres" not in ckpt.state  # the lattice follows from the config
    save_checkpoint(tmp_path / "dtpp.safetensors", ckpt)
    loaded = load_checkpoint(tmp_path / "dtpp.safetensors")
    assert loaded.config["lattice_acceleration"] == 0.8 and loaded.config["branch_steps"] == 4
    with torch.no_grad():
        assert torch.equal(loaded.build_model()(batch), model(batch))


def test_pool_keeps_every_epoch_and_merges_from_the_cli(tmp_path: Path):
    pool_dir = tmp_path / "pool"
    # No --interval: DTPP's pool keeps every epoch (the paper's C = 1).
    pretrain = ["pretrain", "--arch", "dtpp", "--domain", "thor", "--out", str(pool_dir)]
    pretrain += ["--epochs", "2", "--epoch-samples", "16", "--batch-size", "64"]
    assert main([*pretrain, "--device", "cpu", "--no-progress"]) == 0
    entries = read_manifest(pool_dir)["entries"]
    roles = [role for e in entries for role in [e, *e["aliases"]]]  # twins are aliases
    assert sorted(r["epoch"] for r in roles if r["selection"] == "epoch") == [1, 2]
    out = tmp_path / "merged.safetensors"
    merge = ["merge", "--pool", str(pool_dir), "--target", "eth", "--method", "immp"]
    merge += ["--epochs", "1", "--batch-size", "512", "--max-neighbors", "4", "--no-progress"]
    assert main([*merge, "--out", str(out)]) == 0
    merged = load_checkpoint(out)
    assert merged.architecture == "dtpp" and merged.meta.selection == "merged"
    weights = merged.meta.lineage["weights"]
    assert len(weights) == len(load_pool(pool_dir).members)
    assert all(set(groups) == {"ego", "surr", "inter", "else"} for groups in weights.values())
