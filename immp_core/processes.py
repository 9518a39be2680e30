"""Independent pieces of long work run in processes of their own, each result handed back
as soon as its piece finishes.

Each piece runs in a fresh interpreter (the spawn start method: nothing of the parent's
torch state or threads is copied) that exits when the piece is done, so the memory a piece
kept is given back before the next starts. The parent's torch threads are shared out
between the jobs, so N jobs at once do not oversubscribe the cores one job would use.
Results travel pickled by value: torch's own pickling would hand tensors over as shared
memory that the exiting sender must keep alive until they are read.
"""

from __future__ import annotations

import multiprocessing
import pickle
import traceback
from collections.abc import Callable, Iterator, Sequence
from multiprocessing.connection import Connection, wait
from multiprocessing.process import BaseProcess
from typing import TypeVar

import torch

from immp_core.errors import ImmpError

Item = TypeVar("Item")
Outcome = TypeVar("Outcome")


class WorkerDiedError(ImmpError):
    """A worker process ended without handing back its piece's result (killed, or crashed)."""


def threads_per_job(jobs: int) -> int:
    """The torch threads each of `jobs` concurrent workers gets: the parent's, shared out."""
    if jobs < 1:
        raise ValueError(f"jobs must be at least 1, not {jobs}")
    return max(1, torch.get_num_threads() // jobs)


def _run_piece(
    function: Callable[[Item], Outcome], item: Item, threads: int, channel: Connection
) -> None:
    torch.set_num_threads(threads)
    try:
        message = ("done", pickle.dumps(function(item), protocol=pickle.HIGHEST_PROTOCOL))
    except Exception as error:
        error.add_note("in its worker process:\n" + traceback.format_exc())
        try:
            message = ("failed", pickle.dumps(error))
        except Exception:  # an error that does not pickle travels as its text
            message = ("failed", pickle.dumps(RuntimeError(traceback.format_exc())))
    channel.send_bytes(pickle.dumps(message))
    channel.close()


def map_in_processes(
    function: Callable[[Item], Outcome], items: Sequence[Item], jobs: int
) -> Iterator[Outcome]:
    """`function(item)` for every item, at most `jobs` at a time, in the order they finish.

    `function` must be importable by name (a module-level function), items and outcomes
    picklable. A piece that raises, or whose process dies, stops the pieces still running
    and its error is raised here (a dead process as `WorkerDiedError`).
    """
    threads = threads_per_job(jobs)
    context = multiprocessing.get_context("spawn")
    waiting = list(enumerate(items))[::-1]
    running: dict[Connection, tuple[BaseProcess, int]] = {}
    try:
        while waiting or running:
            while waiting and len(running) < jobs:
                index, item = waiting.pop()
                receiver, sender = context.Pipe(duplex=False)
                worker = context.Process(
                    target=_run_piece, args=(function, item, threads, sender), daemon=True
                )
                worker.start()
                sender.close()  # the worker holds the only sending end: its exit means EOF
                running[receiver] = (worker, index)
            for ready in wait(list(running)):
                assert isinstance(ready, Connection)
                process, index = running.pop(ready)
                try:
                    status, payload = pickle.loads(ready.recv_bytes())
                except EOFError:
                    process.join()
                    raise WorkerDiedError(
                        f"the worker of piece {index} ended without a result "
                        f"(exit code {process.exitcode})"
                    ) from None
                finally:
                    ready.close()
                process.join()
                if status == "failed":
                    raise pickle.loads(payload)
                yield pickle.loads(payload)
    finally:
        for process, _ in running.values():
            process.terminate()
        for process, _ in running.values():
            process.join()
