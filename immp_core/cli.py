"""The `immp` command: core verbs from `immp_core.commands`, service verbs by entry point."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from importlib import import_module
from importlib.metadata import entry_points

# OpenMP threads that spin while they wait for each other lose their core mid-spin on a
# machine other jobs share: a 2-thread training step ran 4.5x slower spinning than
# sleeping there (README, "Benchmarks"). So `immp` sleeps unless told otherwise
# (OMP_WAIT_POLICY=ACTIVE); OpenMP reads it once, so it is set before torch is imported.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from immp_core.errors import ImmpError

CORE_VERBS = ("data", "pretrain", "pool", "merge", "experiment", "ranking", "results")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="immp", description="Interaction-Merged Motion Planning")
    subparsers = parser.add_subparsers(dest="verb", required=True)
    for verb in CORE_VERBS:
        try:
            module = import_module(f"immp_core.commands.{verb}")
        except ModuleNotFoundError as exc:
            if exc.name != f"immp_core.commands.{verb}":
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
