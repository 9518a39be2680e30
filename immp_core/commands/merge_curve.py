"""`immp merge-curve`: IMMP's merge on every target split as its weights train (a diagnosis).

Trains the merge weights of a pool for each number of epochs asked (`keep="last"`: val
decides nothing) and prints each state's plan ADE on the target's train, val and test
splits beside constant velocity, with the change against the start (`--merge-init`) and its
agent-clustered standard error; writes merge_curve.json and merge_curve.png to --out.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from tqdm import tqdm

from immp_core.commands.merge_options import add_merge_weight_options
from immp_core.data.domains import load_split, sources_for
from immp_core.device import resolve_device
from immp_core.errors import InvalidParameterError
from immp_core.experiment.budget import Budget
from immp_core.experiment.merge_curve import (
    SPLITS,
    CurvePoint,
    constant_velocity_ade,
    curve_payload,
    merge_curve,
)
from immp_core.experiment.plots import plot_merge_curve
from immp_core.experiment.runner import merge_pool

DEFAULT_EPOCHS = "0,1,2,3,4,6,8,12"


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "merge-curve", help="IMMP's merge on target train, val and test, epoch by epoch"
    )
    parser.add_argument("--target", required=True, help="a shipped target domain, e.g. thor")
    parser.add_argument("--pool-dir", type=Path, required=True, help="the target's pool")
    parser.add_argument(
        "--epochs", default=DEFAULT_EPOCHS, help=f"merge-weight epochs to score ({DEFAULT_EPOCHS})"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of batch order")
    add_merge_weight_options(parser)
    parser.add_argument("--out", type=Path, required=True, help="folder for the json and png")
    parser.add_argument("--device", default=None, help="cpu, cuda, cuda:1 (default: cuda if any)")
    parser.set_defaults(handler=curve)


def curve(args: argparse.Namespace) -> int:
    epochs = _epoch_counts(args.epochs)
    budget = Budget(merge_lr=args.merge_lr, merge_init=args.merge_init)
    pool = merge_pool(args.pool_dir, sources_for(args.target), budget)
    if not pool.members:
        raise InvalidParameterError(f"--pool-dir: {args.pool_dir} holds no member for the target")
    splits = {name: load_split(args.target, name) for name in SPLITS}
    floor = constant_velocity_ade(splits)
    header = "epochs  " + "  ".join(f"{name:>28s}" for name in SPLITS)
    print("constant velocity  " + "  ".join(f"{name} {floor[name]:.4f}" for name in SPLITS))
    print(header)
    bar = tqdm(total=len(set(epochs) | {0}), desc="merges", unit="merge", leave=False)

    def show(point: CurvePoint) -> None:
        cells = []
        for name in SPLITS:
            score = point.scores[name]
            cells.append(
                f"{score.ade:.4f} ({score.change:+.4f} ± {score.change_standard_error:.4f})"
            )
        bar.update(1)
        tqdm.write(f"{point.epochs:6d}  " + "  ".join(f"{cell:>28s}" for cell in cells))

    points = merge_curve(
        pool,
        splits,
        budget,
        epochs,
        seed=args.seed,
        device=resolve_device(args.device),
        on_point=show,
    )
    bar.close()
    args.out.mkdir(parents=True, exist_ok=True)
    payload = {
        "target": args.target,
        "architecture": pool.theta0.architecture,
        "merge_lr": budget.merge_lr_for(pool.theta0.architecture),
        "seed": args.seed,
        **curve_payload(points, floor),
    }
    (args.out / "merge_curve.json").write_text(json.dumps(payload, indent=1))
    plot_merge_curve(
        payload,
        args.out / "merge_curve.png",
        f"IMMP merge weights trained, {args.target} / {pool.theta0.architecture}",
    )
    print(f"wrote {args.out / 'merge_curve.json'} and merge_curve.png")
    return 0


def _epoch_counts(text: str) -> list[int]:
    """`--epochs` as integers of at least 0, or an error naming the flag."""
    try:
        counts = [int(value) for value in text.split(",")]
    except ValueError:
        counts = [-1]
    if min(counts) < 0:
        raise InvalidParameterError(
            f"--epochs: {text!r} is not a comma-separated list of integers of at least 0"
        )
    return counts
