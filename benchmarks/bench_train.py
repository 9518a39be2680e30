"""Training throughput of every backbone and stage: ours, today's step, the reference layout.

For each architecture of the registry and each of its training stages, every side trains
its own copy of the same theta_0 with its own Adam, for the same steps on the same
batches of a real domain, interleaved step by step so that a change in machine load hits
every side alike. Parameters outside the stage are frozen, as `immp pretrain` does. Each
side runs in a process of its own (the parent only hands out the steps), because the
sides differ in how the process's allocator keeps memory:

- ours: the step as training runs it, each batch padded to its largest neighbourhood;
  the planner in training mode keeps freed memory in the process (`immp_core.memory`);
  a stage trained on a frozen one (GameTheoretic's planner) reads the frozen forecaster's
  output from its batches (`Planner.frozen_forecasts`, computed once per sample set
  before the clock, as training computes it once per stage, not per step);
- ours, no carried: ours with the frozen forecaster run in every step (what carrying
  its forecasts saves);
- today: the same step with glibc's malloc left as it was, the frozen forecaster run
  in every step, the maxima over the neighbours (the CHOMP cost's worst neighbour,
  DTPP's closest one) taken over a graph of every neighbour, and DTPP's [token,
  candidate] inputs concatenated at full size, as training ran before;
- reference layout: every sample padded to 150 neighbours with every padded row run
  through the LSTMs, as the reference authors' models compute, glibc's malloc and
  today's operations as theirs.

Batches are built before the clock starts: only forward + backward + step is timed, in
wall-clock seconds and in the side's CPU seconds (both threads: the steadier figure on a
loaded machine), with its minor page faults. FLOPs of one step are counted per side
(torch's FlopCounterMode for the matrix products, the LSTMs from their shapes) and
printed as GFLOP/s and as a fraction of the float32 matrix-product peak measured in the
same run. The losses of all sides must agree, over the steps and, with the gradients, at
one shared state (the issue's 1e-5). `--profile` prints torch.profiler's top
operators of ours and of today for every stage.
Usage: python benchmarks/bench_train.py [--arch NAME] [--threads 2] [--device cuda] [--profile]
"""

from __future__ import annotations

import os

from immp_core.openmp import default_waits

# As `immp pretrain` trains (immp_core/cli.py): OpenMP waits set before torch is imported.
os.environ.update(default_waits(os.environ))

import argparse
import multiprocessing
import resource
import sys
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, replace
from multiprocessing.connection import Connection

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.profiler import ProfilerActivity, profile
from torch.utils.flop_counter import FlopCounterMode

from immp_core import losses
from immp_core.data.batch import Batch, collate
from immp_core.data.domains import load_split
from immp_core.device import resolve_device
from immp_core.errors import ImmpError
from immp_core.models import dtpp, layers
from immp_core.models.base import Planner
from immp_core.models.registry import architectures
from immp_core.openmp import describe_waits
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


def dense_chomp_costs(
    plan: torch.Tensor,
    neighbor_future: torch.Tensor,
    neighbor_future_mask: torch.Tensor,
    threshold: float = 0.6,
    eps: float = 0.2,
) -> torch.Tensor:
    """`losses.chomp_collision_costs` as today computes it: every neighbour in the graph."""
    if neighbor_future.shape[-3] == 0:
        return plan.new_zeros(torch.broadcast_shapes(plan.shape[:-2], neighbor_future.shape[:-3]))
    return losses.per_neighbor_chomp_costs(
        plan.unsqueeze(-3), neighbor_future, neighbor_future_mask, threshold, eps
    ).amax(dim=-1)


def dense_nearest_proximity(
    plans: torch.Tensor, predictions: torch.Tensor, neighbor_mask: torch.Tensor
) -> torch.Tensor:
    """DTPP's `_nearest_proximity` as today computes it: every neighbour in the graph."""
    gaps = plans.unsqueeze(3) - predictions.unsqueeze(2)
    closeness = torch.exp(-gaps.square().sum(-1) / (2 * dtpp.PROXIMITY_SIGMA**2))
    return torch.where(neighbor_mask[:, None, None, :, None], closeness, 0.0).amax(dim=3)


def concatenated_mlp(mlp: nn.Sequential, first: torch.Tensor, second: torch.Tensor) -> torch.Tensor:
    """`layers.mlp_of_concat` as today computes it: the broadcast concatenation built."""
    shape = torch.broadcast_shapes(first.shape[:-1], second.shape[:-1])
    return mlp(torch.cat([first.expand(*shape, -1), second.expand(*shape, -1)], dim=-1))


@contextmanager
def todays_operations() -> Iterator[None]:
    """Swap in today's dense maxima over neighbours and concatenations while inside."""
    swaps = [
        (losses, "chomp_collision_costs", dense_chomp_costs),
        (dtpp, "chomp_collision_costs", dense_chomp_costs),
        (dtpp, "_nearest_proximity", dense_nearest_proximity),
        (dtpp, "mlp_of_concat", concatenated_mlp),
    ]
    originals = [getattr(module, name) for module, name, _ in swaps]
    for module, name, dense in swaps:
        setattr(module, name, dense)
    try:
        yield
    finally:
        for (module, name, _), original in zip(swaps, originals, strict=True):
            setattr(module, name, original)


@dataclass(frozen=True)
class Setup:
    """What every side process needs to build the same batches and run under the same terms."""

    domain: str
    batch_size: int
    count: int
    threads: int | None
    device: str


def build_batches(setup: Setup, stage: str, forecasts_of: Planner | None) -> list[Batch]:
    """`setup.count` seeded batches of the domain's train split, on the device; with
    `forecasts_of`, carrying that planner's frozen forecasts for `stage` (if it has any)."""
    samples = load_split(setup.domain, "train")
    size = setup.batch_size
    order = np.random.default_rng(0).permutation(len(samples))[: setup.count * size]
    samples = samples.subset(order)  # the same batches; frozen forecasts for these only
    # Neighbourhoods beyond 150 do not fit the reference layout; every side keeps the nearest.
    forecasts = (
        None
        if forecasts_of is None
        else forecasts_of.frozen_forecasts(
            samples, stage, batch_size=size, max_neighbors=REFERENCE_AGENTS, device=setup.device
        )
    )
    return [
        collate(
            samples,
            np.arange(i * size, min((i + 1) * size, len(samples))),
            max_neighbors=REFERENCE_AGENTS,
            neighbor_forecast=forecasts,
        ).to(setup.device)
        for i in range(setup.count)
    ]


@dataclass(frozen=True)
class SideSpec:
    """One side: the reference layout, and whether the process keeps freed memory."""

    dense: bool  # the reference layout: 150 agents, every padded row through the LSTMs
    keeps_memory: bool  # training mode's allocator setting, as ours
    frozen_forecasts: bool  # batches carry a frozen stage's output, as ours
    todays_operations: bool  # dense maxima over neighbours and built concatenations


SIDES = {
    "ours": SideSpec(
        dense=False, keeps_memory=True, frozen_forecasts=True, todays_operations=False
    ),
    "ours, no carried": SideSpec(
        dense=False, keeps_memory=True, frozen_forecasts=False, todays_operations=False
    ),
    "today": SideSpec(
        dense=False, keeps_memory=False, frozen_forecasts=False, todays_operations=True
    ),
    "reference layout": SideSpec(
        dense=True, keeps_memory=False, frozen_forecasts=False, todays_operations=True
    ),
}


class Side:
    """One way of running a step: its own copy of theta_0 and Adam, its clocks and losses."""

    def __init__(self, arch: str, stage: str, setup: Setup, spec: SideSpec) -> None:
        self.model = initial_checkpoint(arch, seed=0).build_model().to(setup.device)
        batches = build_batches(setup, stage, self.model if spec.frozen_forecasts else None)
        # The planner's train() also keeps freed memory in the process; today's did not.
        (self.model.train if spec.keeps_memory else nn.Module.train.__get__(self.model))()
        trainable = set(self.model.stage_parameters(stage))
        for name, parameter in self.model.named_parameters():
            parameter.requires_grad_(name in trainable)
        self.optimizer = torch.optim.Adam(
            [p for p in self.model.parameters() if p.requires_grad], lr=1e-3
        )
        if spec.dense:
            batches = [pad_neighbors(b, REFERENCE_AGENTS) for b in batches]
        self.stage, self.batches, self.spec = stage, batches, spec
        self.seconds = self.cpu_seconds = 0.0
        self.faults = 0
        self.losses: list[float] = []

    @contextmanager
    def computed_as_side(self) -> Iterator[None]:
        """Inside, the backbones compute as this side does (its encoders and its maxima)."""
        with ExitStack() as stack:
            if self.spec.dense:
                stack.enter_context(dense_encoders())
            if self.spec.todays_operations:
                stack.enter_context(todays_operations())
            yield

    def step(self, index: int, timed: bool) -> None:
        device = self.batches[index].ego_past.device
        _synchronize(device)
        start, cpu_start, faults = time.perf_counter(), time.process_time(), _minor_faults()
        with self.computed_as_side():
            loss = self.model.loss(self.batches[index], self.stage)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()
        _synchronize(device)
        if timed:
            self.seconds += time.perf_counter() - start
            self.cpu_seconds += time.process_time() - cpu_start
            self.faults += _minor_faults() - faults
        self.losses.append(float(loss.detach()))

    def loss_and_gradients(self, index: int) -> tuple[float, torch.Tensor]:
        """Loss and the stage's flattened gradients on batch `index` at one state every
        side shares: theta_0 with the stage's parameters moved by seeded noise
        (trained-looking, so no zero-started head hides a difference; a frozen stage stays
        as its carried forecasts were made). The side's own state is put back afterwards."""
        saved = {name: value.clone() for name, value in self.model.state_dict().items()}
        generator = torch.Generator().manual_seed(0)
        with torch.no_grad():
            for parameter in (p for p in self.model.parameters() if p.requires_grad):
                noise = torch.randn(parameter.shape, generator=generator)
                parameter.add_(0.05 * noise.to(parameter.device))
        with self.computed_as_side():
            loss = self.model.loss(self.batches[index], self.stage)
            loss.backward()
        gradients = torch.cat(
            [p.grad.flatten().cpu() for p in self.model.parameters() if p.grad is not None]
        )
        self.model.zero_grad(set_to_none=True)
        self.model.load_state_dict(saved)
        return float(loss.detach()), gradients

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
            with counter, self.computed_as_side():
                self.model.loss(self.batches[index], self.stage).backward()
        finally:
            for hook in hooks:
                hook.remove()
        self.model.zero_grad(set_to_none=True)
        return int(counter.get_total_flops()) + lstm_flops

    def operator_table(self, indices: range, rows: int = 8) -> str:
        """torch.profiler's operators by self CPU time over this side's steps on `indices`."""
        with profile(activities=[ProfilerActivity.CPU]) as profiler:
            for index in indices:
                self.step(index, timed=False)
        table = profiler.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows)
        return "\n".join("    " + line for line in table.splitlines())


def _minor_faults() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def side_process(
    conn: Connection, setup: Setup, arch: str, stage: str, spec: SideSpec, warmup: int
) -> None:
    """A side in its own process: builds itself, then runs each step index it is sent."""
    if setup.threads:
        torch.set_num_threads(setup.threads)
    side = Side(arch, stage, setup, spec)
    conn.send((side.step_flops(0), side.loss_and_gradients(0)))
    while (index := conn.recv()) is not None:
        side.step(index, timed=index >= warmup)
        conn.send(None)
    conn.send((side.seconds, side.cpu_seconds, side.faults, side.losses))
    if conn.recv():
        conn.send(side.operator_table(range(warmup, setup.count)))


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
    setup: Setup, arch: str, stage: str, warmup: int, peak: float, samples: int, profiled: bool
) -> None:
    context = multiprocessing.get_context("spawn")
    pipes: dict[str, Connection] = {}
    workers = []
    for name, spec in SIDES.items():
        parent, child = context.Pipe()
        worker = context.Process(
            target=side_process, args=(child, setup, arch, stage, spec, warmup)
        )
        worker.start()
        pipes[name], workers = parent, [*workers, worker]
    flops, shared_state = {}, {}
    for name, pipe in pipes.items():
        flops[name], shared_state[name] = pipe.recv()
    for index in range(setup.count):
        for pipe in pipes.values():
            pipe.send(index)
            pipe.recv()
    results = {}
    for name, pipe in pipes.items():
        pipe.send(None)
        results[name] = pipe.recv()
    steps = setup.count - warmup
    trained = steps * setup.batch_size
    print(f"\n{arch} / {stage} ({samples} train samples)")
    base, cpu_base = results["ours"][0], results["ours"][1]
    for name, (seconds, cpu_seconds, faults, _) in results.items():
        gflops = flops[name] * steps / seconds / 1e9
        print(
            f"  {name:17s}: {trained / seconds:7.1f} samples/s (ours {seconds / base:5.2f}x), "
            f"{trained / cpu_seconds:7.1f} per CPU-s (ours {cpu_seconds / cpu_base:5.2f}x)  "
            f"{flops[name] / setup.batch_size / 1e6:5.1f} MFLOP/sample  {gflops:5.1f} GFLOP/s "
            f"= {gflops / peak:5.1%} of peak  {faults // steps:6d} page faults/step"
        )
    gap = max(
        abs(a - b)
        for result in results.values()
        for a, b in zip(result[3], results["ours"][3], strict=True)
    )
    print(f"  largest loss difference between sides over all steps: {gap:.2e}")
    loss, gradients = shared_state["ours"]
    loss_gap = max(abs(other - loss) for other, _ in shared_state.values())
    gradient_gap = max(float((other - gradients).abs().max()) for _, other in shared_state.values())
    print(
        f"  at one shared state (theta_0 + seeded noise, batch 0), largest difference from "
        f"ours: loss {loss_gap:.2e}, gradients {gradient_gap:.2e} (the bar: 1e-5)"
    )
    for name, pipe in pipes.items():
        wanted = profiled and name in ("ours", "today")
        pipe.send(wanted)
        if wanted:
            print(f"  profile of {name}, {steps} steps:\n{pipe.recv()}")
    for worker in workers:
        worker.join()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--arch", action="append", help="architecture (default: every one)")
    parser.add_argument("--domain", default="ethucy-wo-zara2")
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument("--steps", type=int, default=8, help="timed steps per side")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--device", default=None, help="cpu, cuda (default: cuda if any)")
    parser.add_argument("--profile", action="store_true", help="top operators of ours, today")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        device = resolve_device(args.device)
    except ImmpError as exc:
        sys.exit(f"bench_train: {exc.message}")
    setup = Setup(args.domain, args.batch_size, args.warmup + args.steps, args.threads, str(device))
    batches = build_batches(setup, "", None)
    widths = [b.neighbor_past.shape[1] for b in batches]
    real = float(np.mean([b.neighbor_mask.sum(1).float().mean().item() for b in batches]))
    peak = sgemm_peak(device)
    print(
        f"{args.domain} train, {device}, {torch.get_num_threads()} threads, batch "
        f"{args.batch_size}, {args.steps} timed steps after {args.warmup}, a process per "
        f"side; neighbour axis: ours {min(widths)}-{max(widths)} (real {real:.1f} per "
        f"sample), reference {REFERENCE_AGENTS}; float32 matrix-product peak {peak:.0f} "
        f"GFLOP/s; OpenMP waits {describe_waits()}"
    )
    samples = len(load_split(args.domain, "train"))
    for arch in args.arch or architectures():
        for stage in initial_checkpoint(arch).build_model().stages:
            bench_stage(setup, arch, stage, args.warmup, peak, samples, args.profile)
    print(f"float32 matrix-product peak at the end: {sgemm_peak(device):.0f} GFLOP/s")


if __name__ == "__main__":
    main()
