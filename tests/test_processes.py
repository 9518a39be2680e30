"""Pieces of work in processes of their own (`immp_core.processes`): every result comes
back by value, each worker gets its share of the threads, and a failure in a worker, or
its death, reaches the caller instead of a hang."""

from __future__ import annotations

import os

import pytest
import torch

from immp_core.processes import WorkerDiedError, map_in_processes, threads_per_job


def scaled_ones(item: int) -> tuple[int, torch.Tensor, int]:
    return item, torch.ones(50_000) * item, torch.get_num_threads()


def fails_on_two(item: int) -> int:
    if item == 2:
        raise ValueError(f"piece {item} cannot be done")
    return item


def dies(item: int) -> int:
    os._exit(3)


def test_every_piece_comes_back_by_value_with_its_share_of_threads() -> None:
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        outcomes = list(map_in_processes(scaled_ones, [1, 2, 3], jobs=2))
    finally:
        torch.set_num_threads(threads)
    assert sorted(item for item, _, _ in outcomes) == [1, 2, 3]
    for item, tensor, worker_threads in outcomes:
        assert torch.equal(tensor, torch.full((50_000,), float(item)))
        assert worker_threads == 1  # 2 threads shared by 2 jobs


def test_threads_are_shared_out_and_never_below_one() -> None:
    threads = torch.get_num_threads()
    torch.set_num_threads(4)
    try:
        assert [threads_per_job(jobs) for jobs in (1, 2, 3, 8)] == [4, 2, 1, 1]
    finally:
        torch.set_num_threads(threads)
    with pytest.raises(ValueError, match="at least 1"):
        threads_per_job(0)


def test_an_error_in_a_worker_is_raised_to_the_caller() -> None:
    with pytest.raises(ValueError, match="piece 2 cannot be done") as raised:
        list(map_in_processes(fails_on_two, [1, 2, 3], jobs=2))
    assert any("in its worker process" in note for note in raised.value.__notes__)


def test_a_worker_that_dies_is_reported_not_waited_for() -> None:
    with pytest.raises(WorkerDiedError, match="exit code 3"):
        list(map_in_processes(dies, [1], jobs=1))
