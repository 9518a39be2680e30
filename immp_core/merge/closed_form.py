"""Closed-form merges: theta_0 + lambda * combine(tau), lambda picked on target validation.

Averaging, task arithmetic and TIES are configurations of this one class: each brings
its `combine` (a rule mapping the (P, N) block of all task vectors to one (N,) vector)
and its lambda candidates. Every candidate is scored on the target validation split (the
plan's ADE; an earlier stage such as the forecaster by its own loss) and the lowest
wins; with a single candidate nothing is chosen. Stage-wise backbones run this once per
stage, each over that stage's own checkpoints.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from immp_core.merge.context import MergeContext, MethodOutput
from immp_core.merge.registry import MergeMethod, MethodParameter

Combine = Callable[[torch.Tensor, dict[str, Any]], torch.Tensor]
LambdaCandidates = Callable[[int, dict[str, Any]], list[float]]


class ClosedFormMerge(MergeMethod):
    learned = False

    def __init__(
        self,
        name: str,
        summary: str,
        reference: str,
        parameters: tuple[MethodParameter, ...],
        combine: Combine,
        lambdas: LambdaCandidates,
    ) -> None:
        self.name, self.summary, self.reference = name, summary, reference
        self.parameters = parameters
        self.combine = combine
        self.lambdas = lambdas

    def run(self, context: MergeContext, params: dict[str, Any]) -> MethodOutput:
        # Whole-model grouping: every rule here works per scalar, and TIES trims per checkpoint.
        vectors = context.task_vectors("model")
        combined = self.combine(vectors.blocks["model"].tau, params)
        candidates = self.lambdas(context.pool_size, params)
        context.progress.plan(len(candidates))
        history: list[dict[str, Any]] = []
        best: tuple[float, float] | None = None
        for scale in candidates:
            context.progress.check()
            score = context.val_score(vectors.assemble({"model": scale * combined}))
            history.append({"phase": "select", "lambda": scale, context.criterion: score})
            if best is None or score < best[0]:
                best = (score, scale)
            context.progress.advance()
        assert best is not None  # every method offers at least one candidate
        best_score, best_scale = best
        return MethodOutput(
            parameters=vectors.assemble({"model": best_scale * combined}),
            weights=None,
            history=history,
            selected={"lambda": best_scale, context.criterion: best_score},
        )


def log_grid(high: float, low: float, size: int) -> list[float]:
    """`size` values from `high` down to `low`, evenly spaced in log scale, then 0.

    Zero (theta_0 itself) closes every grid: when the pool's task vectors only hurt on
    the target, the choice can say so instead of stopping at the smallest scale tried.
    """
    if size == 1 or high == low:
        return [high, 0.0]
    ratio = (low / high) ** (1.0 / (size - 1))
    return [*(high * ratio**i for i in range(size)), 0.0]
