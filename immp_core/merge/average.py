"""Averaging (model soup): the mean of the members, theta_0 + mean_i tau_i."""

from __future__ import annotations

from typing import Any

import torch

from immp_core.merge.closed_form import ClosedFormMerge
from immp_core.merge.registry import register


def mean_task_vector(tau: torch.Tensor, params: dict[str, Any]) -> torch.Tensor:
    return tau.mean(dim=0)


register(
    ClosedFormMerge(
        name="average",
        summary="parameter-wise mean of the pool's checkpoints",
        reference="Wortsman et al., Model soups, ICML 2022",
        parameters=(),
        combine=mean_task_vector,
        lambdas=lambda pool_size, params: [1.0],
    )
)
