"""Which checkpoints merge together: one architecture and config, one theta_0, same tensors."""

from __future__ import annotations

from collections.abc import Sequence

from immp_core.checkpoints import Checkpoint, state_sha256
from immp_core.errors import IncompatibleCheckpointsError
from immp_core.models.registry import architecture_class


def member_label(ckpt: Checkpoint) -> str:
    """A readable name for a pool member: domain, selection (epoch for interval checkpoints).

    The training stage is named only when it is not the last one (e.g. a forecaster
    checkpoint of a two-stage backbone), since nearly every member comes from the last.
    """
    meta = ckpt.meta
    stage = (
        ""
        if meta.component == architecture_class(ckpt.architecture).stages[-1]
        else (f"{meta.component}/")
    )
    label = f"{meta.domain}/{stage}{meta.selection}"
    return f"{label}@{meta.epoch}" if meta.selection == "epoch" else label


def member_labels(members: Sequence[Checkpoint]) -> list[str]:
    """Labels of all members, numbered where two would read the same."""
    labels = [member_label(ckpt) for ckpt in members]
    seen: dict[str, int] = {}
    unique = []
    for label in labels:
        seen[label] = seen.get(label, 0) + 1
        unique.append(label if labels.count(label) == 1 else f"{label}#{seen[label]}")
    return unique


def check_compatible(theta0: Checkpoint, members: Sequence[Checkpoint]) -> str:
    """theta_0's state_sha256 when every member started from it; else a clear refusal."""
    if not members:
        raise IncompatibleCheckpointsError("a merge needs at least one pool member")
    reference = state_sha256(theta0.state)
    shapes = {name: tuple(t.shape) for name, t in theta0.state.items()}
    for ckpt in members:
        if ckpt.architecture != theta0.architecture:
            raise IncompatibleCheckpointsError(
                f"member '{ckpt.meta.domain}/{ckpt.meta.selection}' is a '{ckpt.architecture}' "
                f"checkpoint, theta_0 is '{theta0.architecture}': only one architecture merges "
                "at a time"
            )
    for label, ckpt in zip(member_labels(members), members, strict=True):
        if ckpt.config != theta0.config:
            raise IncompatibleCheckpointsError(
                f"member '{label}' has config {ckpt.config}, theta_0 has {theta0.config}"
            )
        if ckpt.meta.theta0_sha256 != reference:
            raise IncompatibleCheckpointsError(
                f"member '{label}' started from theta_0 {ckpt.meta.theta0_sha256[:12]}..., "
                f"not from this pool's theta_0 {reference[:12]}...: task vectors of different "
                "initialisations do not add up"
            )
        found = {name: tuple(t.shape) for name, t in ckpt.state.items()}
        if found != shapes:
            raise IncompatibleCheckpointsError(
                f"member '{label}' has tensors of other names or shapes than theta_0"
            )
    return reference
