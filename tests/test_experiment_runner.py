"""The experiment runner: pool handling, what each method trains and selects on, and
what it hands the merges."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from immp_core import pretrain
from immp_core.checkpoints import Checkpoint, CheckpointMeta
from immp_core.commands import pretrain as pretrain_command
from immp_core.data.domains import load_split
from immp_core.epoch_draws import EpochDraws
from immp_core.errors import IncompatibleCheckpointsError
from immp_core.experiment import training_baselines
from immp_core.experiment.budget import POOL_SEED, Budget
from immp_core.experiment.runner import build_pool, merge_pool
from immp_core.experiment.training_baselines import generalization_samples
from immp_core.merge.compatibility import member_labels
from immp_core.models.registry import architectures
from immp_core.pool import (
    MANIFEST_FILE,
    THETA0_FILE,
    load_pool,
    read_manifest,
    write_pool,
    write_theta0,
)
from immp_core.pretrain import initial_checkpoint


def test_pool_built_under_another_config_is_refused(tmp_path: Path) -> None:
    write_theta0(tmp_path, initial_checkpoint("dipp", {"imitation_loss": "mse"}))
    before = (tmp_path / THETA0_FILE).read_bytes()
    with pytest.raises(IncompatibleCheckpointsError, match="same architecture, config and seed"):
        build_pool("dipp", "thor", tmp_path, Budget(), torch.device("cpu"), config=None)
    assert (tmp_path / THETA0_FILE).read_bytes() == before


def test_domain_generalization_trains_on_the_samples_the_pool_trained_on() -> None:
    sources = ["thor", "ethucy-wo-eth"]
    budget = Budget(epoch_samples=40)
    train, val, draws = generalization_samples(sources, budget)
    splits = [load_split(domain, "train") for domain in sources]
    assert len(train) == sum(len(split) for split in splits)
    for stage, epoch in ((0, 1), (0, 2), (1, 1)):
        drawn = draws.indices(stage, epoch)
        offset = 0
        for domain, split in zip(sources, splits, strict=True):
            # What pre-merging drew for this source in this epoch (pretrain_domain's draws).
            pooled = EpochDraws.of([len(split)], budget.epoch_samples, POOL_SEED)
            own = split.subset(pooled.indices(stage, epoch))
            block = drawn[(drawn >= offset) & (drawn < offset + len(split))]
            np.testing.assert_array_equal(train.subset(block).ego_past, own.ego_past, domain)
            np.testing.assert_array_equal(train.subset(block).ego_future, own.ego_future)
            offset += len(split)
    # Every source trains on 40 a epoch (THÖR too, though its whole split is larger).
    assert len(draws.indices(0, 1)) == 40 * len(sources)
    assert len(val) == sum(len(load_split(domain, "val")) for domain in sources)


def test_domain_generalization_trains_each_epoch_on_that_epochs_draws(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    seen: list[np.ndarray] = []
    original = pretrain._train_epoch

    def recording(model, stage, train, *rest):
        seen.append(train.ego_past)
        return original(model, stage, train, *rest)

    monkeypatch.setattr(pretrain, "_train_epoch", recording)
    budget = Budget(pretrain_epochs=2, epoch_samples=30, batch_size=32)
    theta0 = initial_checkpoint("dipp", {"hidden": 8}, seed=0)
    sources = ["eth", "hotel"]
    training_baselines.domain_generalization(
        theta0, sources, seed=1, budget=budget, device=torch.device("cpu")
    )
    train, _, draws = generalization_samples(sources, budget)
    assert len(seen) == 2
    for epoch, trained in enumerate(seen, start=1):
        np.testing.assert_array_equal(trained, train.subset(draws.indices(0, epoch)).ego_past)


def test_pool_interval_is_the_budgets_unless_the_backbone_keeps_more_often() -> None:
    # The paper's DTPP pool keeps every epoch; the others keep the budget's interval.
    assert Budget(interval=2).pool_interval("dtpp") == 1
    assert Budget(interval=2).pool_interval("dipp") == 2
    assert Budget(interval=1).pool_interval("gametheoretic") == 1


# The paper's merge learning rates (suppl.), per backbone.
PAPER_MERGE_LR = {"gametheoretic": 1e-3, "dipp": 1e-3, "dtpp": 1e-2}


@pytest.mark.parametrize("architecture", architectures())
def test_immp_merges_at_each_backbones_paper_rate(architecture: str) -> None:
    assert Budget().merge_params("immp", architecture)["lr"] == PAPER_MERGE_LR[architecture]
    assert Budget(merge_lr=5e-2).merge_params("immp", architecture)["lr"] == 5e-2


def test_immp_starts_on_the_best_member_unless_told_uniform() -> None:
    assert Budget().merge_params("immp", "dipp")["init"] == "best_member"
    assert Budget(merge_init="uniform").merge_params("immp", "dipp")["init"] == "uniform"


def test_pool_budget_is_four_times_the_first_tables_and_pretrain_defaults_follow_it() -> None:
    budget = Budget()
    assert budget.pretrain_epochs * budget.epoch_samples >= 4 * 6 * 3000
    parser = argparse.ArgumentParser()
    pretrain_command.register(parser.add_subparsers())
    args = parser.parse_args(["pretrain", "--arch", "dipp", "--domain", "thor", "--out", "p"])
    assert (args.epochs, args.epoch_samples, args.batch_size, args.seed) == (
        budget.pretrain_epochs,
        budget.epoch_samples,
        budget.batch_size,
        POOL_SEED,
    )


def _member(
    theta0: Checkpoint, component: str, selection: str, epoch: int | None, seed: int
) -> Checkpoint:
    meta = CheckpointMeta(component, "crowdnav", selection, epoch, {}, theta0.meta.theta0_sha256)
    # Distinct tensors per role: identical ones would be stored once.
    generator = torch.Generator().manual_seed(seed)
    state = {
        k: v + 0.01 * torch.randn(v.shape, generator=generator) for k, v in theta0.state.items()
    }
    return Checkpoint(theta0.architecture, theta0.config, meta, state)


@pytest.fixture
def staged_pool(tmp_path: Path) -> Path:
    theta0 = initial_checkpoint("gametheoretic", {"hidden": 8})
    roles = [
        (component, selection, epoch)
        for component in ("forecaster", "planner")
        for selection, epoch in (("best_ade", None), ("best_fde", None), ("epoch", 2))
        if (component, selection) != ("forecaster", "best_fde")
    ]
    members = [_member(theta0, *role, seed=seed) for seed, role in enumerate(roles)]
    write_pool(tmp_path, theta0, members)
    return tmp_path


@pytest.mark.parametrize(
    ("forecaster_pool", "forecaster_members"),
    # Table 3: (P) takes intermediate epochs of the planner only, (F,P) of both.
    [("best_ade", ["best_ade"]), ("best_ade_epochs", ["best_ade", "epoch@2"])],
)
def test_forecaster_pool_is_table_3s_p_or_fp(staged_pool, forecaster_pool, forecaster_members):
    budget = Budget(pool="all_metrics_epochs", forecaster_pool=forecaster_pool)
    pool = merge_pool(staged_pool, ["crowdnav"], budget)
    labels = member_labels(pool.members)
    assert sorted(labels) == sorted(
        ["crowdnav/best_ade", "crowdnav/best_fde", "crowdnav/epoch@2"]
        + [f"crowdnav/forecaster/{m}" for m in forecaster_members]
    )


def test_pool_without_forecaster_checkpoints_is_refused(staged_pool: Path) -> None:
    # A pool written before pre-merging kept forecaster checkpoints (no component field).
    manifest = read_manifest(staged_pool)
    manifest["entries"] = [e for e in manifest["entries"] if e["component"] != "forecaster"]
    for entry in manifest["entries"]:
        del entry["component"]
    (staged_pool / MANIFEST_FILE).write_text(json.dumps(manifest))
    with pytest.raises(IncompatibleCheckpointsError, match="no forecaster checkpoints"):
        build_pool(
            "gametheoretic", "thor", staged_pool, Budget(), torch.device("cpu"), {"hidden": 8}
        )
    # Still readable for a merge: its members plan, and carry their forecaster.
    assert len(load_pool(staged_pool).members) == 3


def test_domain_generalization_is_kept_beside_the_pool_under_its_key(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    theta0 = initial_checkpoint("dipp", {"hidden": 8}, seed=0)
    budget = Budget(pretrain_epochs=1, epoch_samples=32, batch_size=32)

    def generalized(seed: int) -> dict[str, torch.Tensor]:
        model = training_baselines.domain_generalization(
            theta0, ["eth"], seed=seed, budget=budget, device=torch.device("cpu"), pool_dir=tmp_path
        )
        return model.state_dict()

    first = generalized(0)
    kept = list((tmp_path / training_baselines.GENERALIZATION_DIR).iterdir())
    assert [path.suffix for path in kept] == [".safetensors"]
    trained: list[str] = []
    original = training_baselines._trained_from_theta0
    monkeypatch.setattr(
        training_baselines,
        "_trained_from_theta0",
        lambda *args, **kwargs: trained.append(kwargs["seed"]) or original(*args, **kwargs),
    )
    again = generalized(0)  # loaded, not trained
    assert trained == [] and all(torch.equal(first[k], again[k]) for k in first)
    other = generalized(1)  # another seed is another model
    assert trained == [1] and any(not torch.equal(first[k], other[k]) for k in first)
    assert len(list((tmp_path / training_baselines.GENERALIZATION_DIR).iterdir())) == 2
    # A different budget or source list is another key.
    key = training_baselines.generalization_key
    base = key(theta0, ["eth"], seed=0, pool_seed=0, budget=budget)
    assert base != key(theta0, ["eth"], seed=0, pool_seed=1, budget=budget)
    assert base != key(theta0, ["eth", "hotel"], seed=0, pool_seed=0, budget=budget)
    assert base != key(
        theta0, ["eth"], seed=0, pool_seed=0, budget=Budget(pretrain_epochs=2, batch_size=32)
    )
