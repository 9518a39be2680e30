"""Ordinary fine-tuning of a planner's last stage on a target split, kept at its best val ADE.

The paper gives no fine-tuning rate. One fixed rate does not suit every start: on THÖR
a merged GameTheoretic planner fine-tuned at 1e-3 was worse on target val after its
first epoch and never recovered (so IMMP + Finetune kept the merge), while 1e-4 gained
3 % on val and test. `finetune_choosing_rate` therefore tries each rate of
`FINETUNE_LRS` from the same start and takes the best state on target val, and keeps it
only where its val gain is larger than val's noise (`significance`): val-chosen
fine-tunes that won on val by a little lost on the later test windows in several runs.

A kept fine-tune is then refit (`refit_on_train_and_val`, on by default): the same rate
and learning-rate schedule, for the number of epochs val chose, from the same start, on
train and val together. Val holds the windows recorded closest to the ones the planner will meet
next, and a held-out split is too dear to leave unused once it has made its choices
(README, "The fine-tune's refit").

A fine-tune may be served part way (`blend`): its start moved by that share of the
fine-tune's change, a weight-space ensemble of the start and the fine-tune (WiSE-FT,
Wortsman et al., CVPR 2022). The acceptance rule judges the state at that share, and a
refit is served at the same share. The default serves the whole fine-tune (README, "The
fine-tune's blend").
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from immp_core.data.batch import iterate_batches
from immp_core.data.samples import SampleSet, concat
from immp_core.merge.context import Progress
from immp_core.merge.significance import significant_gain
from immp_core.merge.validation import mean_plan_ade, plan_errors
from immp_core.models.base import Planner

# Halve the learning rate after this many epochs without a better validation plan ADE.
PLATEAU_PATIENCE = 2
PLATEAU_FACTOR = 0.5
# The rates tried from the same start when none is given, largest first.
FINETUNE_LRS = (1e-3, 3e-4, 1e-4)


def _train_epoch(
    model: Planner,
    optimizer: torch.optim.Optimizer,
    samples: SampleSet,
    *,
    epoch: int,
    batch_size: int,
    max_neighbors: int | None,
    seed: int,
    device: torch.device | str,
    progress: Progress | None,
    forecasts: np.ndarray | None,
) -> float:
    """One shuffled pass of Adam over `samples` on the last stage's loss; its mean loss."""
    stage = model.stages[-1]
    model.train()
    total = torch.zeros((), device=device)
    count = 0
    # Distinct from the merge phase's batch orders, still fixed by the seed.
    generator = np.random.default_rng([seed, epoch, 1])
    for batch in iterate_batches(
        samples,
        batch_size,
        shuffle=True,
        generator=generator,
        max_neighbors=max_neighbors,
        neighbor_forecast=forecasts,
    ):
        if progress is not None:
            progress.check()
        batch = batch.to(device)
        optimizer.zero_grad(set_to_none=True)
        loss = model.loss(batch, stage)
        loss.backward()
        optimizer.step()
        total += loss.detach() * len(batch)
        count += len(batch)
        if progress is not None:
            progress.advance(loss.detach())
    return float(total) / max(count, 1)


def _last_stage_optimizer(
    model: Planner, lr: float, device: torch.device | str
) -> torch.optim.Adam:
    """Adam over the last stage's parameters; every other parameter frozen."""
    model.to(device)
    trained = set(model.stage_parameters(model.stages[-1]))
    for name, parameter in model.named_parameters():
        parameter.requires_grad_(name in trained)
    return torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=lr)


def finetune(
    model: Planner,
    train: SampleSet,
    val: SampleSet,
    *,
    epochs: int,
    lr: float,
    patience: int,
    batch_size: int = 128,
    max_neighbors: int | None = None,
    seed: int = 0,
    device: torch.device | str = "cpu",
    progress: Progress | None = None,
    forecasts: tuple[np.ndarray | None, np.ndarray | None] | None = None,
    start_val_ade: float | None = None,
) -> list[dict[str, Any]]:
    """Train `model`'s last stage in place with Adam on L_total; return per-epoch history.

    The state kept is the one with the best plan ADE on `val`. Epoch 0 is the model as
    given, so it is never worse on `val` than the start; training stops after
    `patience` epochs without improvement. `forecasts`: the model's frozen forecasts of
    (train, val) if already computed (`frozen_split_forecasts`); `start_val_ade`: the
    given model's val plan ADE if already measured.
    """
    optimizer = _last_stage_optimizer(model, lr, device)
    scheduler = torch.optim.lr_scheduler.ReduceLROnPlateau(
        optimizer, factor=PLATEAU_FACTOR, patience=PLATEAU_PATIENCE
    )

    train_forecasts, val_forecasts = forecasts or frozen_split_forecasts(
        model, train, val, batch_size=batch_size, max_neighbors=max_neighbors, device=device
    )

    def val_ade() -> float:
        model.eval()
        return mean_plan_ade(
            model,
            val,
            batch_size=batch_size,
            max_neighbors=max_neighbors,
            device=device,
            neighbor_forecast=val_forecasts,
        )

    best_ade = val_ade() if start_val_ade is None else start_val_ade
    best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    history: list[dict[str, Any]] = [
        {"phase": "finetune", "epoch": 0, "train_loss": None, "val_ade": best_ade, "lr": lr}
    ]
    stale = 0
    for epoch in range(1, epochs + 1):
        train_loss = _train_epoch(
            model,
            optimizer,
            train,
            epoch=epoch,
            batch_size=batch_size,
            max_neighbors=max_neighbors,
            seed=seed,
            device=device,
            progress=progress,
            forecasts=train_forecasts,
        )
        current = val_ade()
        scheduler.step(current)
        history.append(
            {
                "phase": "finetune",
                "epoch": epoch,
                "train_loss": train_loss,
                "val_ade": current,
                "lr": optimizer.param_groups[0]["lr"],
            }
        )
        if current < best_ade:
            best_ade, stale = current, 0
            best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        else:
            stale += 1
            if stale >= patience:
                break
    model.load_state_dict(best_state)
    for parameter in model.parameters():
        parameter.requires_grad_(True)
    return history


def refit_on_train_and_val(
    model: Planner,
    train: SampleSet,
    val: SampleSet,
    *,
    schedule: list[float],
    batch_size: int = 128,
    max_neighbors: int | None = None,
    seed: int = 0,
    device: torch.device | str = "cpu",
    progress: Progress | None = None,
    forecasts: tuple[np.ndarray | None, np.ndarray | None] | None = None,
) -> list[dict[str, Any]]:
    """Train `model`'s last stage in place on `train` and `val` together, epoch e at the
    learning rate `schedule[e - 1]`, and keep the last state; return per-epoch history.

    Nothing is held out, so nothing can stop it early: `schedule` is a fine-tune's
    chosen run replayed, as many epochs as val chose and each at the rate that run had
    reached by then (`refit_schedule`). `forecasts`: as `finetune`'s; a sample's frozen
    forecast is its own, so the joined set's are train's followed by val's.
    """
    samples = concat([train, val])
    optimizer = _last_stage_optimizer(model, schedule[0], device)
    train_forecasts, val_forecasts = forecasts or frozen_split_forecasts(
        model, train, val, batch_size=batch_size, max_neighbors=max_neighbors, device=device
    )
    joined = None
    if train_forecasts is not None and val_forecasts is not None:
        joined = np.concatenate([train_forecasts, val_forecasts])
    history: list[dict[str, Any]] = []
    for epoch, lr in enumerate(schedule, start=1):
        for group in optimizer.param_groups:
            group["lr"] = lr
        train_loss = _train_epoch(
            model,
            optimizer,
            samples,
            epoch=epoch,
            batch_size=batch_size,
            max_neighbors=max_neighbors,
            seed=seed,
            device=device,
            progress=progress,
            forecasts=joined,
        )
        history.append(
            {
                "phase": "refit",
                "epoch": epoch,
                "train_loss": train_loss,
                "lr": lr,
                "samples": len(samples),
            }
        )
    model.eval()
    for parameter in model.parameters():
        parameter.requires_grad_(True)
    return history


def refit_schedule(run: list[dict[str, Any]]) -> list[float]:
    """The learning rate of each epoch of `finetune`'s `run` up to its best val ADE (the
    first, as `finetune` keeps it): epoch 1 at the run's rate, epoch e at the rate the
    plateau schedule had set after epoch e - 1. Empty where the start was best."""
    best = min(run, key=lambda entry: entry["val_ade"])["epoch"]
    by_epoch = {entry["epoch"]: entry["lr"] for entry in run}
    return [by_epoch[epoch] for epoch in range(best)]


def finetune_units(train: int, val: int, *, epochs: int, rates: int, batch_size: int) -> int:
    """Progress units (batches) of `finetune_choosing_rate` at most: every rate's run on
    train, then a refit on train and val as long as the longest run."""
    return epochs * (rates * -(-train // batch_size) + -(-(train + val) // batch_size))


def frozen_split_forecasts(
    model: Planner,
    train: SampleSet,
    val: SampleSet,
    *,
    batch_size: int,
    max_neighbors: int | None,
    device: torch.device | str,
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The last stage's frozen forecasts of train and val (None for a one-stage backbone)."""
    stage = model.stages[-1]
    model.to(device)
    train_forecasts, val_forecasts = (
        model.frozen_forecasts(
            samples, stage, batch_size=batch_size, max_neighbors=max_neighbors, device=device
        )
        for samples in (train, val)
    )
    return train_forecasts, val_forecasts


@dataclass(frozen=True)
class FinetuneChoice:
    """What `finetune_choosing_rate` did: every run's history (each entry names its
    `start_lr`), the rate of the best run, and whether its state was kept."""

    history: list[dict[str, Any]]
    rate: float
    kept: bool
    val_ade: float  # the judged state's val plan ADE, held out (measured before any refit)
    val_gain: float  # the judged state's val plan ADE gain over the start, metres
    val_gain_standard_error: float  # agent-clustered
    refit_epochs: int  # epochs of the refit on train and val; 0: none ran
    blend: float  # the share of the best run's change in the judged state

    def summary(self) -> dict[str, Any]:
        """The choice as JSON: rate, kept, val ADE and gain with its error, refit epochs."""
        error = self.val_gain_standard_error
        return {
            "val_ade": self.val_ade,
            "lr": self.rate,
            "kept": self.kept,
            "refit_epochs": self.refit_epochs,
            "blend": self.blend,
            "val_gain": self.val_gain,
            # None where val holds too few agents to measure its noise (JSON has no inf).
            "val_gain_standard_error": None if math.isinf(error) else error,
        }


def finetune_choosing_rate(
    model: Planner,
    train: SampleSet,
    val: SampleSet,
    *,
    epochs: int,
    lr: float | None,
    patience: int,
    refit: bool,
    blend: float = 1.0,
    batch_size: int = 128,
    max_neighbors: int | None = None,
    seed: int = 0,
    device: torch.device | str = "cpu",
    progress: Progress | None = None,
) -> FinetuneChoice:
    """`finetune` at `lr`, or (None) at each of `FINETUNE_LRS` from the same start; the
    state with the best val plan ADE is kept only where its gain over the start is
    significant (`significant_gain`: at least its agent-clustered standard error),
    else `model` is left at its start. With `refit`, a kept fine-tune is then run again
    from the start on train and val together (`refit_on_train_and_val`, `refit_schedule`)
    and `model` ends at that state. The state judged (and, kept, served) lies `blend` of
    the way from the start to the best run's state (1: the fine-tune itself), a refit
    the same share of the way to the refit's state.

    Progress counts `finetune_units`; work that does not run is counted as done.
    """
    rates = FINETUNE_LRS if lr is None else (lr,)
    start = {k: v.detach().clone() for k, v in model.state_dict().items()}
    # The frozen part is the same in every run: its forecasts are computed once.
    forecasts = frozen_split_forecasts(
        model, train, val, batch_size=batch_size, max_neighbors=max_neighbors, device=device
    )

    def val_errors() -> np.ndarray:
        return plan_errors(
            model,
            val,
            batch_size=batch_size,
            max_neighbors=max_neighbors,
            device=device,
            neighbor_forecast=forecasts[1],
        )

    # Every run starts from the same state: its val errors are measured once.
    start_errors = val_errors()
    start_val_ade = float(start_errors.mean())
    steps = -(-len(train) // batch_size)
    first_unit = 0 if progress is None else progress.done
    history: list[dict[str, Any]] = []
    best: tuple[float, float, dict[str, torch.Tensor], list[dict[str, Any]]] | None = None
    for index, rate in enumerate(rates):
        model.load_state_dict(start)
        run = finetune(
            model,
            train,
            val,
            epochs=epochs,
            lr=rate,
            patience=patience,
            batch_size=batch_size,
            max_neighbors=max_neighbors,
            seed=seed,
            device=device,
            progress=progress,
            forecasts=forecasts,
            start_val_ade=start_val_ade,
        )
        if progress is not None:
            progress.skip_to(first_unit + (index + 1) * epochs * steps)
        history.extend({**entry, "start_lr": rate} for entry in run)
        score = min(entry["val_ade"] for entry in run)
        if best is None or score < best[0]:
            state = {k: v.detach().clone() for k, v in model.state_dict().items()}
            best = (score, rate, state, run)
    assert best is not None  # `rates` is never empty
    model.load_state_dict(blended(start, best[2], blend))
    judged_errors = val_errors()
    gain, standard_error, kept = significant_gain(start_errors, judged_errors, val)
    schedule = refit_schedule(best[3]) if kept and refit else []
    if not kept or schedule:
        model.load_state_dict(start)
    if schedule:
        refit_run = refit_on_train_and_val(
            model,
            train,
            val,
            schedule=schedule,
            batch_size=batch_size,
            max_neighbors=max_neighbors,
            seed=seed,
            device=device,
            progress=progress,
            forecasts=forecasts,
        )
        history.extend({**entry, "start_lr": best[1]} for entry in refit_run)
        model.load_state_dict(blended(start, model.state_dict(), blend))
    if progress is not None:
        progress.skip_to(
            first_unit
            + finetune_units(
                len(train), len(val), epochs=epochs, rates=len(rates), batch_size=batch_size
            )
        )
    return FinetuneChoice(
        history,
        best[1],
        kept,
        float(judged_errors.mean()),
        gain,
        standard_error,
        len(schedule),
        blend,
    )


def blended(
    start: dict[str, torch.Tensor], tuned: dict[str, torch.Tensor], share: float
) -> dict[str, torch.Tensor]:
    """The state `share` of the way from `start` to `tuned` (floating-point entries)."""
    if share == 1.0:
        return tuned
    return {
        name: torch.lerp(start[name], tensor, share) if tensor.is_floating_point() else tensor
        for name, tensor in tuned.items()
    }
