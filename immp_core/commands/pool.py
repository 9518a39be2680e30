"""`immp pool table`: val metrics of every best_ade checkpoint against constant velocity."""

from __future__ import annotations

import argparse
from pathlib import Path

from tqdm import tqdm

from immp_core.baselines.constant_velocity import constant_velocity_plan
from immp_core.data.domains import load_split
from immp_core.evaluate import evaluate
from immp_core.pool import load_pool


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("pool", help="inspect checkpoint pools")
    verbs = parser.add_subparsers(dest="pool_verb", required=True)
    table = verbs.add_parser(
        "table", help="val ADE/FDE/CR/MR of every best_ade checkpoint vs constant velocity"
    )
    table.add_argument("pools", nargs="+", type=Path)
    table.add_argument("--out", type=Path, help="also write the Markdown table here")
    table.set_defaults(handler=pool_table)


def pool_table(args: argparse.Namespace) -> int:
    lines = [
        "| backbone | domain | planner val ADE | CV val ADE | FDE (CV) | CR (CV) | MR (CV) | "
        "epoch | beats CV on ADE |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    seen: set[tuple[str, str]] = set()
    for pool_dir in args.pools:
        pool = load_pool(pool_dir, selections=["best_ade"])
        for ckpt in tqdm(pool.last_stage_members(), desc=str(pool_dir), leave=False):
            key = (ckpt.architecture, ckpt.meta.domain)
            if key in seen:
                continue
            seen.add(key)
            val = load_split(ckpt.meta.domain, "val")
            ours = evaluate(ckpt.build_model(), val)
            cv = evaluate(constant_velocity_plan, val)
            lines.append(
                f"| {ckpt.architecture} | {ckpt.meta.domain} | {ours['ade']:.4f} | "
                f"{cv['ade']:.4f} | {ours['fde']:.4f} ({cv['fde']:.4f}) | "
                f"{ours['cr']:.2e} ({cv['cr']:.2e}) | {ours['mr']:.3f} ({cv['mr']:.3f}) | "
                f"{ckpt.meta.epoch} | {'yes' if ours['ade'] < cv['ade'] else 'NO'} |"
            )
    text = "\n".join(lines)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return 0
