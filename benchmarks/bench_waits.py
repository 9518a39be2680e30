"""How OpenMP threads wait, timed on a training step: immp's default against the others.

The GameTheoretic planner stage at batch 128 (bench_train.py's "ours" side: the same
real batches, the same theta_0 and Adam), one process per setting, since OpenMP reads
its settings once per process: immp's default (OMP_WAIT_POLICY=PASSIVE,
immp_core/openmp.py), a brief spin (GOMP_SPINCOUNT=10000), libgomp's own default
(300,000 spins), each at 2 threads, and 1 thread. The settings take turns, `--rounds`
times, so a change of machine load hits each alike. `--burners N` runs N busy Python
processes beside them the whole time, as other jobs on a shared machine would. Printed
per setting: the best and the median of its rounds in samples/s, and the median's ratio
to immp's default; the losses of all settings must agree. Not a test.

    .venv/bin/python benchmarks/bench_waits.py [--rounds 2] [--steps 6] [--burners 0]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
from pathlib import Path

from immp_core.openmp import CHOICES

SETTINGS = {
    "immp default (OMP_WAIT_POLICY=PASSIVE)": (2, {"OMP_WAIT_POLICY": "PASSIVE"}),
    "GOMP_SPINCOUNT=10000": (2, {"GOMP_SPINCOUNT": "10000"}),
    "libgomp default": (2, {}),
    "1 thread": (1, {"OMP_WAIT_POLICY": "PASSIVE"}),
}
BASELINE = "immp default (OMP_WAIT_POLICY=PASSIVE)"
WARMUP = 2


def child(threads: int, steps: int) -> None:
    """Time `steps` planner-stage steps in this process; print samples/s and the last loss."""
    # torch loads libgomp, which reads this process's settings now (bench_train, imported
    # after it, would only add immp's default to an environment it no longer reads).
    import torch

    torch.set_num_threads(threads)
    sys.path.insert(0, str(Path(__file__).parent))
    import bench_train

    setup = bench_train.Setup("ethucy-wo-zara2", 128, WARMUP + steps, threads, "cpu")
    side = bench_train.Side("gametheoretic", "planner", setup, bench_train.SIDES["ours"])
    for index in range(WARMUP + steps):
        side.step(index, timed=index >= WARMUP)
    print(f"{steps * 128 / side.seconds} {side.losses[-1]!r}")


def run(name: str, steps: int) -> tuple[float, str]:
    threads, chosen = SETTINGS[name]
    env = {k: v for k, v in os.environ.items() if k not in (*CHOICES, "OMP_NUM_THREADS")}
    command = [sys.executable, __file__, "--child", str(threads), "--steps", str(steps)]
    done = subprocess.run(command, env=env | chosen, capture_output=True, text=True, check=True)
    rate, loss = done.stdout.split()[-2:]
    return float(rate), loss


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--steps", type=int, default=6, help="timed steps per run")
    parser.add_argument("--burners", type=int, default=0, help="busy processes beside")
    parser.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        child(args.child, args.steps)
        return
    burners = [
        subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.burners)
    ]
    try:
        rates: dict[str, list[float]] = {name: [] for name in SETTINGS}
        losses = set()
        for _ in range(args.rounds):
            for name in SETTINGS:
                rate, loss = run(name, args.steps)
                rates[name].append(rate)
                losses.add(loss)
    finally:
        for burner in burners:
            burner.kill()
    print(
        f"gametheoretic planner stage, batch 128, {args.steps} timed steps per run, "
        f"{args.rounds} rounds, {args.burners} busy processes beside, {os.cpu_count()} CPUs"
    )
    base = statistics.median(rates[BASELINE])
    for name, got in rates.items():
        median = statistics.median(got)
        print(
            f"  {name:38s}: best {max(got):7.1f}, median {median:7.1f} samples/s "
            f"({median / base:4.2f}x immp default)  rounds {', '.join(f'{r:.1f}' for r in got)}"
        )
    print(f"  losses of the last step agree: {len(losses) == 1} ({', '.join(sorted(losses))})")


if __name__ == "__main__":
    main()
