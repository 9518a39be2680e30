"""Cost of one learned-merge (IMMP) step relative to one ordinary training step.

Same model (GameTheoretic, default config), same real batch, one process. The ordinary
step trains the planner stage (as pre-merging does); the merge step rebuilds every
parameter from the stacked task vectors (one product per module group), runs the loss
through `functional_call` and updates the merge weights. A naive per-tensor loop over
checkpoints (how merging libraries often do it) is timed alongside. Steps of the kinds
are interleaved and the fastest of each compared: on a shared machine the minimum is the
least disturbed estimate of a step's own cost, and interleaving spreads slow phases evenly.

Targets (2 CPU cores): at most 1.2x at |P| = 32 and at most 2x at |P| = 128.
Usage: python benchmarks/bench_merge.py [--domain thor] [--batch-size 128] [--repeats 30]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
import torch

from immp_core.checkpoints import Checkpoint, CheckpointMeta
from immp_core.data.batch import Batch, collate
from immp_core.data.domains import load_split
from immp_core.data.samples import SampleSet
from immp_core.merge.compatibility import member_labels
from immp_core.merge.context import MergeContext, Progress
from immp_core.pretrain import initial_checkpoint

POOL_SIZES = (8, 32, 128)


def _pool(theta0: Checkpoint, size: int) -> list[Checkpoint]:
    generator = torch.Generator().manual_seed(size)
    members = []
    for i in range(size):
        state = {
            k: v + 0.01 * torch.randn(v.shape, generator=generator) for k, v in theta0.state.items()
        }
        meta = CheckpointMeta(
            "planner", f"source{i}", "best_ade", None, {}, theta0.meta.theta0_sha256
        )
        members.append(Checkpoint(theta0.architecture, theta0.config, meta, state))
    return members


def _ordinary_step(theta0: Checkpoint, batch: Batch) -> Callable[[], None]:
    model = theta0.build_model().train()
    trained = set(model.stage_parameters(model.stages[-1]))
    for name, parameter in model.named_parameters():
        parameter.requires_grad_(name in trained)
    optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-3)

    def step() -> None:
        optimizer.zero_grad(set_to_none=True)
        model.loss(batch, model.stages[-1]).backward()
        optimizer.step()

    return step


def _merge_steps(
    theta0: Checkpoint, members: list[Checkpoint], batch: Batch, samples: SampleSet
) -> tuple[Callable[[], None], Callable[[], None], int]:
    context = MergeContext(
        theta0=theta0,
        members=members,
        labels=member_labels(members),
        model=theta0.build_model().train(),
        train=samples,
        val=samples,
        device=torch.device("cpu"),
        progress=Progress(None, None),
        batch_size=len(batch),
        max_neighbors=None,
        seed=0,
    )
    vectors = context.task_vectors("module")
    weights = torch.full(
        (len(members), len(vectors.groups)), 1.0 / len(members), requires_grad=True
    )
    optimizer = torch.optim.Adam([weights], lr=1e-3)
    names = [name for name, _ in context.model.named_parameters()]
    column = {g: j for j, g in enumerate(vectors.groups)}
    groups = {name: context.model.module_group(name).value for name in names}
    base = {name: theta0.state[name] for name in names}
    deltas = [{name: m.state[name] - theta0.state[name] for name in names} for m in members]

    def stacked() -> None:
        optimizer.zero_grad(set_to_none=True)
        context.loss_with(vectors.merge(weights), batch).backward()
        optimizer.step()

    def naive() -> None:
        optimizer.zero_grad(set_to_none=True)
        merged = {}
        for name in names:
            tensor = base[name]
            for i, delta in enumerate(deltas):
                tensor = tensor + weights[i, column[groups[name]]] * delta[name]
            merged[name] = tensor
        context.loss_with(merged, batch).backward()
        optimizer.step()

    block_bytes = sum(b.tau.numel() * b.tau.element_size() for b in vectors.blocks.values())
    return stacked, naive, block_bytes


def _fastest_seconds(steps: list[Callable[[], None]], repeats: int) -> list[float]:
    for step in steps:  # warm-up: allocator, autograd graph caches
        step()
        step()
    times: list[list[float]] = [[] for _ in steps]
    for _ in range(repeats):
        for i, step in enumerate(steps):
            start = time.perf_counter()
            step()
            times[i].append(time.perf_counter() - start)
    return [min(t) for t in times]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--domain", default="thor")
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument("--repeats", type=int, default=30)
    args = parser.parse_args()

    samples = load_split(args.domain, "train")
    batch = collate(samples, np.arange(min(args.batch_size, len(samples))))
    theta0 = initial_checkpoint("gametheoretic", None, seed=0)
    scalars = sum(v.numel() for v in theta0.state.values())
    print(
        f"gametheoretic (default config, {scalars} scalars), {args.domain} batch of "
        f"{len(batch)} with {batch.neighbor_past.shape[1]} neighbour slots, "
        f"{torch.get_num_threads()} threads, fastest of {args.repeats} interleaved steps"
    )
    print(
        f"{'|P|':>5} {'ordinary ms':>12} {'stacked ms':>11} {'ratio':>6} "
        f"{'naive ms':>9} {'ratio':>6} {'task vectors MB':>16}"
    )
    for size in POOL_SIZES:
        members = _pool(theta0, size)
        stacked, naive, block_bytes = _merge_steps(theta0, members, batch, samples)
        ordinary = _ordinary_step(theta0, batch)
        plain, fast, loop = _fastest_seconds([ordinary, stacked, naive], args.repeats)
        print(
            f"{size:>5} {plain * 1e3:>12.1f} {fast * 1e3:>11.1f} {fast / plain:>6.2f} "
            f"{loop * 1e3:>9.1f} {loop / plain:>6.2f} {block_bytes / 2**20:>16.1f}"
        )


if __name__ == "__main__":
    main()
