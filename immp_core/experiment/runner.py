"""Run every method of Table 1 for one target and backbone, over seeds, on the target TEST split.

By default the checkpoint pool is built once per target (seed 0, the shared theta_0) and
reused by every seed and method; it is never rebuilt when it already holds a source, and
each seed's Domain Generalization model is kept beside it for a rerun to load.
Seeds vary batch order and what trains from theta_0 (target only, DG, DA, merges,
fine-tunes). With `pool_per_seed` each seed builds its own pool under its own seed (its
theta_0, source subsets and pre-merging), so the spread over seeds includes the pool's.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch
from torch import nn

from immp_core.baselines.constant_velocity import constant_velocity_plan
from immp_core.checkpoints import Checkpoint
from immp_core.data.batch import iterate_batches
from immp_core.data.domains import load_domain, sources_for
from immp_core.device import resolve_device
from immp_core.errors import IncompatibleCheckpointsError
from immp_core.evaluate import PlanFunction, evaluate
from immp_core.experiment import training_baselines
from immp_core.experiment.budget import POOL_SEED, Budget
from immp_core.experiment.ranking import zero_shot_val_ade
from immp_core.merge import run_merge
from immp_core.merge.compatibility import member_labels
from immp_core.merge.ensemble import ensemble_avg, ensemble_wta
from immp_core.models.base import Planner
from immp_core.models.registry import architecture_class
from immp_core.pool import Pool, load_pool, read_manifest, write_theta0
from immp_core.pretrain import initial_checkpoint
from immp_core.processes import map_in_processes
from immp_core.source_pretraining import pretrain_domains

# Table rows in the paper's order: (key, label).
METHODS = (
    ("constant_velocity", "Constant velocity"),
    ("domain_generalization", "Domain Generalization"),
    ("domain_adaptation", "Domain Adaptation"),
    ("target_only", "Target only"),
    ("ensemble_wta", "Ensemble-WTA"),
    ("ensemble_avg", "Ensemble-AVG"),
    ("average", "Averaging"),
    ("task_arithmetic", "Task Arithmetic"),
    ("ties", "TIES"),
    ("immp", "IMMP"),
    ("immp_finetune", "IMMP + Finetune"),
)


@dataclass
class MethodRun:
    """One method, one seed: its test metrics, inference cost and wall time."""

    method: str
    label: str
    seed: int
    metrics: dict[str, float]
    cost: int
    seconds: float
    weights: dict[str, dict[str, float]] | None = None
    # What the row chose on target val (IMMP's epoch, a fine-tune's rate and whether it was
    # kept, a lambda); None for rows that choose nothing there.
    choices: dict[str, Any] | None = None


@dataclass
class ExperimentResult:
    target: str
    architecture: str
    seeds: list[int]  # the seeds whose every method has run
    sources: list[str]
    pool_members: list[str]
    budget: Budget
    runs: list[MethodRun] = field(default_factory=list)
    pool_seconds: float = 0.0
    pool_seeds: list[int] = field(default_factory=lambda: [POOL_SEED])
    config: dict[str, Any] = field(default_factory=dict)  # the backbone's, from theta_0
    plans: dict[str, torch.Tensor] = field(default_factory=dict)  # seed 0 test plans
    # Each source's best-ADE checkpoint on the target VAL split (the paper's Fig. 3): of
    # the first seed's pool, and per seed (they differ only with a pool per seed).
    source_val_ade: dict[str, float] = field(default_factory=dict)
    source_val_ade_per_seed: dict[int, dict[str, float]] = field(default_factory=dict)


def build_pool(
    architecture: str,
    target: str,
    pool_dir: Path,
    budget: Budget,
    device: torch.device,
    config: dict[str, Any] | None = None,
    pool_seed: int = POOL_SEED,
    jobs: int = 1,
) -> float:
    """Pre-merge every source of `target` that the pool does not hold yet, `jobs` at a
    time (`pretrain_domains`); seconds spent.

    A pool built under another config, architecture or seed is refused up front rather
    than reused: its theta_0 differs from the one this experiment would start from.
    """
    start = time.perf_counter()
    write_theta0(pool_dir, initial_checkpoint(architecture, config, seed=pool_seed))
    entries = read_manifest(pool_dir)["entries"]
    held = {entry["domain"] for entry in entries}
    stages = architecture_class(architecture).stages
    for source in sorted(held & set(sources_for(target))):
        # Before pre-merging kept forecaster checkpoints, a pool held planner ones only
        # (and its manifest named no components).
        components = {e.get("component", stages[-1]) for e in entries if e["domain"] == source}
        missing = [stage for stage in stages if stage not in components]
        if missing:
            raise IncompatibleCheckpointsError(
                f"pool {pool_dir} holds no {'/'.join(missing)} checkpoints of '{source}' "
                "(made before pre-merging kept them): rebuild it in a new --pool-dir"
            )
    pretrain_domains(
        architecture,
        [source for source in sources_for(target) if source not in held],
        pool_dir,
        jobs=jobs,
        epochs=budget.pretrain_epochs,
        interval=budget.pool_interval(architecture),
        seed=pool_seed,
        config=config,
        batch_size=budget.batch_size,
        epoch_samples=budget.epoch_samples,
        device=device,
    )
    return time.perf_counter() - start


def merge_pool(pool_dir: Path, sources: Sequence[str], budget: Budget) -> Pool:
    """The members the merges use: the budget's planner selections and forecaster ones."""
    planners = load_pool(pool_dir, domains=sources, selections=budget.pool_selections())
    forecasters = load_pool(pool_dir, domains=sources, selections=budget.forecaster_selections())
    # Merged stage by stage (merge/stages.py): each stage over its own checkpoints.
    return Pool(
        planners.theta0, planners.last_stage_members() + forecasters.earlier_stage_members()
    )


@dataclass
class SeedPool:
    """What one pool gives the seeds that use it."""

    seed: int  # the seed it was built under
    pool: Pool  # the members the merges use
    per_source_best: list[Checkpoint]  # each source's best-ADE planner (ensembles, Fig. 3)
    source_val_ade: dict[str, float]
    directory: Path | None = None  # where it lies (Domain Generalization is kept beside it)


def _seed_pool(
    architecture: str,
    target: str,
    directory: Path,
    pool_seed: int,
    *,
    build: bool,
    budget: Budget,
    device: torch.device,
    config: dict[str, Any] | None,
    splits: dict[str, Any],
    jobs: int = 1,
) -> tuple[SeedPool, float]:
    """The pool in `directory` as the seeds use it (pre-merged first if `build`, `jobs`
    sources at a time); seconds spent pre-merging."""
    sources = sources_for(target)
    seconds = (
        build_pool(architecture, target, directory, budget, device, config, pool_seed, jobs)
        if build
        else 0.0
    )
    best = load_pool(directory, domains=sources, selections=["best_ade"]).last_stage_members()
    seed_pool = SeedPool(
        pool_seed,
        merge_pool(directory, sources, budget),
        best,
        zero_shot_val_ade(best, splits, device),
        directory,
    )
    return seed_pool, seconds


@dataclass
class SeedOutcome:
    """Everything one seed adds to the result."""

    seed: int
    pool_seed: int
    runs: list[MethodRun]
    plans: dict[str, torch.Tensor]  # test plans, for the first seed only
    source_val_ade: dict[str, float]
    pool_seconds: float = 0.0


class _Recorder:
    """Scores each row on the target test split as the seed produces it (`Recorder`)."""

    def __init__(self, name: str, test: Any, device: torch.device, *, keep_plans: bool) -> None:
        self.name, self.test, self.device, self.keep_plans = name, test, device, keep_plans
        self.runs: list[MethodRun] = []
        self.plans: dict[str, torch.Tensor] = {}

    def __call__(
        self,
        key: str,
        label: str,
        seed: int,
        model: nn.Module | PlanFunction,
        cost: int,
        started: float,
        weights: dict[str, dict[str, float]] | None = None,
        choices: dict[str, Any] | None = None,
    ) -> None:
        metrics = evaluate(model, self.test, device=self.device)
        seconds = time.perf_counter() - started
        self.runs.append(MethodRun(key, label, seed, metrics, cost, seconds, weights, choices))
        print(
            f"[{self.name} seed {seed}] {label:<28} ADE {metrics['ade']:.4f} "
            f"FDE {metrics['fde']:.4f} CR {metrics['cr']:.2e} MR {metrics['mr']:.3f}",
            flush=True,
        )
        if self.keep_plans:
            self.plans[label] = _test_plans(model, self.test, self.device)


@dataclass(frozen=True)
class SeedTask:
    """One seed for a worker process: what it needs to load its pool and run every row."""

    target: str
    architecture: str
    seed: int
    pool_dir: Path
    pool_seed: int
    build_pool: bool  # a pool of its own (a pool per seed); a shared one is built already
    budget: Budget
    granularities: tuple[str, ...]
    config: dict[str, Any] | None
    device: str | None
    keep_plans: bool


def _seed_in_process(task: SeedTask) -> SeedOutcome:
    """`SeedTask` in a worker: load (or build) its pool, run the seed, hand back its rows."""
    device = resolve_device(task.device)
    splits = load_domain(task.target)
    seed_pool, seconds = _seed_pool(
        task.architecture,
        task.target,
        task.pool_dir,
        task.pool_seed,
        build=task.build_pool,
        budget=task.budget,
        device=device,
        config=task.config,
        splits=splits,
    )
    return _seed_outcome(task, seed_pool, splits, device, seconds)


def _seed_outcome(
    task: SeedTask,
    seed_pool: SeedPool,
    splits: dict[str, Any],
    device: torch.device,
    pool_seconds: float,
) -> SeedOutcome:
    """Every row of `task`'s seed on `seed_pool`, in this process."""
    name = f"{task.target}/{task.architecture}"
    record = _Recorder(name, splits["test"], device, keep_plans=task.keep_plans)
    sources = sources_for(task.target)
    _run_seed(
        task.seed, seed_pool, splits, sources, task.budget, task.granularities, device, record
    )
    return SeedOutcome(
        task.seed, seed_pool.seed, record.runs, record.plans, seed_pool.source_val_ade, pool_seconds
    )


def run_experiment(
    target: str,
    architecture: str,
    seeds: Sequence[int],
    pool_dir: Path,
    *,
    budget: Budget,
    granularities: Sequence[str] = ("module",),
    config: dict[str, Any] | None = None,
    device: str | None = None,
    pool_per_seed: bool = False,
    jobs: int = 1,
    on_seed_done: Callable[[ExperimentResult], None] | None = None,
) -> ExperimentResult:
    """Every method of `METHODS` (+ IMMP at extra granularities) for each seed.

    `pool_per_seed` builds (or reuses) the pool of seed s in `pool_dir/seed-s` under seed
    s; otherwise every seed shares the pool in `pool_dir`, built under `POOL_SEED`.
    With `jobs` > 1 the seeds run in that many worker processes at once, the torch
    threads shared out between them (`immp_core.processes`); the shared pool (or the
    first seed's) is pre-merged first, here, `jobs` sources at a time, and any other
    seed's own pool by its seed's worker. Each seed computes what it
    would alone at the same thread count.
    `result.seeds` lists the seeds done so far; `on_seed_done` sees the result after
    each one (the command writes its folder then, so a run cut short keeps its seeds).
    """
    target_device = resolve_device(device)
    # The rate IMMP will use, so the reports say it even when the backbone chose it.
    budget = replace(budget, merge_lr=budget.merge_lr_for(architecture))
    splits = load_domain(target)
    pools: dict[int, SeedPool] = {}

    def directory_of(pool_seed: int) -> Path:
        return pool_dir / f"seed-{pool_seed}" if pool_per_seed else pool_dir

    def pool_for(seed: int) -> tuple[SeedPool, float]:
        pool_seed = seed if pool_per_seed else POOL_SEED
        if pool_seed in pools:
            return pools[pool_seed], 0.0
        pools[pool_seed], seconds = _seed_pool(
            architecture,
            target,
            directory_of(pool_seed),
            pool_seed,
            build=True,
            budget=budget,
            device=target_device,
            config=config,
            splits=splits,
            jobs=jobs,  # before any seed runs: the cores are the pool's
        )
        return pools[pool_seed], seconds

    first, first_seconds = pool_for(seeds[0])
    result = ExperimentResult(
        target,
        architecture,
        [],
        sources_for(target),
        member_labels(first.pool.members),
        budget,
        pool_seconds=first_seconds,
        pool_seeds=[],
        config=dict(first.pool.theta0.config),
        source_val_ade=first.source_val_ade,
    )

    def absorb(outcome: SeedOutcome) -> None:
        result.runs = sorted([*result.runs, *outcome.runs], key=lambda r: seeds.index(r.seed))
        if outcome.seed == seeds[0]:
            result.plans = outcome.plans
        result.source_val_ade_per_seed[outcome.seed] = outcome.source_val_ade
        result.seeds = sorted([*result.seeds, outcome.seed], key=seeds.index)
        result.pool_seeds = sorted({*result.pool_seeds, outcome.pool_seed})
        result.pool_seconds += outcome.pool_seconds
        if on_seed_done is not None:
            on_seed_done(result)

    tasks = [
        SeedTask(
            target,
            architecture,
            seed,
            directory_of(seed if pool_per_seed else POOL_SEED),
            seed if pool_per_seed else POOL_SEED,
            pool_per_seed and seed != seeds[0],
            budget,
            tuple(granularities),
            config,
            device,
            seed == seeds[0],
        )
        for seed in seeds
    ]
    if jobs == 1:
        for task in tasks:
            seed_pool, seconds = pool_for(task.seed)  # 0 s for a pool built or loaded before
            absorb(_seed_outcome(task, seed_pool, splits, target_device, seconds))
        return result
    for outcome in map_in_processes(_seed_in_process, tasks, jobs):
        absorb(outcome)
    return result


Recorder = Callable[..., None]


def _run_seed(
    seed: int,
    seed_pool: SeedPool,
    splits: dict[str, Any],
    sources: list[str],
    budget: Budget,
    granularities: Sequence[str],
    device: torch.device,
    record: Recorder,
) -> None:
    train, val = splits["train"], splits["val"]
    pool, per_source_best = seed_pool.pool, seed_pool.per_source_best
    now = time.perf_counter
    started = now()
    record("constant_velocity", "Constant velocity", seed, constant_velocity_plan, 1, started)

    started = now()
    generalized = training_baselines.domain_generalization(
        pool.theta0,
        sources,
        seed=seed,
        pool_seed=seed_pool.seed,
        budget=budget,
        device=device,
        pool_dir=seed_pool.directory,
    )
    record("domain_generalization", "Domain Generalization", seed, generalized, 1, started)
    started = now()
    adapted, choice = training_baselines.finetuned_on_target(
        generalized, train, val, seed=seed, budget=budget, device=device
    )
    record(
        "domain_adaptation",
        "Domain Adaptation",
        seed,
        adapted,
        1,
        started,
        choices={"finetune": choice.summary()},
    )
    started = now()
    alone = training_baselines.target_only(
        pool.theta0, train, val, seed=seed, budget=budget, device=device
    )
    record("target_only", "Target only", seed, alone, 1, started)

    started = now()
    wta = ensemble_wta(per_source_best, val, device=device)
    record("ensemble_wta", "Ensemble-WTA", seed, wta.model, wta.inference_cost, started)
    started = now()
    avg = ensemble_avg(per_source_best)
    record("ensemble_avg", "Ensemble-AVG", seed, avg.model, avg.inference_cost, started)

    common = {"seed": seed}
    for method, label in (
        ("average", "Averaging"),
        ("task_arithmetic", "Task Arithmetic"),
        ("ties", "TIES"),
    ):
        started = now()
        params = {**budget.merge_params(method, pool.theta0.architecture), **common}
        merged = run_merge(method, pool.theta0, pool.members, train, val, params, device=device)
        chosen = merged.lineage["selected"] or None
        record(method, label, seed, _model_with(pool, merged.state), 1, started, choices=chosen)

    for granularity in granularities:
        started = now()
        merged = run_merge(
            "immp",
            pool.theta0,
            pool.members,
            train,
            val,
            {
                **budget.merge_params("immp", pool.theta0.architecture),
                **common,
                "granularity": granularity,
                # IMMP + Finetune is its own row below, fine-tuned from this merge.
                "finetune_epochs": 0,
            },
            device=device,
        )
        suffix = "" if granularity == "module" else f" ({granularity}-level)"
        model = _model_with(pool, merged.state)
        record(
            "immp" if not suffix else f"immp_{granularity}",
            f"IMMP{suffix}",
            seed,
            model,
            1,
            started,
            merged.weights,
            merged.lineage["selected"],
        )
        if granularity != "module":
            continue
        started = now()
        model, choice = training_baselines.finetuned_on_target(
            model, train, val, seed=seed, budget=budget, device=device
        )
        record(
            "immp_finetune",
            "IMMP + Finetune",
            seed,
            model,
            1,
            started,
            choices={"finetune": choice.summary()},
        )


def _model_with(pool: Pool, state: dict[str, torch.Tensor]) -> Planner:
    model = pool.theta0.build_model()
    model.load_state_dict(state)
    return model


def _test_plans(model: nn.Module | PlanFunction, test: Any, device: torch.device) -> torch.Tensor:
    """Plans for every test sample (for the picture of sample plans)."""
    if isinstance(model, nn.Module):
        model.eval()
    with torch.no_grad():
        return torch.cat([model(b.to(device)).cpu() for b in iterate_batches(test, 256)])
