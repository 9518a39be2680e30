"""Pre-merging several domains at once (`immp pretrain --all-sources-for T --jobs N`): the
pool is byte for byte the one the domains pre-merged in turn give at the workers' thread
count, and a pool of another theta_0 is refused before any worker starts."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from immp_core.cli import main
from immp_core.errors import IncompatibleCheckpointsError
from immp_core.pool import write_theta0
from immp_core.pretrain import initial_checkpoint
from immp_core.source_pretraining import pretrain_domains

DOMAINS = ["eth", "hotel"]
OPTIONS = {
    "epochs": 2,
    "interval": 1,
    "seed": 0,
    "config": {"hidden": 8},
    "batch_size": 32,
    "epoch_samples": 32,
    "device": "cpu",
    "progress": False,
}


def _pool_files(pool: Path) -> dict[str, bytes]:
    return {path.name: path.read_bytes() for path in sorted(pool.iterdir())}


def test_domains_at_once_give_the_pool_of_domains_in_turn(tmp_path: Path) -> None:
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        in_turn = pretrain_domains("gametheoretic", DOMAINS, tmp_path / "turn", **OPTIONS)
        torch.set_num_threads(2)  # two jobs: one thread each, as the run in turn had
        at_once = pretrain_domains("gametheoretic", DOMAINS, tmp_path / "once", jobs=2, **OPTIONS)
    finally:
        torch.set_num_threads(threads)
    assert _pool_files(tmp_path / "once") == _pool_files(tmp_path / "turn")
    assert list(at_once) == DOMAINS
    for domain in DOMAINS:
        assert [p.name for p in at_once[domain]] == [p.name for p in in_turn[domain]]
    # Both stages of both domains are there (the forecaster's members too).
    names = set(_pool_files(tmp_path / "once"))
    for domain in DOMAINS:
        assert any(name.startswith(f"{domain}-forecaster") for name in names), names


def test_a_pool_of_another_theta0_is_refused_before_any_worker(tmp_path: Path) -> None:
    write_theta0(tmp_path, initial_checkpoint("gametheoretic", {"hidden": 4}, seed=0))
    with pytest.raises(IncompatibleCheckpointsError, match="same architecture, config and seed"):
        pretrain_domains("gametheoretic", DOMAINS, tmp_path, jobs=2, **OPTIONS)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["manifest.json", "theta0.safetensors"]


def test_the_command_refuses_jobs_below_one(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["pretrain", "--arch", "dipp", "--all-sources-for", "eth", "--out", str(tmp_path)]
    assert main([*argv, "--jobs", "0"]) == 2
    assert "--jobs must be at least 1" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())
