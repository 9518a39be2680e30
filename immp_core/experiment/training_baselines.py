"""The paper's training baselines: Target only, Domain Generalization, Domain Adaptation.

All three start from the pool's theta_0 (the same initial weights the sources used) and
keep their best epoch on a validation split:
- Target only trains on the target train split, selected on target val.
- Domain Generalization trains on the union of the sources' train splits (a seeded subset
  of `dg_max_samples`) and is selected on the union of their val splits; it never sees
  the target.
- Domain Adaptation fine-tunes the DG model on the target train split, selected on
  target val.
"""

from __future__ import annotations

import tempfile
from collections.abc import Sequence

import numpy as np
import torch

from immp_core.checkpoints import Checkpoint
from immp_core.data.domains import load_split
from immp_core.data.samples import SampleSet, concat
from immp_core.experiment.budget import Budget
from immp_core.merge.finetune import finetune
from immp_core.models.base import Planner
from immp_core.pool import load_pool
from immp_core.pretrain import pretrain_on_samples


def _trained_from_theta0(
    theta0: Checkpoint,
    label: str,
    train: SampleSet,
    val: SampleSet,
    *,
    epochs: int,
    seed: int,
    budget: Budget,
    device: torch.device,
) -> Planner:
    """The best-on-val ADE model of a pre-merging-style run from theta_0."""
    with tempfile.TemporaryDirectory() as pool_dir:
        pretrain_on_samples(
            theta0.architecture,
            label,
            train,
            val,
            pool_dir,
            epochs=epochs,
            interval=epochs,
            seed=seed,
            config=theta0.config,
            batch_size=budget.batch_size,
            device=device,
            progress=True,
        )
        best = load_pool(pool_dir, selections=["best_ade"]).members[0]
    return best.build_model()


def target_only(
    theta0: Checkpoint,
    train: SampleSet,
    val: SampleSet,
    *,
    seed: int,
    budget: Budget,
    device: torch.device,
) -> Planner:
    return _trained_from_theta0(
        theta0,
        "target",
        train,
        val,
        epochs=budget.target_epochs,
        seed=seed,
        budget=budget,
        device=device,
    )


def source_union(sources: Sequence[str], split: str, cap: int, seed: int) -> SampleSet:
    """All sources' samples of one split, a seeded subset of at most `cap`."""
    union = concat([load_split(domain, split) for domain in sources])
    if len(union) <= cap:
        return union
    picker = np.random.default_rng([seed, 3])
    return union.subset(np.sort(picker.choice(len(union), cap, replace=False)))


def domain_generalization(
    theta0: Checkpoint,
    sources: Sequence[str],
    *,
    seed: int,
    budget: Budget,
    device: torch.device,
) -> Planner:
    train = source_union(sources, "train", budget.dg_max_samples, seed)
    val = source_union(sources, "val", max(1, budget.dg_max_samples // 4), seed)
    return _trained_from_theta0(
        theta0,
        "sources",
        train,
        val,
        epochs=budget.pretrain_epochs,
        seed=seed,
        budget=budget,
        device=device,
    )


def finetuned_on_target(
    start: Planner,
    train: SampleSet,
    val: SampleSet,
    *,
    seed: int,
    budget: Budget,
    device: torch.device,
) -> Planner:
    """A copy of `start` fine-tuned on the target (Domain Adaptation, IMMP + Finetune)."""
    adapted = type(start)(start.config)
    adapted.load_state_dict(start.state_dict())
    finetune(
        adapted,
        train,
        val,
        epochs=budget.finetune_epochs,
        lr=budget.finetune_lr,
        patience=budget.patience,
        batch_size=budget.batch_size,
        seed=seed,
        device=device,
    )
    return adapted
