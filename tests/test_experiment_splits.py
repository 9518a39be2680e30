"""The runner's methods on a tiny real pool: no choice reads the target test split, and
IMMP's weights learn on the target train split (val only selects); the sources' zero-shot
scores beside IMMP's weights (Fig. 3) are target val ones."""

from __future__ import annotations

from collections.abc import Callable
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
from immp_core.pool import load_pool

SOURCE = "eth"  # the smallest val split: DG selects on it
TINY = Budget(
    pretrain_epochs=1,
    max_source_samples=32,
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


def test_no_method_reads_the_test_split_and_immp_learns_on_train(
    pool_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    generator = np.random.default_rng(0)
    train, val = load_split("thor", "train"), load_split("thor", "val")
    splits = {
        "train": train.subset(np.sort(generator.choice(len(train), 48, replace=False))),
        "val": val.subset(np.sort(generator.choice(len(val), 32, replace=False))),
        "test": SealedSplit(),
    }
    merges: list[tuple[str, Any, Any]] = []

    def watched_merge(
        method: str,
        theta0: Any,
        members: Any,
        target_train: Any,
        target_val: Any,
        *args: Any,
        **kwargs: Any,
    ) -> Any:
        merges.append((method, target_train, target_val))
        return run_merge(method, theta0, members, target_train, target_val, *args, **kwargs)

    monkeypatch.setattr(runner, "run_merge", watched_merge)
    recorded: list[str] = []
    pool = load_pool(pool_dir)
    best = load_pool(pool_dir, selections=["best_ade"]).last_stage_members()
    _run_seed(
        0,
        pool,
        best,
        splits,
        [SOURCE],
        TINY,
        ["module"],
        torch.device("cpu"),
        lambda key, *rest, **kwargs: recorded.append(key),
    )
    assert recorded == [key for key, _ in METHODS]
    assert [method for method, _, _ in merges] == ["average", "task_arithmetic", "ties", "immp"]
    for _, target_train, target_val in merges:
        assert target_train is splits["train"] and target_val is splits["val"]


def test_zero_shot_source_ade_is_measured_on_target_val(pool_dir: Path) -> None:
    val = load_split("thor", "val")
    val = val.subset(np.arange(min(len(val), 64)))
    best = load_pool(pool_dir, selections=["best_ade"]).last_stage_members()
    scores = zero_shot_val_ade(best, {"val": val, "test": SealedSplit()}, torch.device("cpu"))
    assert scores == {SOURCE: evaluate(best[0].build_model(), val)["ade"]}
