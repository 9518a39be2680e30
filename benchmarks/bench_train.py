"""Training throughput of every backbone and stage: ours, today's step, the reference layout.

For each architecture of the registry and each of its training stages, every side trains
its own copy of the same theta_0 with its own Adam, for the same steps on the same
batches of a real domain, interleaved step by step so that a change in machine load hits
every side alike. Parameters outside the stage are frozen, as `immp pretrain` does.

- ours: the model as training runs it, each batch padded to its largest neighbourhood;
- recorded forecast (GameTheoretic planner stage only): the step as it was before the
  frozen forecaster ran outside autograd; every other step is unchanged, so not repeated;
- reference layout: every sample padded to 150 neighbours with every padded row run
  through the LSTMs, as the reference authors' models compute.

Batches are built before the clock starts: only forward + backward + step is timed.
FLOPs of one step are counted per side (torch's FlopCounterMode for the matrix products,
the LSTMs from their shapes) and printed as GFLOP/s and as a fraction of the float32
matrix-product peak measured in the same run. The losses of all sides must agree.
Usage: python benchmarks/bench_train.py [--arch NAME] [--threads 2] [--device cuda]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import replace

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from immp_core.data.batch import Batch, collate
from immp_core.data.domains import load_split
from immp_core.device import resolve_device
from immp_core.errors import ImmpError
from immp_core.models import layers
from immp_core.models.base import Planner
from immp_core.models.gametheoretic import GameTheoretic
from immp_core.models.registry import architectures
from immp_core.pretrain import initial_checkpoint

REFERENCE_AGENTS = 150
Loss = Callable[[Planner, Batch, str], torch.Tensor]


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


def model_loss(model: Planner, batch: Batch, stage: str) -> torch.Tensor:
    return model.loss(batch, stage)


def recorded_forecast_loss(model: Planner, batch: Batch, stage: str) -> torch.Tensor:
    """GameTheoretic's planner step before this change: the forecast recorded, then detached."""
    assert isinstance(model, GameTheoretic)
    return model.planning_loss(batch, model.planner(batch, model.forecast(batch).detach()))


class Side:
    """One way of running a step: its own copy of theta_0 and Adam, its clock and losses."""

    def __init__(
        self,
        arch: str,
        stage: str,
        batches: list[Batch],
        *,
        loss: Loss = model_loss,
        dense: bool = False,
    ) -> None:
        self.model = initial_checkpoint(arch, seed=0).build_model().to(batches[0].ego_past.device)
        self.model.train()
        trainable = set(self.model.stage_parameters(stage))
        for name, parameter in self.model.named_parameters():
            parameter.requires_grad_(name in trainable)
        self.optimizer = torch.optim.Adam(
            [p for p in self.model.parameters() if p.requires_grad], lr=1e-3
        )
        self.stage, self.batches, self.loss, self.dense = stage, batches, loss, dense
        self.seconds = 0.0
        self.losses: list[float] = []

    def step(self, index: int, timed: bool) -> None:
        device = self.batches[index].ego_past.device
        _synchronize(device)
        start = time.perf_counter()
        with dense_encoders() if self.dense else nullcontext():
            loss = self.loss(self.model, self.batches[index], self.stage)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()
        _synchronize(device)
        if timed:
            self.seconds += time.perf_counter() - start
        self.losses.append(float(loss.detach()))

    def step_flops(self, index: int) -> int:
        """FLOPs of forward + backward on batch `index` (the optimiser step is not counted)."""
        lstm_flops = 0

        def count_lstm(module: nn.Module, args: tuple[torch.Tensor, ...], output: object) -> None:
            nonlocal lstm_flops
            assert isinstance(module, nn.LSTM)
            rows, steps, inputs = args[0].shape
            per_unit = 2 * 4 * module.hidden_size * rows * steps
            lstm_flops += per_unit * (inputs + module.hidden_size)
            if torch.is_grad_enabled() and module.weight_hh_l0.requires_grad:
                # d(gates) @ W_hh, then the W_hh and W_ih gradients.
                lstm_flops += per_unit * (2 * module.hidden_size + inputs)

        hooks = [
            m.register_forward_hook(count_lstm)
            for m in self.model.modules()
            if isinstance(m, nn.LSTM)
        ]
        counter = FlopCounterMode(display=False)
        try:
            with counter, dense_encoders() if self.dense else nullcontext():
                self.loss(self.model, self.batches[index], self.stage).backward()
        finally:
            for hook in hooks:
                hook.remove()
        self.model.zero_grad(set_to_none=True)
        return int(counter.get_total_flops()) + lstm_flops


def sgemm_peak(device: torch.device, repeats: int = 5) -> float:
    """Best float32 GFLOP/s of a matrix product, square and LSTM-sized, on `device`."""
    best = 0.0
    for m, k, n in ((1024, 1024, 1024), (4096, 68, 256)):
        a, b = torch.randn(m, k, device=device), torch.randn(k, n, device=device)
        a @ b
        for _ in range(repeats):
            _synchronize(device)
            start = time.perf_counter()
            for _ in range(10):
                a @ b
            _synchronize(device)
            best = max(best, 10 * 2 * m * k * n / (time.perf_counter() - start) / 1e9)
    return best


def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def bench_stage(
    arch: str, stage: str, ours: list[Batch], warmup: int, peak: float, samples: int
) -> None:
    padded = [pad_neighbors(b, REFERENCE_AGENTS) for b in ours]
    sides = {"ours": Side(arch, stage, ours)}
    if arch == "gametheoretic" and stage == "planner":
        sides["recorded forecast"] = Side(arch, stage, ours, loss=recorded_forecast_loss)
    sides["reference layout"] = Side(arch, stage, padded, dense=True)
    flops = {name: side.step_flops(0) for name, side in sides.items()}
    for index in range(len(ours)):
        for side in sides.values():
            side.step(index, timed=index >= warmup)
    trained = (len(ours) - warmup) * len(ours[0])
    print(f"\n{arch} / {stage} ({samples} train samples)")
    base = sides["ours"].seconds
    for name, side in sides.items():
        gflops = flops[name] * (len(ours) - warmup) / side.seconds / 1e9
        print(
            f"  {name:18s}: {trained / side.seconds:8.1f} samples/s  ours is "
            f"{side.seconds / base:5.2f}x faster  {flops[name] / len(ours[0]) / 1e6:6.1f} "
            f"MFLOP/sample  {gflops:6.1f} GFLOP/s = {gflops / peak:5.1%} of peak"
        )
    gap = max(
        abs(a - b)
        for side in sides.values()
        for a, b in zip(side.losses, sides["ours"].losses, strict=True)
    )
    print(f"  largest loss difference between sides over all steps: {gap:.2e}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--arch", action="append", help="architecture (default: every one)")
    parser.add_argument("--domain", default="ethucy-wo-zara2")
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument("--steps", type=int, default=8, help="timed steps per side")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--device", default=None, help="cpu, cuda (default: cuda if any)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        device = resolve_device(args.device)
    except ImmpError as exc:
        sys.exit(f"bench_train: {exc.message}")
    samples = load_split(args.domain, "train")
    order = np.random.default_rng(0).permutation(len(samples))
    count = args.warmup + args.steps
    chunks = [order[i * args.batch_size : (i + 1) * args.batch_size] for i in range(count)]
    # Neighbourhoods beyond 150 do not fit the reference layout; every side keeps the nearest.
    ours = [collate(samples, c, max_neighbors=REFERENCE_AGENTS).to(device) for c in chunks]
    widths = [b.neighbor_past.shape[1] for b in ours]
    real = float(np.mean([b.neighbor_mask.sum(1).float().mean().item() for b in ours]))
    peak = sgemm_peak(device)
    print(
        f"{args.domain} train, {device}, {torch.get_num_threads()} threads, batch "
        f"{args.batch_size}, {args.steps} timed steps after {args.warmup}; neighbour axis: "
        f"ours {min(widths)}-{max(widths)} (real {real:.1f} per sample), reference "
        f"{REFERENCE_AGENTS}; float32 matrix-product peak {peak:.0f} GFLOP/s; "
        f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset (spinning waits)')}"
    )
    for arch in args.arch or architectures():
        for stage in initial_checkpoint(arch).build_model().stages:
            bench_stage(arch, stage, ours, args.warmup, peak, len(samples))
    print(f"float32 matrix-product peak at the end: {sgemm_peak(device):.0f} GFLOP/s")


if __name__ == "__main__":
    main()
