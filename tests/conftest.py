"""Test-wide setup: OpenMP threads sleep while they wait, as under the `immp` command.

Set before any test module imports torch (OpenMP reads it once). On the shared machine,
tests/test_models.py with tests/test_training_speedups.py took 105 s spinning and 27 s
sleeping (load ~19); a user's own OMP_WAIT_POLICY wins.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
