"""`run_merge`: one merge of a pool for a target, whatever the method."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch

from immp_core.checkpoints import Checkpoint, state_sha256
from immp_core.data.samples import SampleSet
from immp_core.merge.compatibility import check_compatible, member_labels
from immp_core.merge.context import MergeContext, Progress, ProgressCallback, StopCallback
from immp_core.merge.registry import merge_method


@dataclass
class MergeResult:
    """The merged state, the learned weights (None for closed-form), lineage and history."""

    state: dict[str, torch.Tensor]
    weights: dict[str, dict[str, float]] | None  # member label -> group -> weight
    lineage: dict[str, Any]
    history: list[dict[str, Any]]
    state_before_finetune: dict[str, torch.Tensor] | None = None  # None: not fine-tuned


def run_merge(
    method: str,
    theta0: Checkpoint,
    members: Sequence[Checkpoint],
    target_train: SampleSet,
    target_val: SampleSet,
    params: dict[str, Any] | None = None,
    *,
    progress: ProgressCallback | None = None,
    should_stop: StopCallback | None = None,
    device: torch.device | str = "cpu",
) -> MergeResult:
    """Merge `members` (all trained from `theta0`) for the target given by its splits.

    `progress(fraction, loss)` is called after every step; `should_stop()` is polled
    before every step and, when true, ends the merge with OperationCancelledError.
    """
    plugin = merge_method(method)
    resolved = plugin.resolve(params)
    theta0_sha = check_compatible(theta0, members)
    device = torch.device(device)
    context = MergeContext(
        theta0=theta0,
        members=list(members),
        labels=member_labels(members),
        model=theta0.build_model().to(device),
        train=target_train,
        val=target_val,
        device=device,
        progress=Progress(progress, should_stop),
        batch_size=resolved["batch_size"],
        max_neighbors=resolved["max_neighbors"],
        seed=resolved["seed"],
    )
    # Seeded for backbones that draw from torch's RNG (dropout); the caller's RNG is restored.
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(resolved["seed"])
        output = plugin.run(context, resolved)
    state = context.full_state(output.parameters)
    context.progress.finish()
    lineage = {
        "method": method,
        "params": resolved,
        "architecture": theta0.architecture,
        "theta0_sha256": theta0_sha,
        "members": [
            {
                "label": label,
                "domain": ckpt.meta.domain,
                "component": ckpt.meta.component,
                "selection": ckpt.meta.selection,
                "epoch": ckpt.meta.epoch,
                "state_sha256": state_sha256(ckpt.state),
            }
            for label, ckpt in zip(context.labels, members, strict=True)
        ],
        "weights": output.weights,
        "selected": output.selected,
    }
    before = None if output.before_finetune is None else context.full_state(output.before_finetune)
    return MergeResult(state, output.weights, lineage, output.history, before)
