"""`immp experiment`: the paper's Table 1 for one target and backbone, written to a folder."""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

from immp_core.commands.merge_options import add_merge_weight_options
from immp_core.data.domains import load_split
from immp_core.experiment.budget import FORECASTER_POOLS, POOL_COMPOSITIONS, Budget
from immp_core.experiment.plots import plot_immp_ranking, plot_sample_plans, plot_weight_heatmap
from immp_core.experiment.report import source_rankings, write_reports
from immp_core.experiment.runner import ExperimentResult, run_experiment
from immp_core.losses import IMITATION_LOSSES
from immp_core.merge.learned import KEEP_CHOICES
from immp_core.merge.task_vectors import GRANULARITIES
from immp_core.models.registry import architecture_class


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("experiment", help="run every Table 1 method on a target")
    parser.add_argument("--target", required=True)
    parser.add_argument("--arch", required=True)
    parser.add_argument("--seeds", type=int, default=3, help="number of seeds (0, 1, ...)")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--pool-dir", type=Path, help="pool to build or reuse (default OUT/pool)")
    parser.add_argument(
        "--granularity",
        action="append",
        choices=GRANULARITIES,
        help="extra IMMP granularities to run besides 'module' (ablation)",
    )
    parser.add_argument(
        "--pool",
        choices=POOL_COMPOSITIONS,
        default=Budget.pool,
        help="pool composition the merges use (ablation)",
    )
    parser.add_argument(
        "--forecaster-pool",
        choices=FORECASTER_POOLS,
        default=Budget.forecaster_pool,
        help="GameTheoretic forecaster checkpoints the merges use (Table 3 ablation): "
        "best_ade is (P), best_ade_epochs is (F,P)",
    )
    defaults = Budget()
    for name in (
        "pretrain_epochs",
        "interval",
        "epoch_samples",
        "target_epochs",
        "merge_epochs",
        "finetune_epochs",
        "patience",
        "batch_size",
    ):
        parser.add_argument(
            f"--{name.replace('_', '-')}", type=int, default=getattr(defaults, name)
        )
    add_merge_weight_options(parser)
    parser.add_argument(
        "--merge-keep",
        choices=KEEP_CHOICES,
        default=defaults.merge_keep,
        help="IMMP weights kept: best on target val (early stopping) or last (every epoch at "
        "the constant rate, Alg. 1 as written)",
    )
    parser.add_argument(
        "--finetune-lr",
        type=float,
        default=defaults.finetune_lr,
        help="fine-tune rate of IMMP + Finetune and Domain Adaptation (default: each of "
        "1e-3, 3e-4, 1e-4 from the same start, the best on target val kept)",
    )
    parser.add_argument(
        "--finetune-blend",
        type=float,
        default=defaults.finetune_blend,
        help="share of the fine-tune's change judged on val and served, IMMP + Finetune and "
        "Domain Adaptation alike (1: the fine-tune; 0.5: the midpoint of its start and the "
        "fine-tune, WiSE-FT)",
    )
    parser.add_argument(
        "--imitation-loss",
        choices=sorted(IMITATION_LOSSES),
        default="displacement",
        help="the backbone's imitation term (ablation: 'mse' is the reference's)",
    )
    parser.add_argument(
        "--pool-per-seed",
        action="store_true",
        help="build a pool per seed under that seed (POOL_DIR/seed-S), so the spread "
        "includes the pool's; default: one pool (seed 0) shared by every seed",
    )
    parser.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="seeds run at once, each in a process of its own with its share of the torch "
        "threads (default 1: one seed after another); a seed computes what it would alone "
        "at the same thread count",
    )
    parser.add_argument("--device", default=None, help="cpu, cuda, cuda:1 (default: cuda if any)")
    parser.set_defaults(handler=experiment)


def experiment(args: argparse.Namespace) -> int:
    started = time.perf_counter()
    budget = Budget(
        pretrain_epochs=args.pretrain_epochs,
        interval=args.interval,
        epoch_samples=args.epoch_samples,
        target_epochs=args.target_epochs,
        merge_epochs=args.merge_epochs,
        finetune_epochs=args.finetune_epochs,
        patience=args.patience,
        batch_size=args.batch_size,
        merge_lr=args.merge_lr,
        merge_keep=args.merge_keep,
        merge_init=args.merge_init,
        finetune_lr=args.finetune_lr,
        finetune_blend=args.finetune_blend,
        pool=args.pool,
        forecaster_pool=args.forecaster_pool,
    )
    if args.seeds < 1:
        print("immp: error: --seeds must be at least 1", file=sys.stderr)
        return 2
    if args.jobs < 1:
        print("immp: error: --jobs must be at least 1", file=sys.stderr)
        return 2
    if not 0.0 <= args.finetune_blend <= 1.0:
        print("immp: error: --finetune-blend must lie in [0, 1]", file=sys.stderr)
        return 2
    granularities = ["module", *[g for g in (args.granularity or []) if g != "module"]]
    command = "immp " + shlex.join(sys.argv[1:])

    def write_folder(result: ExperimentResult) -> None:
        write_reports(
            result,
            args.out,
            command=command,
            wall_seconds=time.perf_counter() - started,
            seeds_planned=args.seeds,
        )
        _plot(result, args)

    run_experiment(
        args.target,
        args.arch,
        list(range(args.seeds)),
        args.pool_dir or args.out / "pool",
        budget=budget,
        granularities=granularities,
        config={"imitation_loss": args.imitation_loss},
        device=args.device,
        pool_per_seed=args.pool_per_seed,
        jobs=args.jobs,
        on_seed_done=write_folder,
    )
    print((args.out / "results.md").read_text())
    return 0


def _plot(result: ExperimentResult, args: argparse.Namespace) -> None:
    """The folder's figures: seed 0's weights and test plans, the ranking of every seed."""
    immp_runs = [run for run in result.runs if run.method == "immp"]
    title = f"{args.target} / {args.arch}"
    if immp_runs and immp_runs[0].weights:
        plot_weight_heatmap(
            immp_runs[0].weights,
            args.out / "weights.png",
            f"IMMP merge weights, {title} (seed 0)",
            last_stage=architecture_class(args.arch).stages[-1],
        )
    plot_immp_ranking(
        source_rankings(result.runs, result.source_val_ade_per_seed, args.arch),
        args.out / "ranking.png",
        f"IMMP sources, {title}",
    )
    chosen = ("Constant velocity", "Target only", "Ensemble-WTA", "IMMP", "IMMP + Finetune")
    plot_sample_plans(
        load_split(args.target, "test"),
        {label: plan.numpy() for label, plan in result.plans.items() if label in chosen},
        args.out / "plans.png",
        f"{title}: test plans (seed 0)",
    )
