"""Training throughput of our batching against the reference's 150-agent padding, one run.

Both sides train the same model (the same theta_0, their own Adam) for the same number
of steps on the same batches of a real domain. Ours pads each batch to its largest
neighbourhood (`collate`); the reference layout pads every sample to 150 neighbours.
Batches are built before the clock starts, so only forward + backward + step is timed.
The losses of all sides must agree (padding is masked), which the run checks.

Our backbones already feed only real neighbours to their LSTMs (`layers.final_hidden`),
so the 150-agent layout costs little extra on the same model; the reference's model
runs every padded row through its LSTMs. The third side measures that: the same model
with `final_hidden` swapped for a dense equivalent (same outputs, every row computed).
Usage: python benchmarks/bench_train.py [--arch gametheoretic] [--domain ethucy-wo-zara2]
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import replace

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from immp_core.data.batch import Batch, collate
from immp_core.data.domains import load_split
from immp_core.device import resolve_device
from immp_core.models import layers
from immp_core.pretrain import initial_checkpoint

REFERENCE_AGENTS = 150


def pad_neighbors(batch: Batch, agents: int) -> Batch:
    """The batch with its neighbour axis zero-padded (and masked out) to `agents`."""
    extra = agents - batch.neighbor_past.shape[1]

    def pad(tensor: torch.Tensor) -> torch.Tensor:
        # F.pad counts dimensions from the last; the neighbour axis is dimension 1.
        widths = [0, 0] * (tensor.dim() - 2) + [0, extra]
        return F.pad(tensor, widths)

    return replace(
        batch,
        neighbor_past=pad(batch.neighbor_past),
        neighbor_past_mask=pad(batch.neighbor_past_mask),
        neighbor_future=pad(batch.neighbor_future),
        neighbor_future_mask=pad(batch.neighbor_future_mask),
    )


def dense_final_hidden(lstm: nn.LSTM, features: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """`layers.final_hidden` the reference's way: every row, padding too, runs the LSTM."""
    lead, steps = features.shape[:-2], features.shape[-2]
    _, (hidden, _) = lstm(features.reshape(-1, steps, features.shape[-1]))
    kept = hidden[-1] * rows.reshape(-1, 1).to(hidden.dtype)
    return kept.reshape(*lead, lstm.hidden_size)


@contextmanager
def dense_encoders() -> Iterator[None]:
    """Swap the backbones' row-skipping `final_hidden` for the dense one while inside."""
    modules = [
        m
        for m in list(sys.modules.values())
        if getattr(m, "final_hidden", None) is layers.final_hidden
    ]
    original = layers.final_hidden
    for module in modules:
        module.final_hidden = dense_final_hidden  # type: ignore[attr-defined]
    try:
        yield
    finally:
        for module in modules:
            module.final_hidden = original  # type: ignore[attr-defined]


class Side:
    """One layout: its own copy of theta_0, its own Adam, its clock and its losses."""

    def __init__(
        self, arch: str, stage: str, batches: list[Batch], dense: bool, device: torch.device
    ) -> None:
        self.model = initial_checkpoint(arch, seed=0).build_model().to(device).train()
        trainable = set(self.model.stage_parameters(stage))
        params = [p for n, p in self.model.named_parameters() if n in trainable]
        self.optimizer = torch.optim.Adam(params, lr=1e-3)
        self.stage, self.batches, self.dense = stage, batches, dense
        self.seconds = 0.0
        self.losses: list[float] = []

    def step(self, index: int, device: torch.device, timed: bool) -> None:
        _synchronize(device)
        start = time.perf_counter()
        with dense_encoders() if self.dense else nullcontext():
            loss = self.model.loss(self.batches[index], self.stage)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()
        _synchronize(device)
        if timed:
            self.seconds += time.perf_counter() - start
        self.losses.append(float(loss.detach()))


def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--arch", default="gametheoretic")
    parser.add_argument("--stage", default=None, help="training stage (default: the last)")
    parser.add_argument("--domain", default="ethucy-wo-zara2")
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument("--steps", type=int, default=20, help="timed steps per layout")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--device", default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    samples = load_split(args.domain, "train")
    order = np.random.default_rng(0).permutation(len(samples))
    count = args.warmup + args.steps
    chunks = [order[i * args.batch_size : (i + 1) * args.batch_size] for i in range(count)]
    # Neighbourhoods beyond 150 do not fit the reference layout; every side keeps the nearest.
    ours = [collate(samples, c, max_neighbors=REFERENCE_AGENTS).to(device) for c in chunks]
    padded = [pad_neighbors(b, REFERENCE_AGENTS) for b in ours]
    stage = args.stage or initial_checkpoint(args.arch).build_model().stages[-1]
    sides = {
        "ours: pad to batch max": Side(args.arch, stage, ours, dense=False, device=device),
        "pad to 150, same model": Side(args.arch, stage, padded, dense=False, device=device),
        "pad to 150, dense LSTMs": Side(args.arch, stage, padded, dense=True, device=device),
    }
    # Interleaved step by step, so a change in machine load hits every layout alike.
    for index in range(count):
        for side in sides.values():
            side.step(index, device, timed=index >= args.warmup)
    trained = args.steps * args.batch_size
    widths = [b.neighbor_past.shape[1] for b in ours[args.warmup :]]
    print(
        f"{args.arch} / {stage} on {args.domain} train ({len(samples)} samples), {device}, "
        f"{torch.get_num_threads()} threads, batch {args.batch_size}, {args.steps} timed steps"
    )
    print(
        f"neighbour axis: ours {min(widths)}-{max(widths)} (mean {np.mean(widths):.1f}), "
        f"reference {REFERENCE_AGENTS}"
    )
    base = sides["ours: pad to batch max"].seconds
    for name, side in sides.items():
        print(
            f"{name:26s}: {trained / side.seconds:9.1f} samples/s   "
            f"ours is {side.seconds / base:5.2f}x faster"
        )
    reference = sides["pad to 150, same model"]
    gap = max(
        abs(a - b)
        for side in sides.values()
        for a, b in zip(side.losses, reference.losses, strict=True)
    )
    print(f"largest loss difference between layouts over all steps: {gap:.2e}")


if __name__ == "__main__":
    main()
