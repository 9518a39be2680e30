"""`immp merge`: merge a checkpoint pool for a target domain into one self-describing model."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from tqdm import tqdm

from immp_core.checkpoints import SHARED_DOMAIN, Checkpoint, CheckpointMeta, save_checkpoint
from immp_core.data.domains import load_split, sources_for
from immp_core.device import resolve_device
from immp_core.errors import IncompatibleCheckpointsError, InvalidParameterError
from immp_core.evaluate import evaluate
from immp_core.merge import merge_methods, run_merge
from immp_core.pool import load_pool

# Flag -> method parameter; a flag left out leaves the method's own default.
_FLAG_PARAMETERS = {
    "granularity": "granularity",
    "epochs": "epochs",
    "finetune_epochs": "finetune_epochs",
    "lr": "lr",
    "seed": "seed",
    "batch_size": "batch_size",
    "max_neighbors": "max_neighbors",
}


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "merge",
        help="merge a checkpoint pool into one planner for a target domain",
        description="Reads the pool directory, selects on the target's validation split, "
        "and writes the merged model (selection 'merged', lineage in the header) to OUT.",
    )
    parser.add_argument("--pool", required=True, type=Path, help="pool directory")
    parser.add_argument("--target", required=True, help="target domain, e.g. thor")
    parser.add_argument("--method", default="immp", choices=merge_methods())
    parser.add_argument(
        "--granularity", choices=("model", "module", "parameter"), help="immp weight sharing"
    )
    parser.add_argument("--epochs", type=int, help="immp merge-weight epochs")
    parser.add_argument("--finetune-epochs", type=int, help="immp fine-tuning epochs afterwards")
    parser.add_argument("--lr", type=float, help="immp learning rate of the weights")
    parser.add_argument("--seed", type=int, help="seed of batch order")
    parser.add_argument("--batch-size", type=int)
    parser.add_argument("--max-neighbors", type=int, help="nearest neighbours kept per sample")
    parser.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=JSON",
        help="any other method parameter, e.g. k=0.2 or lambdas=[0.5,1] (repeatable)",
    )
    parser.add_argument("--domains", nargs="+", help="only pool members of these domains")
    parser.add_argument("--selections", nargs="+", help="only these selections (e.g. best_ade)")
    parser.add_argument("--device", default=None, help="cpu, cuda, cuda:1 (default: cuda if any)")
    parser.add_argument("--out", required=True, type=Path, help="output .safetensors file")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    params = _params(args)
    device = resolve_device(args.device)  # refused before any pool or data is read
    pool = load_pool(args.pool, domains=args.domains, selections=args.selections)
    allowed = set(sources_for(args.target))
    leaking = sorted({m.meta.domain for m in pool.members} - allowed - {SHARED_DOMAIN})
    if leaking:
        raise IncompatibleCheckpointsError(
            f"pool members of {leaking} were trained on data of target '{args.target}' "
            "(or are not its sources); filter them out with --domains"
        )
    train, val = load_split(args.target, "train"), load_split(args.target, "val")
    with tqdm(
        total=1000,
        desc=f"merge {args.method}",
        disable=args.no_progress,
        bar_format="{l_bar}{bar}| {elapsed}<{remaining}{postfix}",
    ) as bar:

        def progress(fraction: float, loss: float | None) -> None:
            bar.update(round(fraction * 1000) - bar.n)
            if loss is not None:
                bar.set_postfix(loss=f"{loss:.4f}", refresh=False)

        result = run_merge(
            args.method,
            pool.theta0,
            pool.members,
            train,
            val,
            params,
            progress=progress,
            device=device,
        )
    model = pool.theta0.build_model()
    model.load_state_dict(result.state)
    metrics = evaluate(model, val, device=device)
    meta = CheckpointMeta(
        component=model.stages[-1],
        domain=args.target,
        selection="merged",
        epoch=result.lineage["selected"].get("best_epoch"),
        metrics=metrics,
        theta0_sha256=pool.theta0_sha256,
        lineage=result.lineage,
    )
    merged = Checkpoint(pool.theta0.architecture, pool.theta0.config, meta, result.state)
    sha256 = save_checkpoint(args.out, merged)
    shown = ", ".join(f"{k}={v:.4g}" for k, v in metrics.items())
    # Stage by stage: a stage without its own checkpoints merges those its later ones carry.
    stages = ", ".join(
        f"{stage['stage']} {len(stage['members'])}{' carried' if stage['carried'] else ''}"
        for stage in result.lineage["stages"]
    )
    selected = result.lineage["selected"]
    if selected.get("finetune_refit_epochs"):
        # The refit trained on val: its val figures are not held out; the chosen state's were.
        shown += (
            f" (in-sample: the fine-tune was refit on train + val; held out, the state val "
            f"chose had ade={selected['finetune_val_ade']:.4g})"
        )
    print(
        f"{args.out}: {args.method} of {len(pool.members)} checkpoints ({stages}), "
        f"sha256 {sha256}; target val {shown}"
    )
    return 0


def _params(args: argparse.Namespace) -> dict[str, Any]:
    params = {
        name: getattr(args, flag)
        for flag, name in _FLAG_PARAMETERS.items()
        if getattr(args, flag) is not None
    }
    for item in args.param:
        name, sep, value = item.partition("=")
        if not sep:
            raise InvalidParameterError(f"--param: expected NAME=JSON, got '{item}'")
        try:
            params[name.strip()] = json.loads(value)
        except json.JSONDecodeError as exc:
            raise InvalidParameterError(f"--param {name}: value is not JSON: {exc}") from exc
    return params
