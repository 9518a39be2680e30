"""The `immp` command: core verbs from `immp_core.commands`, service verbs by entry point."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from importlib import import_module
from importlib.metadata import entry_points

from immp_core.openmp import default_waits

# Before anything imports torch: OpenMP reads how its threads wait once (immp_core/openmp.py).
os.environ.update(default_waits(os.environ))

from immp_core.errors import ImmpError

CORE_VERBS = (
    "data",
    "pretrain",
    "pool",
    "merge",
    "experiment",
    "ranking",
    "reference-reliability",
    "results",
    "merge-curve",
    "source-ablation",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="immp", description="Interaction-Merged Motion Planning")
    subparsers = parser.add_subparsers(dest="verb", required=True)
    for verb in CORE_VERBS:
        name = f"immp_core.commands.{verb.replace('-', '_')}"
        try:
            module = import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:
                raise
            continue
        module.register(subparsers)
    # The service adds `serve`, `db`, `token` through this group, so the core never imports it.
    for entry in entry_points(group="immp.cli"):
        entry.load()(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except ImmpError as exc:
        print(f"immp: error [{exc.code}]: {exc.message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
