"""`immp` makes OpenMP threads sleep, not spin, while waiting, unless the user chose."""

from __future__ import annotations

import os
import subprocess
import sys

PROBE = (
    "import os, sys; import immp_core.cli; "
    "print(os.environ['OMP_WAIT_POLICY'], 'torch' in sys.modules)"
)


def probe(env: dict[str, str]) -> str:
    done = subprocess.run(
        [sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, check=True
    )
    return done.stdout.strip()


def test_passive_waits_are_set_before_torch_loads_its_openmp() -> None:
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    assert probe(env) == "PASSIVE False"


def test_a_users_choice_is_kept() -> None:
    assert probe({**os.environ, "OMP_WAIT_POLICY": "ACTIVE"}) == "ACTIVE False"
