"""Pre-merging (the paper's Alg. 1): train one source domain from the shared theta_0 into a pool.

theta_0 is the planner built on the CPU right after `torch.manual_seed(seed)`, so the
same architecture, config and seed give a byte-identical theta_0 file for every domain
and machine. Training runs the architecture's stages in order (GameTheoretic: the
forecaster, then the planner with the forecaster frozen). Every stage trains `epochs`
epochs unless `stage_epochs` names its own count (e.g. {"forecaster": 30}). Each stage
has its own Adam and a ReduceLROnPlateau stepped once per EPOCH on that stage's
validation loss. After every epoch of the last stage the validation metrics decide
which checkpoints the pool keeps: the best ADE, FDE, CR and MR (a strictly lower value
replaces the kept one, so ties keep the earlier epoch) and every `interval`-th epoch.
An earlier stage (the GameTheoretic forecaster) keeps its own checkpoints, component
= that stage, as the paper's supplement does (forecaster: best ADE + every C-th epoch):
the best ADE of its own prediction (`stage_prediction`, the neighbours' futures) and
every `interval`-th epoch of that stage. They are merged stage by stage later.
Every epoch trains on its own seeded draw of the train split (`EpochDraws`: the pool
budget's samples per epoch, drawn afresh from the whole split).

With `ema_decay`, what each epoch validates and keeps is the exponential moving average
of the stage's weights over its steps (`WeightAverage`), not the last step's weights;
the plateau schedule reads the average's val loss, training goes on from the trained
weights, and a stage ends on its average (a later stage trains on top of it).

On the CPU a seed makes the whole run deterministic; CUDA kernels (cuDNN LSTMs) are not
bitwise deterministic, so GPU runs give the same theta_0 but slightly different members.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from immp_core.checkpoints import SHARED_DOMAIN, Checkpoint, CheckpointMeta, state_sha256
from immp_core.data.batch import iterate_batches
from immp_core.data.domains import domain_names, load_split
from immp_core.data.samples import SampleSet
from immp_core.device import resolve_device
from immp_core.epoch_draws import EpochDraws
from immp_core.errors import InvalidParameterError, UnknownNameError
from immp_core.evaluate import evaluate
from immp_core.models.base import Planner
from immp_core.models.registry import build
from immp_core.pool import add_members, write_theta0
from immp_core.run_conditions import run_conditions
from immp_core.weight_average import WeightAverage, check_decay

# The selection rules of the pool, each keeping the epoch with the lowest value of a metric.
BEST_SELECTIONS = {"best_ade": "ade", "best_fde": "fde", "best_cr": "cr", "best_mr": "mr"}
# An earlier stage predicts something other than the plan (the paper: forecaster best ADE).
EARLIER_STAGE_SELECTIONS = {"best_ade": "ade"}


class MemberCollector:
    """Where pre-merging can put its members instead of a pool folder: kept in memory, for a
    worker process to hand back (`immp_core.source_pretraining`), which writes them into the
    pool exactly as the run would have."""

    def __init__(self) -> None:
        self.members: list[Checkpoint] = []
        self.trained_with: dict[str, Any] = {}


def initial_checkpoint(
    architecture: str, config: dict[str, Any] | None = None, seed: int = 0
) -> Checkpoint:
    """theta_0: the planner as initialised under `seed`, the same file for every domain."""
    # Forked so that making theta_0 leaves the caller's RNG where it was.
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = build(architecture, config)
    state = {k: v.detach().clone().contiguous() for k, v in model.state_dict().items()}
    meta = CheckpointMeta(
        component=model.stages[-1],
        domain=SHARED_DOMAIN,
        selection="init",
        epoch=0,
        metrics={},
        theta0_sha256=state_sha256(state),
    )
    return Checkpoint(architecture, model.config_dict(), meta, state)


def pretrain_domain(
    architecture: str,
    domain: str,
    out_dir: str | Path | MemberCollector,
    *,
    epochs: int,
    interval: int,
    seed: int,
    config: dict[str, Any] | None = None,
    batch_size: int = 128,
    epoch_samples: int | None = None,
    device: str | torch.device | None = None,
    progress: bool = True,
    stage_epochs: Mapping[str, int] | None = None,
    lr: float = 1e-3,
    ema_decay: float | None = None,
) -> list[Path]:
    """Train `architecture` on `domain`'s train split into the pool at `out_dir`.

    Each epoch trains on `epoch_samples` samples drawn afresh from the whole split under
    `seed` (`EpochDraws`; None or a number above the split's size: all of it). Returns
    the files written, theta_0 first (none into a `MemberCollector`).
    """
    device = resolve_device(device)  # an unusable device is refused before the data is read
    train = source_train_split(domain)
    return pretrain_on_samples(
        architecture,
        domain,
        train,
        load_split(domain, "val"),
        out_dir,
        epochs=epochs,
        interval=interval,
        seed=seed,
        config=config,
        batch_size=batch_size,
        device=device,
        progress=progress,
        stage_epochs=stage_epochs,
        lr=lr,
        draws=EpochDraws.of([len(train)], epoch_samples, seed),
        ema_decay=ema_decay,
    )


def source_train_split(domain: str) -> SampleSet:
    """What pre-merging draws `domain`'s epochs from: its whole train split."""
    if domain not in domain_names():
        raise UnknownNameError(f"unknown domain '{domain}' (known: {', '.join(domain_names())})")
    return load_split(domain, "train")


def pretrain_on_samples(
    architecture: str,
    domain: str,
    train: SampleSet,
    val: SampleSet | None,
    out_dir: str | Path | MemberCollector,
    *,
    epochs: int,
    interval: int,
    seed: int,
    config: dict[str, Any] | None = None,
    batch_size: int = 128,
    device: str | torch.device | None = None,
    progress: bool = True,
    stage_epochs: Mapping[str, int] | None = None,
    lr: float = 1e-3,
    draws: EpochDraws | None = None,
    lr_schedule: Mapping[str, Sequence[float]] | None = None,
    on_epoch: Callable[[str, int, float], None] | None = None,
    ema_decay: float | None = None,
) -> list[Path]:
    """Pre-merging on given train / val samples, labelled `domain` in the pool; each
    epoch on `draws`' samples of `train` (None: all of them).

    `lr_schedule` replays a run: every stage trains as many epochs as its list holds,
    epoch e at rate `lr_schedule[stage][e - 1]`, and its plateau schedule is not
    stepped (`epochs` and `stage_epochs` are then unused). A replay chooses nothing, so
    it may be given no `val`: no epoch is validated, and only the `interval`-th epochs
    are kept (with no val metrics); the states trained are the same either way.
    `on_epoch(stage, epoch, lr)` is told the rate each epoch trained at, after it.
    `ema_decay` (None: off) validates and keeps each stage's moving average of weights.
    """
    for name, value in (("epochs", epochs), ("interval", interval), ("batch_size", batch_size)):
        if value < 1:
            raise InvalidParameterError(f"{name} must be at least 1, not {value}")
    if ema_decay is not None:
        check_decay(ema_decay)  # before anything is written into the pool
    if val is None and lr_schedule is None:
        raise ValueError("only a replayed run (lr_schedule) can go without val")
    if len(train) == 0 or (val is not None and len(val) == 0):
        raise InvalidParameterError(
            f"domain '{domain}' has {len(train)} train and {0 if val is None else len(val)} "
            "val samples; pre-merging needs both"
        )
    if not domain or domain == SHARED_DOMAIN:
        raise InvalidParameterError(f"'{domain}' cannot name a source domain")
    theta0 = initial_checkpoint(architecture, config, seed)
    model = theta0.build_model()
    counts = (
        _stage_epochs(model, epochs, stage_epochs)
        if lr_schedule is None
        else _replayed_epochs(model, lr_schedule)
    )
    # Refuse a pool of another theta_0 before spending any time on training.
    theta0_path = None if isinstance(out_dir, MemberCollector) else write_theta0(out_dir, theta0)
    target = resolve_device(device)
    model.to(target)
    torch.manual_seed(seed)
    shuffler = np.random.default_rng([seed, 2])
    members: list[Checkpoint] = []
    best: dict[tuple[str, str], tuple[float, Checkpoint]] = {}
    if draws is not None and sum(draws.part_sizes) != len(train):
        raise ValueError(
            f"draws over {sum(draws.part_sizes)} samples for a train set of {len(train)}"
        )
    for stage_index, stage in enumerate(model.stages):
        final = stage == model.stages[-1]
        optimizer, scheduler = _optimiser(model, stage, lr)
        average = (
            None
            if ema_decay is None
            else WeightAverage(model, model.stage_parameters(stage), ema_decay)
        )
        bar = tqdm(
            range(1, counts[stage] + 1), desc=f"{domain} {stage}", disable=not progress, leave=True
        )
        # An earlier, frozen stage's output (or None): once per stage for val, and once
        # per train sample, the first time an epoch draws it.
        val_forecasts = (
            None
            if val is None
            else model.frozen_forecasts(
                val, stage, batch_size=batch_size, max_neighbors=None, device=target
            )
        )
        train_forecasts = _DrawnForecasts(model, stage, train, batch_size, target)
        for epoch in bar:
            if lr_schedule is not None:
                for group in optimizer.param_groups:
                    group["lr"] = lr_schedule[stage][epoch - 1]
            epoch_lr = float(optimizer.param_groups[0]["lr"])
            drawn = np.arange(len(train)) if draws is None else draws.indices(stage_index, epoch)
            epoch_train = train if len(drawn) == len(train) else train.subset(drawn)
            train_loss = _train_epoch(
                model,
                stage,
                epoch_train,
                batch_size,
                shuffler,
                optimizer,
                target,
                train_forecasts.of(drawn),
                average,
            )
            if on_epoch is not None:
                on_epoch(stage, epoch, epoch_lr)
            with nullcontext() if average is None else average.applied():
                if val is None:  # a replay: nothing to choose, nothing to validate
                    bar.set_postfix(loss=f"{train_loss:.4f}")
                    if epoch % interval == 0:
                        members.append(_snapshot(model, stage, theta0, domain, "epoch", epoch, {}))
                    continue
                val_loss = _mean_loss(model, stage, val, batch_size, target, val_forecasts)
                if lr_schedule is None:
                    scheduler.step(val_loss)
                if final:
                    metrics = evaluate(
                        model,
                        val,
                        batch_size=batch_size,
                        device=target,
                        neighbor_forecast=val_forecasts,
                    )
                    selections = BEST_SELECTIONS
                else:
                    metrics = {"ade": _stage_ade(model, stage, val, batch_size, target)}
                    selections = EARLIER_STAGE_SELECTIONS
                metrics["loss"] = val_loss
                bar.set_postfix(loss=f"{train_loss:.4f}", val_ade=f"{metrics['ade']:.3f}")
                for selection, key in selections.items():
                    if (stage, selection) not in best or metrics[key] < best[stage, selection][0]:
                        best[stage, selection] = (
                            metrics[key],
                            _snapshot(model, stage, theta0, domain, selection, epoch, metrics),
                        )
                if epoch % interval == 0:
                    members.append(_snapshot(model, stage, theta0, domain, "epoch", epoch, metrics))
        if average is not None:
            average.load_into_model()
    kept = [ckpt for _, ckpt in best.values()]
    made_with = run_conditions(target) | ({} if ema_decay is None else {"ema_decay": ema_decay})
    if isinstance(out_dir, MemberCollector):
        out_dir.members, out_dir.trained_with = kept + members, made_with
        return []
    assert theta0_path is not None
    written = add_members(out_dir, kept + members, trained_with=made_with)
    return [theta0_path, *written]


def _stage_epochs(
    model: Planner, epochs: int, stage_epochs: Mapping[str, int] | None
) -> dict[str, int]:
    counts = {stage: epochs for stage in model.stages}
    for stage, count in (stage_epochs or {}).items():
        if stage not in counts:
            raise UnknownNameError(
                f"unknown stage '{stage}' for '{model.architecture}' "
                f"(stages: {', '.join(model.stages)})"
            )
        if count < 1:
            raise InvalidParameterError(
                f"epochs of stage '{stage}' must be at least 1, not {count}"
            )
        counts[stage] = count
    return counts


def _replayed_epochs(model: Planner, lr_schedule: Mapping[str, Sequence[float]]) -> dict[str, int]:
    if set(lr_schedule) != set(model.stages) or not all(lr_schedule.values()):
        raise InvalidParameterError(
            f"a replayed run needs at least one epoch's rate for each stage of "
            f"'{model.architecture}' ({', '.join(model.stages)}), got {sorted(lr_schedule)}"
        )
    return {stage: len(lr_schedule[stage]) for stage in model.stages}


def _optimiser(
    model: Planner, stage: str, lr: float
) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.ReduceLROnPlateau]:
    """Adam over the stage's parameters; everything else is frozen for the stage."""
    trainable = set(model.stage_parameters(stage))
    params = []
    for name, param in model.named_parameters():
        param.requires_grad_(name in trainable)
        if name in trainable:
            params.append(param)
    optimizer = torch.optim.Adam(params, lr=lr)
    return optimizer, torch.optim.lr_scheduler.ReduceLROnPlateau(optimizer, factor=0.5, patience=2)


def _train_epoch(
    model: Planner,
    stage: str,
    train: SampleSet,
    batch_size: int,
    shuffler: np.random.Generator,
    optimizer: torch.optim.Optimizer,
    device: torch.device,
    forecasts: np.ndarray | None,
    average: WeightAverage | None,
) -> float:
    model.train()
    total = torch.zeros((), device=device)
    for batch in iterate_batches(
        train, batch_size, shuffle=True, generator=shuffler, neighbor_forecast=forecasts
    ):
        batch = batch.to(device)
        loss = model.loss(batch, stage)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if average is not None:
            average.update()
        # Accumulated on the device: one host sync per epoch, not per batch.
        total += loss.detach() * len(batch)
    return float(total) / len(train)


class _DrawnForecasts:
    """A frozen stage's forecasts of the train samples that epochs draw, each sample's
    computed once (the frozen part does not change during its stage)."""

    def __init__(
        self, model: Planner, stage: str, train: SampleSet, batch_size: int, device: torch.device
    ) -> None:
        self.model, self.stage, self.train = model, stage, train
        self.batch_size, self.device = batch_size, device
        self.done = np.zeros(len(train), dtype=bool)
        self.rows: np.ndarray | None = None  # (M, 12, 2) of the whole set once one is known

    def of(self, drawn: np.ndarray) -> np.ndarray | None:
        """The forecasts of the neighbour rows of the samples `drawn`, in their order."""
        missing = drawn[~self.done[drawn]]
        if len(missing):
            computed = self.model.frozen_forecasts(
                self.train.subset(missing),
                self.stage,
                batch_size=self.batch_size,
                max_neighbors=None,
                device=self.device,
            )
            if computed is None:
                return None
            if self.rows is None:
                self.rows = np.zeros(
                    (len(self.train.neighbor_past), *computed.shape[1:]), computed.dtype
                )
            self.rows[self.train.neighbor_rows(missing)] = computed
            self.done[missing] = True
        if self.rows is None:
            return None
        return (
            self.rows
            if len(drawn) == len(self.train)
            else self.rows[self.train.neighbor_rows(drawn)]
        )


def _mean_loss(
    model: Planner,
    stage: str,
    samples: SampleSet,
    batch_size: int,
    device: torch.device,
    forecasts: np.ndarray | None,
) -> float:
    model.eval()
    total = torch.zeros((), device=device)
    with torch.no_grad():
        for batch in iterate_batches(samples, batch_size, neighbor_forecast=forecasts):
            total += model.loss(batch.to(device), stage) * len(batch)
    return float(total) / len(samples)


def _stage_ade(
    model: Planner, stage: str, samples: SampleSet, batch_size: int, device: torch.device
) -> float:
    """Mean displacement of `stage`'s prediction over every valid predicted point."""
    model.eval()
    distance = torch.zeros((), device=device)
    points = torch.zeros((), device=device)
    with torch.no_grad():
        for batch in iterate_batches(samples, batch_size):
            prediction, target, mask = model.stage_prediction(batch.to(device), stage)
            weight = mask.to(prediction.dtype)
            distance += ((prediction - target).norm(dim=-1) * weight).sum()
            points += weight.sum()
    return float(distance / points.clamp_min(1.0))


def _snapshot(
    model: Planner,
    stage: str,
    theta0: Checkpoint,
    domain: str,
    selection: str,
    epoch: int,
    metrics: dict[str, float],
) -> Checkpoint:
    meta = CheckpointMeta(
        component=stage,
        domain=domain,
        selection=selection,
        epoch=epoch,
        metrics=dict(metrics),
        theta0_sha256=theta0.meta.theta0_sha256,
    )
    return Checkpoint.from_model(model, meta)
