"""`immp pretrain`: train source domains from the shared theta_0 into a checkpoint pool.

Its defaults are the experiment budget's, so `immp pretrain --all-sources-for T` builds
the very pool `immp experiment --target T` would (and reuses).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from immp_core.errors import InvalidParameterError
from immp_core.experiment.budget import POOL_SEED, Budget
from immp_core.models.registry import architecture_class
from immp_core.pretrain import pretrain_domain
from immp_core.source_pretraining import pretrain_sources


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "pretrain",
        help="pre-merging: train per-domain checkpoints from one theta_0 into a pool",
        description="Writes theta_0, best_ade/fde/cr/mr and every INTERVAL-th epoch of each "
        "domain into the pool directory OUT, with a manifest.json.",
    )
    parser.add_argument("--arch", required=True, help="backbone architecture, e.g. gametheoretic")
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--domain", help="one source domain, e.g. ethucy-wo-zara2")
    which.add_argument(
        "--all-sources-for", metavar="TARGET", help="every source domain of TARGET (e.g. thor)"
    )
    parser.add_argument("--out", required=True, type=Path, help="pool directory")
    budget = Budget()
    parser.add_argument(
        "--epochs",
        type=int,
        default=budget.pretrain_epochs,
        help=f"epochs of every stage (default: the budget's {budget.pretrain_epochs})",
    )
    parser.add_argument(
        "--stage-epochs",
        action="append",
        default=[],
        metavar="STAGE=N",
        help="epochs of one stage, overriding --epochs (repeatable)",
    )
    parser.add_argument(
        "--interval",
        type=int,
        default=None,
        help="keep every C-th epoch (default: the budget's for the backbone: "
        f"{budget.interval}, or the backbone's own where smaller: DTPP 1)",
    )
    parser.add_argument(
        "--seed", type=int, default=POOL_SEED, help="seed of theta_0 and of training"
    )
    parser.add_argument("--batch-size", type=int, default=budget.batch_size)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument(
        "--epoch-samples",
        type=int,
        default=budget.epoch_samples,
        help="samples each epoch draws afresh from the whole train split (default: the "
        f"budget's {budget.epoch_samples}; a number above a split's size takes all of it)",
    )
    parser.add_argument(
        "--ema-decay",
        type=float,
        default=None,
        help="validate and keep each stage's exponential moving average of weights, with "
        "this decay per step, e.g. 0.995 (default: off, the last step's weights)",
    )
    parser.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="with --all-sources-for: domains pre-merged at once, each in a process of its own "
        "with its share of the torch threads (default 1: one after another)",
    )
    parser.add_argument("--device", default=None, help="cpu, cuda, cuda:1 (default: cuda if any)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    # An unknown name fails here, before any data is built.
    architecture_class(args.arch)
    if args.jobs < 1:
        raise InvalidParameterError(f"--jobs must be at least 1, not {args.jobs}")
    options = {
        "epochs": args.epochs,
        "interval": Budget().pool_interval(args.arch) if args.interval is None else args.interval,
        "seed": args.seed,
        "batch_size": args.batch_size,
        "lr": args.lr,
        "epoch_samples": args.epoch_samples,
        "device": args.device,
        "progress": not args.no_progress,
        "stage_epochs": _stage_epochs(args.stage_epochs),
        "ema_decay": args.ema_decay,
    }
    if args.domain is not None:
        written = {args.domain: pretrain_domain(args.arch, args.domain, args.out, **options)}
    else:
        written = pretrain_sources(
            args.arch, args.all_sources_for, args.out, jobs=args.jobs, **options
        )
    for domain, paths in written.items():
        print(f"{domain}: {len(paths)} files in {args.out}")
    return 0


def _stage_epochs(values: list[str]) -> dict[str, int]:
    parsed = {}
    for value in values:
        stage, sep, count = value.partition("=")
        if not sep or not count.strip().isdigit():
            raise InvalidParameterError(f"--stage-epochs: expected STAGE=N, got '{value}'")
        parsed[stage.strip()] = int(count)
    return parsed
