"""What a trained file's bits and a run's timings depend on besides data, seed and budget.

Float sums are reduced in an order that torch's intra-op thread count and the device
set, so one command gives bit-identical checkpoints only under the same conditions (two
1-thread `immp pretrain` runs wrote identical files, a 2-thread run other ones); how
OpenMP threads wait sets how fast it ran. Pool manifests (each entry pre-merging wrote)
and results.json record them.
"""

from __future__ import annotations

from typing import Any

import torch

from immp_core.openmp import describe_waits


def run_conditions(device: torch.device | str | None = None) -> dict[str, Any]:
    """torch's thread count and OpenMP waits of this process, and `device` when given."""
    conditions: dict[str, Any] = {
        "torch_threads": torch.get_num_threads(),
        "openmp_waits": describe_waits(),
    }
    if device is not None:
        conditions["device"] = str(device)
    return conditions
