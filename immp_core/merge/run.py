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
from immp_core.merge.stages import merge_stages, qualified_group


@dataclass
class MergeResult:
    """The merged state, the learned weights (None for closed-form), lineage and history."""

    state: dict[str, torch.Tensor]
    # member label -> group -> weight; an earlier stage's groups read "forecaster/surr".
    weights: dict[str, dict[str, float]] | None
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
    model = theta0.build_model().to(device)
    stages = merge_stages(model, [members[i] for i in distinct], [labels[i] for i in distinct])
    progress_tracker = Progress(progress, should_stop)
    merged: dict[str, torch.Tensor] = {}
    weights: dict[str, dict[str, float]] | None = None
    history: list[dict[str, Any]] = []
    selected: dict[str, Any] = {}
    context = None
    for index, stage in enumerate(stages):
        progress_tracker.begin_stage(index, len(stages))
        context = MergeContext(
            theta0=theta0,
            members=stage.members,
            labels=stage.labels,
            model=model,
            train=target_train,
            val=target_val,
            device=device,
            progress=progress_tracker,
            batch_size=resolved["batch_size"],
            max_neighbors=resolved["max_neighbors"],
            seed=resolved["seed"],
            stage=stage.name,
            earlier=merged,
        )
        # Seeded for backbones that draw from torch's RNG (dropout); the caller's RNG is
        # restored.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(resolved["seed"])
            output = plugin.run(context, resolved)
        # Only the stage's own parameters: the later stages read them as fixed.
        merged = {**merged, **{name: output.parameters[name] for name in context.parameter_names}}
        history.extend({**entry, "stage": stage.name} for entry in output.history)
        if stage.name == model.stages[-1]:
            selected.update(output.selected)
        else:
            selected[stage.name] = output.selected
        if output.weights is not None:
            weights = weights or {}
            for label, row in output.weights.items():
                weights.setdefault(label, {}).update(
                    {qualified_group(stage.name, g, model.stages[-1]): w for g, w in row.items()}
                )
    assert context is not None  # every backbone has at least one stage
    state = context.full_state(merged)
    progress_tracker.finish()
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
        "stages": [
            {"stage": stage.name, "members": stage.labels, "carried": stage.carried}
            for stage in stages
        ],
        "weights": weights,
        "selected": selected,
    }
    # Only the last stage fine-tunes; the earlier stages' merges are in its fixed tensors.
    before = None if output.before_finetune is None else context.full_state(output.before_finetune)
    return MergeResult(state, weights, lineage, history, before)
