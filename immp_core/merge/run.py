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

    Members with identical tensors merge as one (the first of them): a pool that holds
    one state twice would otherwise weigh it twice in averaging and in TIES's sign vote.
    The lineage lists every given member with the label it merged as.
    `progress(fraction, loss)` is called after every step; `should_stop()` is polled
    before every step and, when true, ends the merge with OperationCancelledError.
    """
    plugin = merge_method(method)
    resolved = plugin.resolve(params)
    theta0_sha = check_compatible(theta0, members)
    device = torch.device(device)
    labels = member_labels(members)
    hashes = [state_sha256(ckpt.state) for ckpt in members]
    first_of: dict[str, int] = {}
    for index, state_hash in enumerate(hashes):
        first_of.setdefault(state_hash, index)
    distinct = sorted(first_of.values())
    context = MergeContext(
        theta0=theta0,
        members=[members[i] for i in distinct],
        labels=[labels[i] for i in distinct],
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
                "state_sha256": state_hash,
                "merged_as": labels[first_of[state_hash]],
            }
            for label, ckpt, state_hash in zip(labels, members, hashes, strict=True)
        ],
        "distinct_members": len(distinct),
        "weights": output.weights,
        "selected": output.selected,
    }
    before = None if output.before_finetune is None else context.full_state(output.before_finetune)
    return MergeResult(state, output.weights, lineage, output.history, before)
