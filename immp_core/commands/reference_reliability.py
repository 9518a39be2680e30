"""`immp reference-reliability`: can the target's val split rank a pool's sources at all?

The Fig. 3 reference (each source's zero-shot target val ADE) checked against the target's
test split, an agent bootstrap of val, and the zero-shot scores other builds of the same
pool recorded (immp_core/experiment/reference_reliability.py). Writes reliability.json.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from immp_core.data.domains import load_split, shares_recordings
from immp_core.device import resolve_device
from immp_core.errors import InvalidParameterError
from immp_core.experiment.ranking import rho_text
from immp_core.experiment.reference_reliability import RANKING_BAR, reference_reliability
from immp_core.pool import load_pool


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "reference-reliability",
        help="does the target's val split rank the pool's sources reproducibly (Fig. 3)?",
    )
    parser.add_argument("--target", required=True, help="the target domain, e.g. thor")
    parser.add_argument("--pool-dir", type=Path, required=True, help="a pool built for it")
    parser.add_argument(
        "--recorded",
        type=Path,
        action="append",
        default=[],
        help="an immp experiment --out of another build of the same recipe (repeatable)",
    )
    parser.add_argument("--draws", type=int, default=1000, help="bootstrap replicas of val")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, help="reliability.json (default: POOL_DIR's)")
    parser.add_argument("--device", default=None, help="cpu, cuda, cuda:1 (default: cuda if any)")
    parser.set_defaults(handler=reliability)


def _recorded_scores(folder: Path, target: str) -> dict[str, float]:
    path = folder / "results.json"
    if not path.is_file():
        raise InvalidParameterError(f"--recorded: {path} does not exist")
    payload = json.loads(path.read_text())
    if payload.get("target") != target or not payload.get("source_val_ade"):
        raise InvalidParameterError(
            f"--recorded: {path} holds no zero-shot val ADE for target '{target}'"
        )
    return {source: float(ade) for source, ade in payload["source_val_ade"].items()}


def reliability(args: argparse.Namespace) -> int:
    if args.draws < 1:
        raise InvalidParameterError(f"--draws must be at least 1, got {args.draws}")
    recorded = {str(folder): _recorded_scores(folder, args.target) for folder in args.recorded}
    best = load_pool(args.pool_dir, selections=["best_ade"]).last_stage_members()
    # A source that shares a recording with the target would be scored on its own data.
    leaking = sorted({m.meta.domain for m in best if shares_recordings(m.meta.domain, args.target)})
    if leaking:
        raise InvalidParameterError(
            f"--pool-dir: {args.pool_dir} holds {', '.join(leaking)}, which shares recordings "
            f"with '{args.target}'"
        )
    if len(best) < 2:
        raise InvalidParameterError(
            f"--pool-dir: {args.pool_dir} holds {len(best)} best-ADE planner(s); a ranking needs 2"
        )
    splits = {split: load_split(args.target, split) for split in ("val", "test")}
    report = reference_reliability(
        best,
        splits,
        resolve_device(args.device),
        recorded=recorded,
        draws=args.draws,
        seed=args.seed,
    )
    out = args.out or args.pool_dir / "reliability.json"
    out.write_text(json.dumps({"target": args.target, **report}, indent=1))
    print(f"{'source':24s} {'zero-shot val ADE':>18s} {'zero-shot test ADE':>19s}")
    for source in sorted(report["val_ade"], key=report["val_ade"].__getitem__):
        print(f"{source:24s} {report['val_ade'][source]:18.4f} {report['test_ade'][source]:19.4f}")
    replicas = report["replicas"]
    share = replicas["share_at_bar"]
    print(
        f"Spearman val vs test ranking: {rho_text(report['val_test_spearman'])}; "
        f"val's {report['val_agents']} agents bootstrapped ({replicas['draws']} replicas): "
        f"median Spearman to val's own ranking {rho_text(replicas['median_spearman'])}, "
        f"at or above {RANKING_BAR} in "
        f"{'no replica' if share is None else f'{share:.0%} of replicas'}"
    )
    for name, rho in report["other_builds_spearman"].items():
        print(f"Spearman against the zero-shot val ADE recorded in {name}: {rho_text(rho)}")
    print(f"wrote {out}")
    return 0
