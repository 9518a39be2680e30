"""`immp experiment --jobs`: seeds in worker processes give every row exactly what the
same seeds give one after another, and each seed's rows come back under that seed."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch

from immp_core.cli import main
from immp_core.errors import IncompatibleCheckpointsError
from immp_core.experiment.budget import Budget
from immp_core.experiment.runner import ExperimentResult, build_pool, run_experiment
from immp_core.pool import write_theta0
from immp_core.pretrain import initial_checkpoint

TARGET = "eth"  # the smallest target split; its three sources pre-merge in seconds here
TINY = Budget(
    pretrain_epochs=1,
    epoch_samples=32,
    target_epochs=1,
    merge_epochs=1,
    finetune_epochs=1,
    patience=1,
    batch_size=32,
)
CONFIG = {"hidden": 8}


@pytest.fixture(scope="module")
def built_pool(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A shared pool of eth's sources, pre-merged once (no Domain Generalization kept)."""
    out = tmp_path_factory.mktemp("pool")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        build_pool("dipp", TARGET, out, TINY, torch.device("cpu"), CONFIG)
    finally:
        torch.set_num_threads(threads)
    return out


def _run(pool: Path, copy: Path, jobs: int, handed: list[list[int]]) -> ExperimentResult:
    # A fresh copy each: a Domain Generalization model kept by one run is not read by the other.
    shutil.copytree(pool, copy)
    threads = torch.get_num_threads()
    torch.set_num_threads(jobs)  # every seed trains at one thread on both sides
    try:
        return run_experiment(
            TARGET,
            "dipp",
            [0, 1],
            copy,
            budget=TINY,
            config=CONFIG,
            jobs=jobs,
            on_seed_done=lambda result: handed.append(list(result.seeds)),
        )
    finally:
        torch.set_num_threads(threads)


def test_seeds_in_processes_give_the_rows_of_seeds_in_turn(
    built_pool: Path, tmp_path: Path
) -> None:
    handed_alone: list[list[int]] = []
    handed_jobs: list[list[int]] = []
    alone = _run(built_pool, tmp_path / "alone", 1, handed_alone)
    jobs = _run(built_pool, tmp_path / "jobs", 2, handed_jobs)

    def rows(result: ExperimentResult) -> list[tuple[str, int, dict[str, float]]]:
        return [(run.method, run.seed, run.metrics) for run in result.runs]

    assert rows(jobs) == rows(alone)
    # The two seeds differ, so a worker that ran the wrong seed would show above.
    seed_rows = {seed: [r for r in rows(alone) if r[1] == seed] for seed in (0, 1)}
    assert [r[2] for r in seed_rows[0]] != [r[2] for r in seed_rows[1]]
    assert [run.choices for run in jobs.runs] == [run.choices for run in alone.runs]
    assert jobs.seeds == alone.seeds == [0, 1]
    assert jobs.source_val_ade_per_seed == alone.source_val_ade_per_seed
    assert jobs.plans.keys() == alone.plans.keys()
    for label, plans in alone.plans.items():
        assert torch.equal(jobs.plans[label], plans), label
    # Each hand-over lists the seeds done so far, in seed order, whichever finished first.
    assert handed_alone == [[0], [0, 1]]
    assert handed_jobs[-1] == [0, 1] and len(handed_jobs) == 2


def test_a_seed_that_fails_in_its_worker_fails_the_run(built_pool: Path, tmp_path: Path) -> None:
    shutil.copytree(built_pool, tmp_path / "seed-0")
    # Seed 1's own pool folder already holds another theta_0: its worker must refuse it.
    write_theta0(tmp_path / "seed-1", initial_checkpoint("dipp", {"hidden": 4}, seed=1))
    with pytest.raises(IncompatibleCheckpointsError, match="seed-1"):
        run_experiment(
            TARGET,
            "dipp",
            [0, 1],
            tmp_path,
            budget=TINY,
            config=CONFIG,
            pool_per_seed=True,
            jobs=2,
        )


@pytest.mark.parametrize(
    ("option", "value", "message"),
    [
        ("--jobs", "0", "--jobs must be at least 1"),
        ("--seeds", "0", "--seeds must be at least 1"),
        ("--finetune-blend", "1.5", "--finetune-blend must lie in [0, 1]"),
    ],
)
def test_the_command_refuses_a_bad_count_naming_it(
    option: str, value: str, message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["experiment", "--target", TARGET, "--arch", "dipp", "--out", str(tmp_path / "out")]
    assert main([*argv, option, value]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()  # nothing was started
