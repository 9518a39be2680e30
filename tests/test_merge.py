"""Merge methods on a tiny real GameTheoretic pool and real THÖR slices: numeric properties."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from immp_core.checkpoints import Checkpoint, CheckpointMeta, load_checkpoint
from immp_core.cli import main
from immp_core.data.batch import collate
from immp_core.data.domains import load_split
from immp_core.data.samples import SampleSet
from immp_core.errors import (
    IncompatibleCheckpointsError,
    InvalidParameterError,
    OperationCancelledError,
    UnknownNameError,
)
from immp_core.evaluate import evaluate
from immp_core.merge import merge_methods, run_merge, significance
from immp_core.merge.compatibility import member_labels
from immp_core.merge.context import MergeContext, Progress
from immp_core.merge.ensemble import ensemble_avg, ensemble_wta
from immp_core.merge.task_vectors import GRANULARITIES, TaskVectors, parameter_groups
from immp_core.merge.ties import ties_task_vector
from immp_core.pool import write_pool
from immp_core.pretrain import initial_checkpoint

ARCH = "gametheoretic"
Splits = tuple[SampleSet, SampleSet]
CONFIG = {"hidden": 8}


@pytest.fixture(scope="module")
def splits() -> Splits:
    """Seeded random slices of THÖR's train and val splits (the merge's target data)."""
    generator = np.random.default_rng(0)
    train, val = load_split("thor", "train"), load_split("thor", "val")
    return (
        train.subset(np.sort(generator.choice(len(train), 128, replace=False))),
        val.subset(np.sort(generator.choice(len(val), 64, replace=False))),
    )


@pytest.fixture(scope="module")
def theta0():
    return initial_checkpoint(ARCH, CONFIG, seed=0)


def member(
    theta0: Checkpoint,
    state: dict,
    domain: str,
    selection: str = "best_ade",
    epoch: int | None = None,
) -> Checkpoint:
    meta = CheckpointMeta("planner", domain, selection, epoch, {}, theta0.meta.theta0_sha256)
    return Checkpoint(theta0.architecture, theta0.config, meta, state)


def trained_state(theta0: Checkpoint, samples, steps: int, seed: int) -> dict:
    """theta_0 after a few Adam steps of the planner stage: a real, useful task vector."""
    model = theta0.build_model().train()
    names = set(model.stage_parameters("planner"))
    optimizer = torch.optim.Adam([p for n, p in model.named_parameters() if n in names], lr=1e-2)
    generator = np.random.default_rng(seed)
    for _ in range(steps):
        batch = collate(samples, generator.choice(len(samples), 32, replace=False))
        optimizer.zero_grad()
        model.loss(batch, "planner").backward()
        optimizer.step()
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def noisy_state(theta0: Checkpoint, scale: float, seed: int) -> dict:
    generator = torch.Generator().manual_seed(seed)
    return {
        k: v + scale * torch.randn(v.shape, generator=generator) for k, v in theta0.state.items()
    }


@pytest.fixture(scope="module")
def pool(theta0):
    # Members trained on the whole THÖR train split generalise to its val split.
    train = load_split("thor", "train")
    return [
        member(theta0, trained_state(theta0, train, steps=12, seed=1), "ethucy-wo-eth"),
        member(
            theta0, trained_state(theta0, train, steps=4, seed=2), "ethucy-wo-hotel", "epoch", 5
        ),
        member(theta0, noisy_state(theta0, 0.3, seed=3), "crowdnav"),
    ]


def planner_history(result) -> list[dict]:
    return [entry for entry in result.history if entry["stage"] == "planner"]


def context(theta0, members, splits: Splits) -> MergeContext:
    train, val = splits
    return MergeContext(
        theta0=theta0,
        members=list(members),
        labels=member_labels(members),
        model=theta0.build_model(),
        train=train,
        val=val,
        device=torch.device("cpu"),
        progress=Progress(None, None),
        batch_size=32,
        max_neighbors=None,
        seed=0,
    )


@pytest.mark.parametrize("granularity", GRANULARITIES)
def test_one_hot_weights_reproduce_each_member(theta0, pool, granularity):
    model = theta0.build_model()
    vectors = TaskVectors(
        theta0.state, [m.state for m in pool], parameter_groups(model, granularity)
    )
    for i, ckpt in enumerate(pool):
        weights = torch.zeros(len(pool), len(vectors.groups))
        weights[i] = 1.0
        merged = vectors.merge(weights)
        assert set(merged) == {name for name, _ in model.named_parameters()}
        for name, tensor in merged.items():
            # theta_0 + (theta_i - theta_0) in float32: equal up to one rounding step.
            torch.testing.assert_close(tensor, ckpt.state[name], rtol=0, atol=1e-6)


def test_module_granularity_uses_the_papers_groups(theta0):
    groups = parameter_groups(theta0.build_model(), "module")
    assert set(groups.values()) == {"ego", "surr", "inter", "else"}
    assert {g for n, g in groups.items() if n.startswith("planner.ego_encoder.")} == {"ego"}


def test_average_equals_the_mean_of_members(theta0, pool, splits: Splits):
    result = run_merge("average", theta0, pool, *splits, {"batch_size": 32})
    assert result.weights is None
    # Planner tensors: the mean of the members. Forecaster tensors: the mean of the
    # distinct forecasters they carry (two members carry theta_0's, counted once).
    carried = [pool[0], pool[2]]
    for name, tensor in result.state.items():
        owners = carried if name.startswith("forecaster.") else pool
        expected = torch.stack([m.state[name] for m in owners]).mean(dim=0)
        torch.testing.assert_close(tensor, expected, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("method", ["average", "ties", "task_arithmetic"])
def test_a_member_given_twice_merges_as_one(method: str, theta0, pool, splits: Splits):
    once = run_merge(method, theta0, pool, *splits, {"batch_size": 32})
    twice = run_merge(method, theta0, [pool[0], *pool], *splits, {"batch_size": 32})
    for name, tensor in once.state.items():
        torch.testing.assert_close(twice.state[name], tensor, rtol=0, atol=0)
    assert twice.lineage["distinct_members"] == len(pool)
    given = twice.lineage["members"]
    assert len(given) == len(pool) + 1 and given[0]["merged_as"] == given[1]["merged_as"]


def test_ties_keeping_everything_without_conflict_is_task_arithmetic(theta0, splits: Splits):
    # Members whose task vectors share one sign pattern, with different magnitudes.
    generator = torch.Generator().manual_seed(7)
    signs = {
        k: torch.sign(torch.randn(v.shape, generator=generator)) for k, v in theta0.state.items()
    }
    members = [
        member(
            theta0,
            {
                k: v + signs[k] * (0.01 + 0.02 * torch.rand(v.shape, generator=generator))
                for k, v in theta0.state.items()
            },
            f"src{i}",
        )
        for i in range(3)
    ]
    scale = 0.6
    ties = run_merge("ties", theta0, members, *splits, {"k": 1.0, "lambdas": [scale]})
    # TIES averages the agreeing task vectors, task arithmetic sums them.
    arithmetic = run_merge(
        "task_arithmetic", theta0, members, *splits, {"lambdas": [scale / len(members)]}
    )
    changed = False
    for name in theta0.state:
        torch.testing.assert_close(ties.state[name], arithmetic.state[name], rtol=1e-5, atol=1e-6)
        changed |= not torch.equal(ties.state[name], theta0.state[name])
    assert changed
    trimmed = run_merge("ties", theta0, members, *splits, {"k": 0.2, "lambdas": [scale]})
    assert not all(torch.allclose(trimmed.state[n], arithmetic.state[n]) for n in theta0.state)


def test_ties_on_a_hand_computed_example():
    tau = torch.tensor(
        [
            [2.0, -1.0, 4.0, 0.5],
            [3.0, 1.5, -1.0, -0.2],
            [-1.0, 3.0, 2.0, 0.1],
            [6.0, -5.0, 0.3, 1.0],
        ]
    )
    # k = 0.5 keeps two scalars per row:
    #   [2, 0, 4, 0], [3, 1.5, 0, 0], [0, 3, 2, 0], [6, -5, 0, 0]
    # sums [11, -0.5, 6, 0] elect signs [+, -, +, none];
    # disjoint means: (2 + 3 + 6) / 3, -5 / 1, (4 + 2) / 2, nothing survives -> 0.
    expected = torch.tensor([11.0 / 3.0, -5.0, 3.0, 0.0])
    torch.testing.assert_close(ties_task_vector(tau, {"k": 0.5}), expected)


@pytest.mark.parametrize("granularity", GRANULARITIES)
def test_learned_merge_gradients_match_a_naive_loop(theta0, pool, splits: Splits, granularity):
    ctx = context(theta0, pool, splits)
    vectors = ctx.task_vectors(granularity)
    batch = collate(splits[0], np.arange(32))
    generator = torch.Generator().manual_seed(0)
    start = 0.2 + 0.6 * torch.rand(len(pool), len(vectors.groups), generator=generator)

    fast_weights = start.clone().requires_grad_(True)
    fast_loss = ctx.loss_with(vectors.merge(fast_weights), batch)
    (fast_grad,) = torch.autograd.grad(fast_loss, fast_weights)

    naive_weights = start.clone().requires_grad_(True)
    groups = parameter_groups(ctx.model, granularity)
    column = {group: j for j, group in enumerate(vectors.groups)}
    naive = {}
    for name in ctx.parameter_names:
        tensor = theta0.state[name].clone()
        for i, ckpt in enumerate(pool):
            tensor = tensor + naive_weights[i, column[groups[name]]] * (
                ckpt.state[name] - theta0.state[name]
            )
        naive[name] = tensor
    naive_loss = ctx.loss_with(naive, batch)
    (naive_grad,) = torch.autograd.grad(naive_loss, naive_weights)

    torch.testing.assert_close(fast_loss, naive_loss, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(fast_grad, naive_grad, rtol=1e-4, atol=1e-6)
    assert float(fast_grad.abs().sum()) > 0


def test_refuses_other_theta0_architecture_or_config(theta0, pool, splits: Splits):
    other = initial_checkpoint(ARCH, CONFIG, seed=1)
    stranger = Checkpoint(
        ARCH,
        CONFIG,
        CheckpointMeta("planner", "zara1", "best_ade", None, {}, other.meta.theta0_sha256),
        other.state,
    )
    with pytest.raises(IncompatibleCheckpointsError, match="theta_0"):
        run_merge("average", theta0, [pool[0], stranger], *splits)
    dipp = initial_checkpoint("dipp", None, seed=0)
    with pytest.raises(IncompatibleCheckpointsError, match="architecture"):
        run_merge(
            "immp",
            theta0,
            [pool[0], Checkpoint("dipp", dipp.config, pool[0].meta, dipp.state)],
            *splits,
        )
    wide = initial_checkpoint(ARCH, {"hidden": 16}, seed=0)
    with pytest.raises(IncompatibleCheckpointsError, match="config"):
        run_merge(
            "average", theta0, [Checkpoint(ARCH, wide.config, pool[0].meta, wide.state)], *splits
        )


def test_learned_merge_lowers_target_val_ade_and_prefers_the_useful_member(
    theta0, pool, splits: Splits
):
    result = run_merge("immp", theta0, pool, *splits, {"epochs": 6, "lr": 0.05, "batch_size": 32})
    start = planner_history(result)[0]["val_ade"]
    best = result.lineage["selected"]["val_ade"]
    # Measured on THÖR's causal inputs: 0.812 -> 0.773 (-4.8 %); uniform weights cannot.
    assert best < 0.96 * start
    weights = result.weights
    assert weights is not None and set(weights) == {
        "ethucy-wo-eth/best_ade",
        "ethucy-wo-hotel/epoch@5",
        "crowdnav/best_ade",
    }
    # A pool of planner checkpoints only: the forecasters they carry merge as the
    # forecaster stage, in their own columns.
    assert set(weights["crowdnav/best_ade"]) == {
        "ego",
        "surr",
        "inter",
        "else",
        "forecaster/surr",
        "forecaster/inter",
        "forecaster/else",
    }
    planner_groups = ("ego", "surr", "inter", "else")
    useful = np.mean([weights["ethucy-wo-eth/best_ade"][g] for g in planner_groups])
    noise = np.mean([weights["crowdnav/best_ade"][g] for g in planner_groups])
    assert useful > 1 / 3 > noise
    # The returned state is the merge the lineage describes: its val plan ADE is `best`.
    model = theta0.build_model()
    model.load_state_dict(result.state)
    assert math.isclose(evaluate(model, splits[1])["ade"], best, rel_tol=1e-4)


def test_finetune_follows_the_merge_and_never_worsens_val(theta0, pool, splits: Splits):
    result = run_merge(
        "immp",
        theta0,
        pool,
        *splits,
        {"epochs": 1, "finetune_epochs": 2, "lr": 0.05, "batch_size": 32},
    )
    phases = [entry["phase"] for entry in result.history]
    assert phases.count("finetune") >= 2 and phases.index("finetune") > phases.index("merge")
    selected = result.lineage["selected"]
    assert selected["finetune_val_ade"] <= selected["val_ade"]
    # The merge before the fine-tune is kept: its val ADE is the merge's selected one.
    assert result.state_before_finetune is not None
    assert result.state_before_finetune.keys() == result.state.keys()
    before = theta0.build_model()
    before.load_state_dict(result.state_before_finetune)
    assert math.isclose(evaluate(before, splits[1])["ade"], selected["val_ade"], rel_tol=1e-4)
    merged_only = run_merge("immp", theta0, pool, *splits, {"epochs": 1, "lr": 0.05})
    assert merged_only.state_before_finetune is None


def test_progress_is_reported_and_cancel_stops_between_steps(theta0, pool, splits: Splits):
    seen: list[float] = []
    run_merge(
        "task_arithmetic",
        theta0,
        pool,
        *splits,
        {"grid_size": 3},
        progress=lambda fraction, loss: seen.append(fraction),
    )
    assert seen == sorted(seen) and seen[-1] == 1.0 and len(seen) >= 3
    polls: list[int] = []

    def stop() -> bool:
        polls.append(1)
        return len(polls) > 2

    steps: list[float] = []
    with pytest.raises(OperationCancelledError):
        run_merge(
            "immp",
            theta0,
            pool,
            *splits,
            {"epochs": 5, "batch_size": 16},
            progress=lambda fraction, loss: steps.append(fraction),
            should_stop=stop,
        )
    assert len(steps) == 2


def test_task_arithmetic_grid_runs_from_one_past_one_over_pool_to_zero(
    theta0, pool, splits: Splits
):
    result = run_merge("task_arithmetic", theta0, pool, *splits, {"grid_size": 4})
    scales = [entry["lambda"] for entry in planner_history(result)]
    assert scales[0] == 1.0 and math.isclose(scales[-2], 1 / (8 * len(pool)))
    assert scales[-1] == 0.0 and scales == sorted(scales, reverse=True)
    chosen = result.lineage["selected"]
    assert chosen["lambda"] in scales
    assert chosen["val_ade"] == min(entry["val_ade"] for entry in planner_history(result))


@pytest.mark.parametrize("method", ["task_arithmetic", "ties"])
def test_closed_form_merges_choose_theta0_when_every_task_vector_hurts(
    method: str, theta0, splits: Splits
):
    # Far-off members: any non-zero scale of their task vectors ruins the planner.
    members = [member(theta0, noisy_state(theta0, 50.0, seed=s), f"src{s}") for s in range(3)]
    result = run_merge(method, theta0, members, *splits)
    assert result.lineage["selected"]["lambda"] == 0.0
    for name, tensor in theta0.state.items():
        torch.testing.assert_close(result.state[name], tensor, rtol=0, atol=0)


def test_ties_default_grid_halves_from_four_to_an_eighth_then_zero(theta0, pool, splits):
    result = run_merge("ties", theta0, pool, *splits)
    assert [entry["lambda"] for entry in planner_history(result)] == [4, 2, 1, 0.5, 0.25, 0.125, 0]


def test_registry_declares_methods_and_checks_parameters(theta0, pool, splits: Splits):
    assert {"average", "task_arithmetic", "ties", "immp"} <= set(merge_methods())
    with pytest.raises(UnknownNameError, match="unknown merge method"):
        run_merge("soup", theta0, pool, *splits)
    with pytest.raises(UnknownNameError, match="granularity"):
        run_merge("average", theta0, pool, *splits, {"granularity": "module"})
    with pytest.raises(InvalidParameterError, match="granularity"):
        run_merge("immp", theta0, pool, *splits, {"granularity": "layer"})
    with pytest.raises(InvalidParameterError, match="train split"):
        run_merge("immp", theta0, pool, splits[0].subset(np.arange(0)), splits[1])
    with pytest.raises(InvalidParameterError, match="'k'"):
        run_merge("ties", theta0, pool, *splits, {"k": 1.5})


def test_ensembles_average_plans_or_pick_the_best_validation_member(pool, splits: Splits):
    _, val = splits
    batch = collate(val, np.arange(16))
    avg = ensemble_avg(pool)
    assert avg.inference_cost == len(pool)
    with torch.no_grad():
        expected = torch.stack([m.build_model()(batch) for m in pool]).mean(0)
        torch.testing.assert_close(avg.model(batch), expected)
    wta = ensemble_wta(pool, val)
    ades = [evaluate(m.build_model(), val)["ade"] for m in pool]
    assert wta.inference_cost == 1
    assert wta.lineage["selected"] == member_labels(pool)[int(np.argmin(ades))]


def test_cli_writes_a_merged_model_with_lineage(theta0, pool, tmp_path: Path, capsys):
    write_pool(tmp_path / "pool", theta0, pool)
    out = tmp_path / "merged.safetensors"
    code = main(
        [
            "merge",
            "--pool",
            str(tmp_path / "pool"),
            "--target",
            "thor",
            "--method",
            "immp",
            "--epochs",
            "1",
            "--batch-size",
            "256",
            "--max-neighbors",
            "8",
            "--no-progress",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    assert "(forecaster 2 carried, planner 3)" in capsys.readouterr().out
    merged = load_checkpoint(out)
    assert merged.meta.selection == "merged" and merged.meta.domain == "thor"
    lineage = merged.meta.lineage
    assert lineage is not None and lineage["method"] == "immp"
    assert set(lineage["weights"]) == set(member_labels(pool))
    assert {"ade", "fde", "cr", "mr"} <= set(merged.meta.metrics)


@pytest.mark.parametrize("refit", [True, False])
def test_cli_says_when_its_val_figures_are_in_sample(
    theta0, pool, tmp_path: Path, capsys, monkeypatch, refit
):
    # Every fine-tune that gains is kept, so a refit runs unless it is turned off.
    monkeypatch.setattr(significance, "SIGNIFICANT_STANDARD_ERRORS", 0.0)
    write_pool(tmp_path / "pool", theta0, pool)
    out = tmp_path / "merged.safetensors"
    args = ["merge", "--pool", str(tmp_path / "pool"), "--target", "thor", "--method", "immp"]
    args += ["--epochs", "1", "--finetune-epochs", "2", "--batch-size", "256"]
    args += ["--max-neighbors", "8", "--no-progress", "--out", str(out)]
    if not refit:
        args += ["--param", "finetune_refit=false"]
    assert main(args) == 0
    selected = load_checkpoint(out).meta.lineage["selected"]
    assert selected["finetune_kept"]
    assert (selected["finetune_refit_epochs"] > 0) is refit
    assert ("in-sample" in capsys.readouterr().out) is refit


def test_immp_learns_at_the_backbones_rate_unless_told(theta0, pool, splits: Splits):
    default = run_merge("immp", theta0, pool, *splits, {"epochs": 1, "batch_size": 32})
    assert planner_history(default)[0]["lr"] == theta0.build_model().merge_lr
    told = run_merge("immp", theta0, pool, *splits, {"epochs": 1, "lr": 0.02, "batch_size": 32})
    assert planner_history(told)[0]["lr"] == 0.02


def test_keep_last_trains_every_epoch_at_its_rate_whatever_val_says(
    theta0, pool, splits: Splits, monkeypatch: pytest.MonkeyPatch
):
    params = {"epochs": 5, "lr": 0.05, "batch_size": 32, "patience": 1}
    scores = itertools.count()
    # A val that improves every epoch: keep=best keeps the last epoch, its rate never halves.
    monkeypatch.setattr(MergeContext, "val_score", lambda self, parameters: -next(scores))
    improving = run_merge("immp", theta0, pool, *splits, params)
    # A val that never improves: keep=best stops at once on the uniform start.
    monkeypatch.setattr(MergeContext, "val_score", lambda self, parameters: 1.0)
    flat = run_merge("immp", theta0, pool, *splits, params)
    last = run_merge("immp", theta0, pool, *splits, {**params, "keep": "last"})
    assert flat.lineage["selected"]["best_epoch"] == 0
    assert last.lineage["selected"]["best_epoch"] == 5
    # No plateau halving and no early stop on the flat val: every epoch at the given rate.
    assert [entry["lr"] for entry in planner_history(last)] == [0.05] * 6
    assert last.state.keys() == improving.state.keys()
    for name, tensor in last.state.items():
        assert torch.equal(tensor, improving.state[name]), name


def test_finetune_blend_serves_the_point_between_merge_and_finetune(
    theta0, pool, splits: Splits, monkeypatch: pytest.MonkeyPatch
):
    # Every fine-tune that gains is kept, so there is a change to blend.
    monkeypatch.setattr(significance, "SIGNIFICANT_STANDARD_ERRORS", 0.0)
    params = {"epochs": 1, "finetune_epochs": 2, "lr": 0.05, "batch_size": 32}
    tuned = run_merge("immp", theta0, pool, *splits, params)
    assert tuned.lineage["selected"]["finetune_kept"]
    blended = run_merge("immp", theta0, pool, *splits, {**params, "finetune_blend": 0.25})
    before = tuned.state_before_finetune
    assert before is not None and blended.state_before_finetune is not None
    moved = 0
    for name, tensor in blended.state.items():
        assert torch.equal(blended.state_before_finetune[name], before[name]), name
        expected = before[name] + 0.25 * (tuned.state[name] - before[name])
        torch.testing.assert_close(tensor, expected, rtol=0, atol=1e-6)
        moved += not torch.equal(tuned.state[name], before[name])
    assert moved > 0  # the fine-tune changed tensors, so the blend is not trivially the merge
    none = run_merge("immp", theta0, pool, *splits, {**params, "finetune_blend": 0.0})
    for name, tensor in none.state.items():
        assert torch.equal(tensor, before[name]), name


def test_immp_can_start_from_the_member_best_on_target_val(theta0, pool, splits: Splits):
    pool = pool[::-1]  # the best member last: the pool's first is no answer by default
    labels = member_labels(pool)
    ades = [evaluate(m.build_model(), splits[1])["ade"] for m in pool]
    best = int(np.argmin(ades))
    assert len(set(ades)) == len(ades) and best == len(pool) - 1
    params = {"epochs": 0, "init": "best_member", "batch_size": 32}
    start = run_merge("immp", theta0, pool, *splits, params)
    assert start.lineage["selected"]["start_member"] == labels[best]
    # Every planner column sits on that member; the forecaster stage starts on the best
    # forecaster, here theta_0's (the trained members' own, unchanged by their training).
    for label, groups in start.weights.items():
        planner = {groups[g] for g in ("ego", "surr", "inter", "else")}
        assert planner == {1.0 if label == labels[best] else 0.0}, label
    # So the merge is the member itself.
    for name, tensor in start.state.items():
        torch.testing.assert_close(tensor, pool[best].state[name], rtol=0, atol=1e-6)
    # Trained from there and kept at its best on val, it is never worse there.
    trained = run_merge("immp", theta0, pool, *splits, {**params, "epochs": 3, "lr": 0.05})
    assert trained.lineage["selected"]["val_ade"] <= ades[best] + 1e-6
    # The reference code's start, the default, names no member.
    uniform = run_merge("immp", theta0, pool, *splits, {"epochs": 0, "batch_size": 32})
    assert "start_member" not in uniform.lineage["selected"]
    planner_weights = [row[g] for row in uniform.weights.values() for g in ("ego", "inter")]
    assert planner_weights == pytest.approx([1 / 3] * 6)
