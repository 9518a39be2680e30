"""How OpenMP threads wait for each other: set before torch loads its OpenMP (read once).

torch's CPU build runs its intra-op threads on libgomp. Between two parallel regions a
thread spins or sleeps. Spinning pays off on a machine with idle cores and loses the core
to other jobs on a shared one; sleeping at once (`OMP_WAIT_POLICY=PASSIVE`) pays a wake-up
at every region but never takes a core from anyone. The `immp` command sleeps: on this
project's 2 cores a training step ran 1.2-1.4x faster spinning when the machine was quiet
and up to 1.5x slower with two busy processes beside it (`benchmarks/bench_waits.py`,
README "Benchmarks"). A user's own OMP_WAIT_POLICY or GOMP_SPINCOUNT (say
`GOMP_SPINCOUNT=10000` on a dedicated machine) wins.
"""

from __future__ import annotations

import os
from collections.abc import Mapping

CHOICES = ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")
DEFAULT = {"OMP_WAIT_POLICY": "PASSIVE"}


def default_waits(environ: Mapping[str, str]) -> dict[str, str]:
    """What to add to `environ`: DEFAULT unless it already chose how threads wait; use as
    `os.environ.update(default_waits(os.environ))` before torch is imported."""
    return {} if any(name in environ for name in CHOICES) else dict(DEFAULT)


def describe_waits(environ: Mapping[str, str] = os.environ) -> str:
    """The waits this process runs under, for benchmark headers."""
    chosen = [f"{name}={environ[name]}" for name in CHOICES if name in environ]
    return ", ".join(chosen) or "libgomp's default (300,000 spins, then sleep)"
