"""What every merge method works with: the pool, the target splits, one model to call, progress."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.func import functional_call

from immp_core.checkpoints import Checkpoint
from immp_core.data.batch import Batch, iterate_batches
from immp_core.data.samples import SampleSet
from immp_core.errors import InvalidParameterError, OperationCancelledError
from immp_core.merge.task_vectors import TaskVectors, parameter_groups
from immp_core.merge.validation import mean_plan_ade
from immp_core.models.base import Planner

ProgressCallback = Callable[[float, float | None], None]
StopCallback = Callable[[], bool]


class Progress:
    """Counts work units, reports (fraction, loss), and stops between units when asked."""

    def __init__(self, callback: ProgressCallback | None, should_stop: StopCallback | None) -> None:
        self.callback = callback
        self.should_stop = should_stop
        self.total = 1
        self.done = 0
        # The share of the whole merge the current stage covers, and where it starts.
        self.offset, self.share = 0.0, 1.0

    def begin_stage(self, index: int, count: int) -> None:
        """Report the next plan()'s units as stage `index` of `count` equal shares."""
        self.offset, self.share = index / count, 1.0 / count
        self.total, self.done = 1, 0

    def plan(self, total: int) -> None:
        self.total, self.done = max(1, total), 0

    def check(self) -> None:
        if self.should_stop is not None and self.should_stop():
            raise OperationCancelledError("merge cancelled on request")

    def advance(self, loss: torch.Tensor | float | None = None, units: int = 1) -> None:
        self.done = min(self.total, self.done + units)
        if self.callback is not None:
            fraction = self.offset + self.share * self.done / self.total
            self.callback(fraction, None if loss is None else float(loss))

    def skip_to(self, done: int) -> None:
        """Count work that will not run (epochs saved by early stopping) as done."""
        self.done = min(self.total, max(self.done, done))

    def finish(self) -> None:
        self.done = self.total
        if self.callback is not None:
            self.callback(1.0, None)


class _PlannerMethod(nn.Module):
    """Lets `functional_call` (which only calls `forward`) run one method of a planner."""

    def __init__(self, planner: Planner, method: str) -> None:
        super().__init__()
        self.planner = planner
        self.method = method

    def forward(self, *args: Any, **kwargs: Any) -> Any:
        return getattr(self.planner, self.method)(*args, **kwargs)


@dataclass
class MethodOutput:
    """A method's answer: merged parameters, learned weights (None if closed-form), history."""

    parameters: dict[str, torch.Tensor]
    weights: dict[str, dict[str, float]] | None
    history: list[dict[str, Any]]
    selected: dict[str, Any] = field(default_factory=dict)  # e.g. the lambda picked
    # The merge as it stood before a fine-tune changed it (None: nothing was fine-tuned).
    before_finetune: dict[str, torch.Tensor] | None = None


@dataclass
class MergeContext:
    """The inputs of one stage's merge; `model` holds theta_0 and is only called functionally.

    The stage (default: the last, whose loss is L_total) merges its own parameters
    (`stage_parameters`) from `members` and trains on its own loss; every other
    parameter is fixed: an earlier stage's at its merged value (`earlier`), a later
    stage's at theta_0 (an earlier stage's loss never reads it).
    """

    theta0: Checkpoint
    members: list[Checkpoint]
    labels: list[str]
    model: Planner
    train: SampleSet
    val: SampleSet
    device: torch.device
    progress: Progress
    batch_size: int
    max_neighbors: int | None
    seed: int
    stage: str = ""
    earlier: Mapping[str, torch.Tensor] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.stage = self.stage or self.model.stages[-1]
        self._loss_module = _PlannerMethod(self.model, "loss")
        self.parameter_names = self.model.stage_parameters(self.stage)
        merged_here = set(self.parameter_names)
        parameter_names = {name for name, _ in self.model.named_parameters()}
        # Buffers (if a backbone has any) are not merged: they stay theta_0's.
        self.fixed = {
            name: self.earlier.get(name, tensor).to(self.device)
            for name, tensor in self.theta0.state.items()
            if name not in merged_here
        }
        self.buffers = {name: t for name, t in self.fixed.items() if name not in parameter_names}

    @property
    def pool_size(self) -> int:
        return len(self.members)

    @property
    def is_last_stage(self) -> bool:
        return self.stage == self.model.stages[-1]

    @property
    def criterion(self) -> str:
        """What `val_score` measures: the plan's ADE, or an earlier stage's own loss."""
        return "val_ade" if self.is_last_stage else "val_loss"

    def task_vectors(self, granularity: str) -> TaskVectors:
        groups = parameter_groups(self.model, granularity)
        return TaskVectors(
            self.theta0.state,
            [member.state for member in self.members],
            {name: groups[name] for name in self.parameter_names},
            self.device,
        )

    def _frozen_forecasts(self, samples: SampleSet) -> np.ndarray | None:
        """The stage's frozen forecasts of `samples`, at the fixed (earlier merged) values."""
        tensors = {f"planner.{name}": t for name, t in self.fixed.items()}
        forecasts: np.ndarray | None = functional_call(
            _PlannerMethod(self.model, "frozen_forecasts"),
            tensors,
            (samples, self.stage),
            {
                "batch_size": self.batch_size,
                "max_neighbors": self.max_neighbors,
                "device": self.device,
            },
        )
        return forecasts

    @cached_property
    def train_forecasts(self) -> np.ndarray | None:
        return self._frozen_forecasts(self.train)

    @cached_property
    def val_forecasts(self) -> np.ndarray | None:
        return self._frozen_forecasts(self.val)

    def train_batches(self, epoch: int) -> Iterator[Batch]:
        generator = np.random.default_rng([self.seed, epoch])
        for batch in iterate_batches(
            self.train,
            self.batch_size,
            shuffle=True,
            generator=generator,
            max_neighbors=self.max_neighbors,
            neighbor_forecast=self.train_forecasts,
        ):
            yield batch.to(self.device)

    def steps_per_epoch(self) -> int:
        return -(-len(self.train) // self.batch_size)

    def loss_with(self, parameters: Mapping[str, torch.Tensor], batch: Batch) -> torch.Tensor:
        """The stage's loss with its parameters at `parameters` (differentiable through them)."""
        tensors = {f"planner.{name}": t for name, t in self.fixed.items()}
        tensors.update({f"planner.{name}": t for name, t in parameters.items()})
        return functional_call(self._loss_module, tensors, (batch, self.stage))

    def plan_with(self, parameters: Mapping[str, torch.Tensor], batch: Batch) -> torch.Tensor:
        """The plan of the model whose stage parameters are `parameters`."""
        tensors = {**self.fixed, **parameters}
        return functional_call(self.model, tensors, (batch,))

    def val_score(self, parameters: Mapping[str, torch.Tensor]) -> float:
        """The selection criterion on the target validation split (lower is better).

        The last stage is scored by what `/plan` serves, the plan's ADE; an earlier stage
        (the forecaster) by its own loss, since its plan is not merged yet.
        """
        self.model.eval()
        if self.is_last_stage:
            return mean_plan_ade(
                lambda batch: self.plan_with(parameters, batch),
                self.val,
                batch_size=self.batch_size,
                max_neighbors=self.max_neighbors,
                device=self.device,
                neighbor_forecast=self.val_forecasts,
            )
        if len(self.val) == 0:
            raise InvalidParameterError("the target validation split has no samples to select with")
        total = torch.zeros((), device=self.device)
        with torch.no_grad():
            for batch in iterate_batches(
                self.val, self.batch_size, max_neighbors=self.max_neighbors
            ):
                total += self.loss_with(parameters, batch.to(self.device)) * len(batch)
        return float(total) / len(self.val)

    def full_state(self, parameters: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """A complete state dict on the CPU, in theta_0's key order and dtypes."""
        state = {}
        for name, reference in self.theta0.state.items():
            tensor = parameters[name] if name in parameters else self.fixed[name]
            state[name] = tensor.detach().to("cpu", reference.dtype).clone().contiguous()
        return state
