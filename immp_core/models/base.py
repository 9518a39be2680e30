"""The contract every planner backbone fulfils: config, forward, loss, module groups."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import asdict
from enum import StrEnum
from typing import Any, ClassVar, Self

import numpy as np
import torch
from torch import nn

from immp_core.data.batch import Batch
from immp_core.data.samples import SampleSet
from immp_core.errors import UnknownNameError
from immp_core.memory import release_freed_memory, retain_freed_memory


class ModuleGroup(StrEnum):
    """The paper's parameter partition: ego history, surrounding agents, interaction, else."""

    EGO = "ego"
    SURR = "surr"
    INTER = "inter"
    ELSE = "else"


class Planner(nn.Module, ABC):
    """A planner maps a Batch to a 12-step ego plan in the ego frame.

    Subclasses set `architecture` (the registry name) and `config_class` (a dataclass),
    build their modules from `self.config`, and declare `module_group` for every
    parameter name. Training may run in `stages` (e.g. a forecaster before the planner);
    `stage_parameters(stage)` names what trains in each, and `loss(batch, stage)` is
    the stage's objective. The last stage's loss is L_total, the loss IMMP merges with.
    """

    architecture: ClassVar[str]
    config_class: ClassVar[type]
    stages: ClassVar[tuple[str, ...]] = ("planner",)
    # The paper's per-backbone settings (suppl., Tab. "checkpoint pool" and merging):
    # pre-merging keeps every C-th epoch besides the best ADE/FDE/CR/MR checkpoints, and
    # the merge weights learn with Adam at this rate.
    checkpoint_interval: ClassVar[int] = 5
    merge_lr: ClassVar[float] = 1e-3

    def __init__(self, config: Any) -> None:
        super().__init__()
        self.config = config

    def train(self, mode: bool = True) -> Self:
        """Training mode; the process also keeps freed memory for the next step's tensors.

        Every training loop (pre-merging, merging, fine-tuning) enters training mode, so
        this one place spares all of them the page faults of `immp_core.memory`; leaving
        it (`eval()`, for validation after each epoch) hands the free pages back. Only
        leaving does: `/plan` puts an evaluating model in eval mode on every request.
        """
        if mode:
            retain_freed_memory()
        elif self.training:
            release_freed_memory()
        return super().train(mode)

    @abstractmethod
    def forward(self, batch: Batch) -> torch.Tensor:
        """(B, 12, 2) plan in the ego frame."""

    @abstractmethod
    def loss(self, batch: Batch, stage: str) -> torch.Tensor:
        """Scalar training objective of `stage`."""

    @abstractmethod
    def module_group(self, parameter_name: str) -> ModuleGroup:
        """The group of one parameter (every parameter is in exactly one group)."""

    def stage_prediction(
        self, batch: Batch, stage: str
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(prediction, target, mask) of what `stage` learns to predict (default: the plan).

        Pre-merging scores a stage's checkpoints by the ADE of this prediction.
        """
        plan = self(batch)
        return (
            plan,
            batch.ego_future,
            torch.ones(plan.shape[:-1], dtype=torch.bool, device=plan.device),
        )

    def frozen_forecasts(
        self,
        samples: SampleSet,
        stage: str,
        *,
        batch_size: int,
        max_neighbors: int | None,
        device: torch.device | str,
    ) -> np.ndarray | None:
        """What a part frozen while `stage` trains computes for every neighbour row of
        `samples`, (M, 12, 2), computed once so that batches carry it (`iterate_batches`'s
        `neighbor_forecast`, with the same `max_neighbors`) instead of every step
        recomputing it; None (the default) where `stage` reads no frozen forecast."""
        check_stage(self, stage)
        return None

    def stage_parameters(self, stage: str) -> list[str]:
        """Names of the parameters trained in `stage` (default: all)."""
        check_stage(self, stage)
        return [name for name, _ in self.named_parameters()]

    def module_groups(self) -> dict[str, ModuleGroup]:
        return {name: self.module_group(name) for name, _ in self.named_parameters()}

    def config_dict(self) -> dict[str, Any]:
        return asdict(self.config)


def check_stage(planner: Planner, stage: str) -> None:
    """Refuse a stage the planner does not have, naming the ones it has."""
    if stage not in planner.stages:
        known = ", ".join(planner.stages)
        raise UnknownNameError(f"unknown stage '{stage}' (known: {known})")


def group_by_prefix(groups: dict[str, ModuleGroup], parameter_name: str) -> ModuleGroup:
    """The group of the first prefix in `groups` that starts `parameter_name`."""
    for prefix, group in groups.items():
        if parameter_name.startswith(prefix):
            return group
    raise UnknownNameError(f"no module group for parameter '{parameter_name}'")
