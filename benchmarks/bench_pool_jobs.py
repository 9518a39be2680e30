"""Pre-merging a target's sources in turn against N at once (`immp pretrain --jobs N`).

Each round builds the same pool twice from nothing, in alternating order so that a change
in machine load hits both sides alike: the sources one after another at `--threads`
torch threads, and `--jobs` sources at once, the threads shared out between them
(`immp_core/source_pretraining.py`). Printed per round and as the median over rounds:
each side's wall time and the ratio (in turn over at once: above 1, the jobs are faster).
Both sides train the same epochs on the same draws; their files differ in the last bits,
as any two thread counts do (`immp_core/run_conditions.py`).

    .venv/bin/python benchmarks/bench_pool_jobs.py [--target eth] [--arch dipp] [--jobs 2]
        [--threads 2] [--epochs 3] [--epoch-samples 3000] [--rounds 2]
"""

from __future__ import annotations

import os

from immp_core.openmp import default_waits

# As `immp pretrain` trains (immp_core/cli.py): OpenMP waits set before torch is imported.
os.environ.update(default_waits(os.environ))

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch

from immp_core.data.domains import load_split, sources_for
from immp_core.experiment.budget import Budget
from immp_core.openmp import describe_waits
from immp_core.source_pretraining import pretrain_sources


def build_seconds(args: argparse.Namespace, jobs: int, out: Path) -> float:
    torch.set_num_threads(args.threads)
    started = time.perf_counter()
    pretrain_sources(
        args.arch,
        args.target,
        out,
        jobs=jobs,
        epochs=args.epochs,
        interval=Budget().pool_interval(args.arch),
        seed=0,
        batch_size=128,
        epoch_samples=args.epoch_samples,
        device="cpu",
        progress=False,
    )
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--target", default="eth")
    parser.add_argument("--arch", default="dipp")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--epoch-samples", type=int, default=3000)
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()
    sources = sources_for(args.target)
    drawn = ", ".join(
        f"{s} ({min(len(load_split(s, 'train')), args.epoch_samples)} a epoch)" for s in sources
    )
    print(
        f"{args.arch} pool for {args.target}: {drawn}; {args.epochs} epochs; "
        f"{args.threads} threads; OpenMP {describe_waits()}",
        flush=True,
    )
    ratios = []
    with tempfile.TemporaryDirectory() as scratch:
        for round_index in range(args.rounds):
            sides = [1, args.jobs] if round_index % 2 == 0 else [args.jobs, 1]
            seconds = {
                jobs: build_seconds(args, jobs, Path(scratch) / f"r{round_index}-j{jobs}")
                for jobs in sides
            }
            ratios.append(seconds[1] / seconds[args.jobs])
            print(
                f"round {round_index + 1}: in turn {seconds[1]:.1f} s, "
                f"{args.jobs} at once {seconds[args.jobs]:.1f} s: {ratios[-1]:.2f}x",
                flush=True,
            )
    print(f"median over {args.rounds} rounds: {statistics.median(ratios):.2f}x (in turn / at once)")


if __name__ == "__main__":
    main()
