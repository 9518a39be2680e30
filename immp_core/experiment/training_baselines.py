"""The paper's training baselines: Target only, Domain Generalization, Domain Adaptation.

All three start from the pool's theta_0 (the same initial weights the sources used) and
keep their best epoch on a validation split:
- Target only trains on the target train split, selected on target val; with the
  budget's `target_refit` that run is then replayed from theta_0 on train and val
  together (each stage at the rates it trained at, the last stage up to the epoch val
  chose) and the replay is the row, as a kept fine-tune is refit (merge/finetune.py).
- Domain Generalization trains on the union of the very samples the pool's sources
  trained on, epoch by epoch (each source's `epoch_samples` drawn from its train split
  under the pool's seed, `EpochDraws`), for as many epochs, and is selected on the union
  of their val splits (the pool's members are selected on those); it never sees the
  target.
- Domain Adaptation fine-tunes the DG model on the target train split, selected on
  target val.

Domain Generalization is the costliest row (every source's samples, every stage), and
it never sees the target, so its model is kept beside the pool (`GENERALIZATION_DIR`)
under a key of everything it depends on; a rerun with the same pool, seed and budget
loads it instead of training again.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import torch

from immp_core.checkpoints import Checkpoint, load_checkpoint, save_checkpoint, state_sha256
from immp_core.data.domains import load_split
from immp_core.data.samples import SampleSet, concat
from immp_core.epoch_draws import EpochDraws
from immp_core.experiment.budget import POOL_SEED, Budget
from immp_core.merge.finetune import FinetuneChoice, finetune_choosing_rate
from immp_core.models.base import Planner
from immp_core.models.registry import architecture_class
from immp_core.pool import load_pool
from immp_core.pretrain import pretrain_on_samples, source_train_split


def _trained_from_theta0(
    theta0: Checkpoint,
    label: str,
    train: SampleSet,
    val: SampleSet | None,
    *,
    epochs: int,
    seed: int,
    budget: Budget,
    device: torch.device,
    draws: EpochDraws | None = None,
    lr_schedule: Mapping[str, Sequence[float]] | None = None,
    on_epoch: Callable[[str, int, float], None] | None = None,
) -> Checkpoint:
    """The best-on-val ADE checkpoint of a pre-merging-style run from theta_0; with
    `lr_schedule`, the last epoch of that replayed run instead (`val` then may be None)."""
    last_stage = architecture_class(theta0.architecture).stages[-1]
    last_epoch = None if lr_schedule is None else len(lr_schedule[last_stage])
    with tempfile.TemporaryDirectory() as pool_dir:
        pretrain_on_samples(
            theta0.architecture,
            label,
            train,
            val,
            pool_dir,
            epochs=epochs,
            interval=epochs if last_epoch is None else last_epoch,
            seed=seed,
            config=theta0.config,
            batch_size=budget.batch_size,
            device=device,
            progress=True,
            draws=draws,
            lr_schedule=lr_schedule,
            on_epoch=on_epoch,
        )
        if last_epoch is None:
            return load_pool(pool_dir, selections=["best_ade"]).last_stage_members()[0]
        epochs_kept = load_pool(pool_dir, selections=["epoch"]).last_stage_members()
        return next(member for member in epochs_kept if member.meta.epoch == last_epoch)


def target_only(
    theta0: Checkpoint,
    train: SampleSet,
    val: SampleSet,
    *,
    seed: int,
    budget: Budget,
    device: torch.device,
) -> Planner:
    rates: dict[str, list[float]] = {}
    chosen = _trained_from_theta0(
        theta0,
        "target",
        train,
        val,
        epochs=budget.target_epochs,
        seed=seed,
        budget=budget,
        device=device,
        on_epoch=lambda stage, _epoch, lr: rates.setdefault(stage, []).append(lr),
    )
    if not budget.target_refit:
        return chosen.build_model()
    return _trained_from_theta0(
        theta0,
        "target",
        concat([train, val]),
        None,  # the replay chooses nothing: no epoch is validated
        epochs=budget.target_epochs,
        seed=seed,
        budget=budget,
        device=device,
        lr_schedule=refit_rates(
            rates, architecture_class(theta0.architecture).stages[-1], chosen.meta.epoch
        ),
    ).build_model()


def refit_rates(
    rates: Mapping[str, Sequence[float]], last_stage: str, chosen_epoch: int | None
) -> dict[str, list[float]]:
    """The rates a replay trains at: every epoch of each earlier stage (they ran to the
    end), the last stage's up to the epoch val chose."""
    if chosen_epoch is None or chosen_epoch < 1:
        raise ValueError(f"a best-ADE checkpoint names its epoch, got {chosen_epoch!r}")
    replay = {stage: list(stage_rates) for stage, stage_rates in rates.items()}
    replay[last_stage] = replay[last_stage][:chosen_epoch]
    return replay


def generalization_samples(
    sources: Sequence[str], budget: Budget, pool_seed: int = POOL_SEED
) -> tuple[SampleSet, SampleSet, EpochDraws]:
    """Domain Generalization's train and val sets, and its epochs' draws of train: each
    epoch the samples every source of the pool built under `pool_seed` trained on."""
    splits = [source_train_split(domain) for domain in sources]
    draws = EpochDraws.of([len(split) for split in splits], budget.epoch_samples, pool_seed)
    return concat(splits), concat([load_split(domain, "val") for domain in sources]), draws


# Where beside a pool the Domain Generalization models are kept, one file per key.
GENERALIZATION_DIR = "domain-generalization"


def generalization_key(
    theta0: Checkpoint, sources: Sequence[str], *, seed: int, pool_seed: int, budget: Budget
) -> str:
    """Everything a Domain Generalization model depends on, hashed."""
    fields = {
        "architecture": theta0.architecture,
        "config": theta0.config,
        "theta0": state_sha256(theta0.state),
        "sources": sorted(sources),
        "pool_seed": pool_seed,
        "seed": seed,
        "epoch_samples": budget.epoch_samples,
        "epochs": budget.pretrain_epochs,
        "batch_size": budget.batch_size,
    }
    return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:32]


def domain_generalization(
    theta0: Checkpoint,
    sources: Sequence[str],
    *,
    seed: int,
    pool_seed: int = POOL_SEED,
    budget: Budget,
    device: torch.device,
    pool_dir: Path | None = None,
) -> Planner:
    """The DG model, loaded from beside `pool_dir` when an earlier run kept it."""
    key = generalization_key(theta0, sources, seed=seed, pool_seed=pool_seed, budget=budget)
    kept = None if pool_dir is None else pool_dir / GENERALIZATION_DIR / f"{key}.safetensors"
    if kept is not None and kept.is_file():
        return load_checkpoint(kept).build_model()
    train, val, draws = generalization_samples(sources, budget, pool_seed)
    best = _trained_from_theta0(
        theta0,
        "sources",
        train,
        val,
        epochs=budget.pretrain_epochs,
        seed=seed,
        budget=budget,
        device=device,
        draws=draws,
    )
    if kept is not None:
        kept.parent.mkdir(parents=True, exist_ok=True)
        partial = kept.with_suffix(".partial")
        save_checkpoint(partial, best)
        os.replace(partial, kept)  # a run stopped mid-write leaves no half file under the key
    return best.build_model()


def finetuned_on_target(
    start: Planner,
    train: SampleSet,
    val: SampleSet,
    *,
    seed: int,
    budget: Budget,
    device: torch.device,
) -> tuple[Planner, FinetuneChoice]:
    """A copy of `start` fine-tuned on the target (Domain Adaptation, IMMP + Finetune), and
    what the fine-tune chose on target val."""
    adapted = type(start)(start.config)
    adapted.load_state_dict(start.state_dict())
    choice = finetune_choosing_rate(
        adapted,
        train,
        val,
        epochs=budget.finetune_epochs,
        lr=budget.finetune_lr,
        patience=budget.patience,
        refit=budget.finetune_refit,
        blend=budget.finetune_blend,
        batch_size=budget.batch_size,
        seed=seed,
        device=device,
    )
    return adapted, choice
