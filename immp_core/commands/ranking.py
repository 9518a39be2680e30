"""`immp ranking`: the paper's Fig. 3 for a finished `immp experiment` folder.

The learned weights results.json holds are set against each source's zero-shot target
VAL ADE: with `--pool-dir`, its best-ADE checkpoint evaluated afresh; without, the
figures the run itself recorded per seed (`source_val_ade_per_seed`, in folders made
since it was added; older ones need their pool, by default RESULTS/pool). Writes
ranking.json and ranking.png there.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from immp_core.data.domains import load_split
from immp_core.device import resolve_device
from immp_core.errors import InvalidParameterError
from immp_core.experiment.plots import plot_immp_ranking
from immp_core.experiment.ranking import zero_shot_val_ade
from immp_core.experiment.report import ranking_lines, source_rankings
from immp_core.experiment.runner import MethodRun
from immp_core.pool import load_pool


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "ranking", help="IMMP's weights per source vs zero-shot target val ADE (Fig. 3)"
    )
    parser.add_argument("--results", type=Path, required=True, help="an immp experiment --out")
    parser.add_argument(
        "--pool-dir",
        type=Path,
        help="its pool, to score the sources afresh (default: the run's recorded scores, "
        "else RESULTS/pool)",
    )
    parser.add_argument("--device", default=None, help="cpu, cuda, cuda:1 (default: cuda if any)")
    parser.set_defaults(handler=ranking)


def ranking(args: argparse.Namespace) -> int:
    path = args.results / "results.json"
    if not path.is_file():
        raise InvalidParameterError(f"--results: {path} does not exist")
    payload = json.loads(path.read_text())
    runs = [MethodRun(**run) for run in payload["runs"]]
    if not any(run.weights for run in runs):
        raise InvalidParameterError(f"--results: {path} holds no run with learned weights")
    architecture, target = payload["architecture"], payload["target"]
    recorded = payload.get("source_val_ade_per_seed")
    if args.pool_dir is None and recorded:
        per_seed = {int(seed): scores for seed, scores in recorded.items()}
        val_ade = per_seed[min(per_seed)]
    else:
        best = load_pool(
            args.pool_dir or args.results / "pool",
            domains=payload["sources"],
            selections=["best_ade"],
        ).last_stage_members()
        val_ade = zero_shot_val_ade(
            best,
            {"val": load_split(target, "val")},
            resolve_device(args.device),
        )
        per_seed = {run.seed: val_ade for run in runs}
    rankings = source_rankings(runs, per_seed, architecture)
    (args.results / "ranking.json").write_text(
        json.dumps({"source_val_ade": val_ade, "source_ranking": rankings}, indent=1)
    )
    plot_immp_ranking(
        rankings,
        args.results / "ranking.png",
        f"IMMP sources, {target} / {architecture}",
    )
    print("\n".join(ranking_lines(rankings, val_ade)))
    return 0
