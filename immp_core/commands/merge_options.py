"""The options of IMMP's weight learning shared by the diagnostic verbs (merge-curve,
source-ablation): its rate and where its weights start."""

from __future__ import annotations

import argparse

from immp_core.experiment.budget import Budget
from immp_core.merge.learned import INIT_CHOICES


def add_merge_weight_options(parser: argparse.ArgumentParser) -> None:
    """`--merge-lr` (default: the backbone's rate) and `--merge-init` (default: the budget's)."""
    parser.add_argument(
        "--merge-lr", type=float, default=None, help="IMMP weight rate (default: the backbone's)"
    )
    parser.add_argument(
        "--merge-init",
        choices=INIT_CHOICES,
        default=Budget.merge_init,
        help="where the weights start: best_member (the pool member best on target val) "
        "or uniform (1/|P| each, Averaging; the reference code's start)",
    )
