"""`immp data list` and `immp data plot`: what the shipped domains hold, in numbers and pictures."""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, dataclass
from pathlib import Path

from tqdm import tqdm

from immp_core.data.domains import SPLITS, domain_names, get_domain, load_domain, sources_for


def register(subparsers: argparse._SubParsersAction) -> None:
    data = subparsers.add_parser("data", help="inspect the shipped trajectory domains")
    verbs = data.add_subparsers(dest="data_verb", required=True)
    listing = verbs.add_parser("list", help="every domain with its sample counts per split")
    listing.add_argument("--json", action="store_true", help="machine-readable output")
    listing.set_defaults(handler=list_domains)
    plot = verbs.add_parser("plot", help="draw a few scenes of a domain to a PNG")
    plot.add_argument("domain")
    plot.add_argument("--out", type=Path, required=True)
    plot.add_argument("--split", default="train", choices=SPLITS)
    plot.add_argument("--scenes", type=int, default=6)
    plot.add_argument("--seed", type=int, default=0)
    plot.set_defaults(handler=plot_domain)


@dataclass(frozen=True)
class DomainSummary:
    domain: str
    kind: str
    splits: dict[str, int]  # samples per split
    mean_neighbors: dict[str, float]
    sources: list[str]  # for targets: the domains that may serve as their sources


def domain_summary() -> list[DomainSummary]:
    rows = []
    for name in tqdm(domain_names(), desc="domains", unit="domain", leave=False):
        splits = load_domain(name)
        kind = get_domain(name).kind
        rows.append(
            DomainSummary(
                domain=name,
                kind=kind,
                splits={split: len(samples) for split, samples in splits.items()},
                mean_neighbors={
                    split: round(float(samples.neighbor_counts.mean()), 2) if len(samples) else 0.0
                    for split, samples in splits.items()
                },
                sources=sources_for(name) if kind != "source" else [],
            )
        )
    return rows


def list_domains(args: argparse.Namespace) -> int:
    rows = domain_summary()
    if args.json:
        print(json.dumps([asdict(row) for row in rows], indent=1))
        return 0
    print(f"{'domain':<18} {'kind':<9} {'train':>7} {'val':>7} {'test':>7} {'nbrs':>6}")
    for row in rows:
        counts = row.splits
        print(
            f"{row.domain:<18} {row.kind:<9} {counts['train']:>7} {counts['val']:>7} "
            f"{counts['test']:>7} {row.mean_neighbors['train']:>6}"
        )
    return 0


def plot_domain(args: argparse.Namespace) -> int:
    from immp_core.data.plots import plot_scenes

    samples = load_domain(args.domain)[args.split]
    plot_scenes(
        samples, args.out, title=f"{args.domain} ({args.split})", count=args.scenes, seed=args.seed
    )
    print(f"wrote {args.out}")
    return 0
