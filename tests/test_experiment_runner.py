"""The experiment runner's pool handling: a pool made under another config is never reused."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from immp_core.errors import IncompatibleCheckpointsError
from immp_core.experiment.budget import Budget
from immp_core.experiment.runner import build_pool
from immp_core.pool import THETA0_FILE, write_theta0
from immp_core.pretrain import initial_checkpoint


def test_pool_built_under_another_config_is_refused(tmp_path: Path) -> None:
    write_theta0(tmp_path, initial_checkpoint("dipp", {"imitation_loss": "mse"}))
    before = (tmp_path / THETA0_FILE).read_bytes()
    with pytest.raises(IncompatibleCheckpointsError, match="same architecture, config and seed"):
        build_pool("dipp", "thor", tmp_path, Budget(), torch.device("cpu"), config=None)
    assert (tmp_path / THETA0_FILE).read_bytes() == before
