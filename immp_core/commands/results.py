"""`immp results`: Table 1 across `immp experiment` folders, each method beside constant
velocity, with the bar's verdict per setting and a PNG of the changes."""

from __future__ import annotations

import argparse
from pathlib import Path

from immp_core.experiment.comparison import comparison_markdown, load_settings
from immp_core.experiment.plots import plot_against_constant_velocity


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "results", help="Table 1 across experiment folders, every method beside CV"
    )
    parser.add_argument("folders", type=Path, nargs="+", help="immp experiment --out folders")
    parser.add_argument("--out", type=Path, help="also write the table here (markdown)")
    parser.add_argument("--plot", type=Path, help="also draw the changes against CV here (PNG)")
    parser.set_defaults(handler=results)


def results(args: argparse.Namespace) -> int:
    settings = load_settings(args.folders)
    text = comparison_markdown(settings)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    if args.plot is not None:
        args.plot.parent.mkdir(parents=True, exist_ok=True)
        plot_against_constant_velocity(settings, args.plot)
    print(text, end="")
    return 0
