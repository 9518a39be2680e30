"""`immp source-ablation`: what each source is worth to IMMP's merge, and whether the
learned weights know it (immp_core/experiment/source_ablation.py).

Merges the pool, then the pool less each source in turn (no fine-tune), scores each on the
target's val and test splits, and writes source_ablation.json and source_ablation.png to
--out.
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
from immp_core.experiment.plots import plot_source_ablation
from immp_core.experiment.ranking import rho_text, zero_shot_val_ade
from immp_core.experiment.runner import merge_pool
from immp_core.experiment.source_ablation import SPLITS, source_ablation
from immp_core.pool import load_pool


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "source-ablation", help="IMMP's merge without each source in turn: what each is worth"
    )
    parser.add_argument("--target", required=True, help="a shipped target domain, e.g. thor")
    parser.add_argument("--pool-dir", type=Path, required=True, help="the target's pool")
    parser.add_argument("--seed", type=int, default=0, help="seed of batch order")
    parser.add_argument(
        "--merge-epochs",
        type=int,
        default=Budget.merge_epochs,
        help=f"IMMP weight epochs of each merge (default: the budget's {Budget.merge_epochs})",
    )
    add_merge_weight_options(parser)
    parser.add_argument("--out", type=Path, required=True, help="folder for the json and png")
    parser.add_argument("--device", default=None, help="cpu, cuda, cuda:1 (default: cuda if any)")
    parser.set_defaults(handler=ablation)


def ablation(args: argparse.Namespace) -> int:
    if args.merge_epochs < 0:
        raise InvalidParameterError(f"--merge-epochs must be at least 0, got {args.merge_epochs}")
    budget = Budget(
        merge_epochs=args.merge_epochs, merge_lr=args.merge_lr, merge_init=args.merge_init
    )
    pool = merge_pool(args.pool_dir, sources_for(args.target), budget)
    sources = sorted({m.meta.domain for m in pool.members})
    if len(sources) < 2:
        raise InvalidParameterError(
            f"--pool-dir: {args.pool_dir} holds {len(sources)} source(s) of '{args.target}'; "
            "an ablation needs 2"
        )
    device = resolve_device(args.device)
    splits = {name: load_split(args.target, name) for name in ("train", *SPLITS)}
    best = load_pool(args.pool_dir, domains=sources, selections=["best_ade"]).last_stage_members()
    zero_shot = zero_shot_val_ade(best, splits, device)
    bar = tqdm(total=len(sources) + 1, desc="merges", unit="merge", leave=False)

    def show(left_out: str | None, scores: dict[str, float]) -> None:
        bar.update(1)
        name = "every source" if left_out is None else f"without {left_out}"
        tqdm.write(f"{name:32s} val {scores['val']:.4f}  test {scores['test']:.4f}")

    payload = source_ablation(
        pool, splits, budget, zero_shot, seed=args.seed, device=device, on_merge=show
    )
    bar.close()
    header = f"{'source':24s} {'worth val':>10s} {'worth test':>11s} {'Σw':>7s}"
    print(f"{header} {'w per member':>13s} {'zero-shot val':>14s}")
    for source in sorted(payload["sources"], key=lambda s: -payload["worth"]["val"][s]):
        print(
            f"{source:24s} {payload['worth']['val'][source]:+10.4f} "
            f"{payload['worth']['test'][source]:+11.4f} "
            f"{payload['total_weight'].get(source, 0.0):7.3f} "
            f"{payload['weight_per_member'].get(source, 0.0):13.3f} "
            f"{payload['zero_shot_val_ade'].get(source, float('nan')):14.4f}"
        )
    print(
        "Spearman rho against the worth on val: summed weight "
        f"{rho_text(payload['weight_vs_worth'])}, weight per member "
        f"{rho_text(payload['weight_per_member_vs_worth'])}, zero-shot val ADE "
        f"{rho_text(payload['zero_shot_vs_worth'])}; weight against zero-shot (Fig. 3) "
        f"{rho_text(payload['weight_vs_zero_shot'])}; worth on val against on test "
        f"{rho_text(payload['val_worth_vs_test_worth'])}"
    )
    args.out.mkdir(parents=True, exist_ok=True)
    full = {"target": args.target, "architecture": pool.theta0.architecture, "seed": args.seed}
    (args.out / "source_ablation.json").write_text(json.dumps(full | payload, indent=1))
    plot_source_ablation(
        payload,
        args.out / "source_ablation.png",
        f"IMMP without each source, {args.target} / {pool.theta0.architecture}",
    )
    print(f"wrote {args.out / 'source_ablation.json'} and source_ablation.png")
    return 0
