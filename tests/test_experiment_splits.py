"""The runner's methods on a tiny real pool: no choice reads the target test split, and
IMMP's weights learn on the target train split (val only selects); the sources' zero-shot
scores beside IMMP's weights (Fig. 3) are target val ones."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from immp_core.data.domains import load_split
from immp_core.evaluate import evaluate
from immp_core.experiment import runner
from immp_core.experiment.budget import Budget
from immp_core.experiment.ranking import zero_shot_val_ade
from immp_core.experiment.runner import METHODS, _run_seed
from immp_core.merge import run_merge
from immp_core.pool import Pool, load_pool
from immp_core.pretrain import initial_checkpoint

SOURCE = "eth"  # the smallest val split: DG selects on it
TINY = Budget(
    pretrain_epochs=1,
    epoch_samples=32,
    target_epochs=1,
    merge_epochs=1,
    merge_lr=1e-3,
    finetune_epochs=1,
    patience=1,
    batch_size=32,
)


class SealedSplit:
    """Stands in for the target test split: any use of it fails the test."""

    def __getattr__(self, name: str) -> Any:
        raise AssertionError(f"the target test split was read ({name})")

    def __len__(self) -> int:
        raise AssertionError("the target test split was read (len)")


@pytest.fixture(scope="module")
def pool_dir(
    tmp_path_factory: pytest.TempPathFactory, tiny_premerge: Callable[[str, Path, int], None]
) -> Path:
    out = tmp_path_factory.mktemp("pool")
    tiny_premerge(SOURCE, out, 2)
    return out


@dataclass
class SeedRun:
    """One seed of every method on a tiny pool, the test split sealed."""

    splits: dict[str, Any]
    merges: list[tuple[str, Any, Any]]  # (method, target train, target val) per merge
    records: list[tuple[str, Any, dict[str, Any] | None]]  # (key, model, choices) per row


@pytest.fixture(scope="module")
def seed_run(pool_dir: Path) -> SeedRun:
    generator = np.random.default_rng(0)
    train, val = load_split("thor", "train"), load_split("thor", "val")
    splits = {
        "train": train.subset(np.sort(generator.choice(len(train), 48, replace=False))),
        "val": val.subset(np.sort(generator.choice(len(val), 32, replace=False))),
        "test": SealedSplit(),
    }
    run = SeedRun(splits, [], [])

    def watched_merge(
        method: str,
        theta0: Any,
        members: Any,
        target_train: Any,
        target_val: Any,
        *args: Any,
        **kwargs: Any,
    ) -> Any:
        run.merges.append((method, target_train, target_val))
        return run_merge(method, theta0, members, target_train, target_val, *args, **kwargs)

    def record(
        key: str,
        label: str,
        seed: int,
        model: Any,
        cost: int,
        started: float,
        weights: Any = None,
        choices: dict[str, Any] | None = None,
    ) -> None:
        run.records.append((key, model, choices))

    pool = load_pool(pool_dir)
    best = load_pool(pool_dir, selections=["best_ade"]).last_stage_members()
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(runner, "run_merge", watched_merge)
        _run_seed(
            0,
            runner.SeedPool(0, pool, best, {}),
            splits,
            [SOURCE],
            TINY,
            ["module"],
            torch.device("cpu"),
            record,
        )
    return run


def test_no_method_reads_the_test_split_and_immp_learns_on_train(seed_run: SeedRun) -> None:
    assert [key for key, _, _ in seed_run.records] == [key for key, _ in METHODS]
    merges = seed_run.merges
    assert [method for method, _, _ in merges] == ["average", "task_arithmetic", "ties", "immp"]
    for _, target_train, target_val in merges:
        assert target_train is seed_run.splits["train"] and target_val is seed_run.splits["val"]


def test_every_row_that_chooses_on_val_records_its_choice(seed_run: SeedRun) -> None:
    rows = {key: (model, choices) for key, model, choices in seed_run.records}
    for key in ("constant_velocity", "target_only", "ensemble_avg"):
        assert rows[key][1] is None, key
    assert rows["average"][1]["lambda"] == 1.0  # Averaging is the one-lambda closed form
    assert rows["task_arithmetic"][1]["lambda"] >= 0
    assert rows["immp"][1]["best_epoch"] in (0, 1)
    for tuned, start in (("immp_finetune", "immp"), ("domain_adaptation", "domain_generalization")):
        finetune = rows[tuned][1]["finetune"]
        assert finetune["lr"] > 0 and finetune["refit_epochs"] >= 0
        # A fine-tune not kept serves its start as it was; a kept one serves other tensors.
        same = all(
            torch.equal(a, b)
            for a, b in zip(
                rows[tuned][0].state_dict().values(),
                rows[start][0].state_dict().values(),
                strict=True,
            )
        )
        assert same is not finetune["kept"], tuned


def test_zero_shot_source_ade_is_measured_on_target_val(pool_dir: Path) -> None:
    val = load_split("thor", "val")
    val = val.subset(np.arange(min(len(val), 64)))
    best = load_pool(pool_dir, selections=["best_ade"]).last_stage_members()
    scores = zero_shot_val_ade(best, {"val": val, "test": SealedSplit()}, torch.device("cpu"))
    assert scores == {SOURCE: evaluate(best[0].build_model(), val)["ade"]}


def test_a_pool_per_seed_is_built_under_that_seed_and_feeds_only_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(runner, "sources_for", lambda target: [SOURCE])
    monkeypatch.setattr(runner, "zero_shot_val_ade", lambda best, splits, device: {SOURCE: 1.0})
    seen: list[tuple[int, int, str]] = []

    def watched_seed(seed: int, seed_pool: runner.SeedPool, *args: Any) -> None:
        seen.append((seed, seed_pool.seed, seed_pool.pool.theta0.meta.theta0_sha256))

    monkeypatch.setattr(runner, "_run_seed", watched_seed)
    config = {"hidden": 8}
    result = runner.run_experiment(
        "thor", "gametheoretic", [0, 1], tmp_path, budget=TINY, config=config, pool_per_seed=True
    )
    assert [(seed, pool_seed) for seed, pool_seed, _ in seen] == [(0, 0), (1, 1)]
    assert seen[0][2] != seen[1][2]  # each pool grew from its own theta_0
    for seed in (0, 1):
        manifest = load_pool(tmp_path / f"seed-{seed}")
        assert manifest.theta0.meta.theta0_sha256 == seen[seed][2]
    assert result.pool_seeds == [0, 1]
    assert sorted(result.source_val_ade_per_seed) == [0, 1]


def test_the_result_is_handed_over_after_each_seed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(runner, "sources_for", lambda target: [SOURCE])
    monkeypatch.setattr(runner, "zero_shot_val_ade", lambda best, splits, device: {SOURCE: 1.0})
    ran: list[int] = []
    monkeypatch.setattr(runner, "_run_seed", lambda seed, *args: ran.append(seed))
    handed: list[tuple[list[int], list[int]]] = []
    runner.run_experiment(
        "thor",
        "gametheoretic",
        [0, 1, 2],
        tmp_path,
        budget=TINY,
        config={"hidden": 8},
        on_seed_done=lambda result: handed.append((list(result.seeds), list(ran))),
    )
    # each hand-over comes after its seed ran and lists exactly the seeds done
    assert handed == [([0], [0]), ([0, 1], [0, 1]), ([0, 1, 2], [0, 1, 2])]


def test_domain_generalization_trains_on_its_seeds_pool_samples(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    asked: list[int] = []

    def stop_at_dg(*args: Any, pool_seed: int, **kwargs: Any) -> Any:
        asked.append(pool_seed)
        raise StopIteration

    monkeypatch.setattr(runner.training_baselines, "domain_generalization", stop_at_dg)
    theta0 = initial_checkpoint("gametheoretic", {"hidden": 8}, seed=3)
    with pytest.raises(StopIteration):
        _run_seed(
            0,
            runner.SeedPool(3, Pool(theta0, []), [], {}),
            {"train": None, "val": None, "test": SealedSplit()},
            [SOURCE],
            TINY,
            ["module"],
            torch.device("cpu"),
            lambda *args, **kwargs: None,
        )
    assert asked == [3]
