"""Task vectors tau_i = theta_i - theta_0, stacked once per parameter group into (P, N_g) blocks.

A merge with weights w (P, G) is theta_g = theta_0,g + w[:, g] @ tau_g: one matrix product
per group builds every merged tensor of that group as views of one flat vector, so a
learned-merge step costs G products on top of the model's own forward and backward, and
memory grows with the pool only by the blocks themselves (P x number of scalars).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch

from immp_core.errors import UnknownNameError
from immp_core.models.base import Planner

GRANULARITIES = ("model", "module", "parameter")


def parameter_groups(model: Planner, granularity: str) -> dict[str, str]:
    """The group key of every parameter: one group ("model"), its module group, or itself."""
    names = [name for name, _ in model.named_parameters()]
    if granularity == "model":
        return dict.fromkeys(names, "model")
    if granularity == "module":
        return {name: model.module_group(name).value for name in names}
    if granularity == "parameter":
        return {name: name for name in names}
    known = ", ".join(GRANULARITIES)
    raise UnknownNameError(f"unknown merge granularity '{granularity}' (known: {known})")


@dataclass
class GroupBlock:
    """One group's tensors flattened side by side: theta_0 (N,) and the task vectors (P, N)."""

    names: list[str]
    shapes: list[torch.Size]
    base: torch.Tensor
    tau: torch.Tensor

    @property
    def sizes(self) -> list[int]:
        return [shape.numel() for shape in self.shapes]


class TaskVectors:
    """The pool's task vectors, one block per group, on one device."""

    def __init__(
        self,
        theta0: Mapping[str, torch.Tensor],
        members: Sequence[Mapping[str, torch.Tensor]],
        groups: Mapping[str, str],
        device: torch.device | str = "cpu",
    ) -> None:
        self.pool_size = len(members)
        self.groups: list[str] = list(dict.fromkeys(groups.values()))
        self.blocks: dict[str, GroupBlock] = {}
        for group in self.groups:
            names = [name for name, g in groups.items() if g == group]
            shapes = [theta0[name].shape for name in names]
            sizes = [shape.numel() for shape in shapes]
            base = torch.cat([theta0[name].detach().reshape(-1).float() for name in names])
            # Filled row by row so no second copy of the pool's states is ever materialised.
            tau = torch.empty((self.pool_size, sum(sizes)), dtype=torch.float32)
            for row, member in enumerate(members):
                offset = 0
                for name, size in zip(names, sizes, strict=True):
                    tau[row, offset : offset + size] = (
                        member[name].detach().reshape(-1).float()
                        - theta0[name].detach().reshape(-1).float()
                    )
                    offset += size
            self.blocks[group] = GroupBlock(names, shapes, base.to(device), tau.to(device))

    def assemble(self, deltas: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """theta_0 + delta per group (delta: (N_g,) flat), split back into named tensors."""
        tensors: dict[str, torch.Tensor] = {}
        for group, block in self.blocks.items():
            flat = block.base + deltas[group]
            for name, shape, piece in zip(
                block.names, block.shapes, torch.split(flat, block.sizes), strict=True
            ):
                tensors[name] = piece.view(shape)
        return tensors

    def merge(self, weights: torch.Tensor) -> dict[str, torch.Tensor]:
        """Merged tensors for weights (P, G), columns in `self.groups` order; differentiable."""
        return self.assemble(
            {group: weights[:, j] @ self.blocks[group].tau for j, group in enumerate(self.groups)}
        )
