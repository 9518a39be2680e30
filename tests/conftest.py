"""Test-wide setup: OpenMP threads sleep while they wait, as under the `immp` command.

Set before any test module imports torch (OpenMP reads it once). On the shared machine,
tests/test_models.py with tests/test_training_speedups.py took 105 s spinning and 27 s
sleeping (load ~19); a user's own OMP_WAIT_POLICY wins.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


@pytest.fixture(scope="session")
def tiny_premerge() -> Callable[[str, Path, int], None]:
    """Pre-merges one source into a pool folder: a GameTheoretic of width 8 on 32 samples."""
    from immp_core.pretrain import pretrain_domain

    def premerge(source: str, out: Path, epochs: int) -> None:
        pretrain_domain(
            "gametheoretic",
            source,
            out,
            epochs=epochs,
            interval=1,
            seed=0,
            config={"hidden": 8},
            batch_size=32,
            epoch_samples=32,
            device="cpu",
            progress=False,
        )

    return premerge


@pytest.fixture(scope="session")
def small_thor_splits() -> tuple[Any, Any]:
    """128 THÖR train and 64 val windows, drawn once: enough for a fine-tune to gain on val."""
    # Imported here: torch must not load before OMP_WAIT_POLICY is set above.
    import numpy as np

    from immp_core.data.domains import load_split

    generator = np.random.default_rng(0)
    train, val = load_split("thor", "train"), load_split("thor", "val")
    return (
        train.subset(np.sort(generator.choice(len(train), 128, replace=False))),
        val.subset(np.sort(generator.choice(len(val), 64, replace=False))),
    )
