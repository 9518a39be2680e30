"""Stage-wise merging: which pool members and which tensors each training stage merges.

A backbone that trains in stages (GameTheoretic: the forecaster, then the planner with
the forecaster frozen) is merged the same way, stage by stage (paper suppl. C: weights
learn "based on the loss of the target domain in the original planning model"): the
forecaster's tensors from the forecaster checkpoints with the forecaster's loss, then
the planner's tensors from the planner checkpoints with the planner's loss, on the
forecasts of the merged forecaster. Each stage has its own weight table. A backbone
trained in one stage (DIPP) has one pool and one loss, as before.

A stage whose own checkpoints are missing from the pool (a pool of planner checkpoints
only, as pools were before forecaster checkpoints were kept) merges the copies its
later-stage members carry: a planner checkpoint holds the forecaster it was trained
with, frozen. Those copies keep the carrying member's label, and identical copies (all
planner checkpoints of one source carry one forecaster) count once.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from immp_core.checkpoints import Checkpoint, state_sha256
from immp_core.errors import IncompatibleCheckpointsError
from immp_core.merge.compatibility import member_labels
from immp_core.models.base import Planner


@dataclass
class MergeStage:
    """One training stage's share of a merge: its members and their labels."""

    name: str
    members: list[Checkpoint]
    labels: list[str]
    carried: bool  # True: the members are later-stage checkpoints carrying this stage


def merge_stages(
    model: Planner, members: Sequence[Checkpoint], labels: Sequence[str] | None = None
) -> list[MergeStage]:
    """The stages in training order, each with the pool members that merge its tensors.

    `members` are distinct states; carried copies of one stage's tensors (every planner
    checkpoint of a domain carries the same frozen forecaster) count once.
    """
    label_of = dict(zip(map(id, members), labels or member_labels(members), strict=True))
    unknown = sorted({m.meta.component for m in members} - set(model.stages))
    if unknown:
        raise IncompatibleCheckpointsError(
            f"members of component {unknown} are no stage of '{model.architecture}' "
            f"(stages: {', '.join(model.stages)})"
        )
    last = model.stages[-1]
    if not any(m.meta.component == last for m in members):
        raise IncompatibleCheckpointsError(
            f"a '{model.architecture}' merge needs at least one '{last}' checkpoint; "
            "the pool holds only earlier-stage ones"
        )
    stages = []
    for position, stage in enumerate(model.stages):
        own = [m for m in members if m.meta.component == stage]
        later = set(model.stages[position + 1 :])
        chosen = own or _distinct_in(
            [m for m in members if m.meta.component in later], model.stage_parameters(stage)
        )
        stages.append(MergeStage(stage, chosen, [label_of[id(m)] for m in chosen], carried=not own))
    return stages


def _distinct_in(members: list[Checkpoint], names: list[str]) -> list[Checkpoint]:
    """The first member of each distinct set of `names` tensors."""
    first: dict[str, Checkpoint] = {}
    for member in members:
        first.setdefault(state_sha256({name: member.state[name] for name in names}), member)
    return list(first.values())


def qualified_group(stage: str, group: str, last_stage: str) -> str:
    """The key of a stage's weight column in the merged model's one weight table.

    Last-stage groups keep their plain name ("ego", "surr", ...); earlier stages' are
    prefixed ("forecaster/surr"), so one member row can hold both tables' weights.
    """
    return group if stage == last_stage else f"{stage}/{group}"


def weight_tables(
    weights: Mapping[str, Mapping[str, float]], last_stage: str
) -> dict[str, dict[str, dict[str, float]]]:
    """The one weight table split back per stage: stage -> member label -> group -> w."""
    tables: dict[str, dict[str, dict[str, float]]] = {}
    for label, row in weights.items():
        for key, value in row.items():
            stage, sep, group = key.partition("/")
            if not sep:
                stage, group = last_stage, key
            tables.setdefault(stage, {}).setdefault(label, {})[group] = value
    return tables
