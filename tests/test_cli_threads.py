"""`immp` makes OpenMP threads sleep, not spin, while waiting, unless the user chose."""

from __future__ import annotations

import os
import subprocess
import sys

PROBE = (
    "import os, sys; import immp_core.cli; "
    "print(os.environ.get('OMP_WAIT_POLICY'), os.environ.get('GOMP_SPINCOUNT'), "
    "'torch' in sys.modules)"
)
CHOICES = ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")


def probe(**chosen: str) -> str:
    env = {k: v for k, v in os.environ.items() if k not in CHOICES} | chosen
    done = subprocess.run(
        [sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, check=True
    )
    return done.stdout.strip()


def test_passive_waits_are_set_before_torch_loads_its_openmp() -> None:
    assert probe() == "PASSIVE None False"


def test_a_users_choice_is_kept() -> None:
    assert probe(OMP_WAIT_POLICY="ACTIVE") == "ACTIVE None False"
    # A spin count alone is a choice too: PASSIVE beside it would zero it.
    assert probe(GOMP_SPINCOUNT="10000") == "None 10000 False"
