"""Model cards: what a merged model is made of, how it was made and how well it does.

One card per model, built from the registry rows only (the model, its job, its member
checkpoints and its target dataset), as JSON or Markdown. Metrics are shown as they were
recorded: jobs that evaluated on target val and test (with constant velocity and the
best member chosen on val) and older jobs that evaluated the merge and the best single
member on test only.
"""

from __future__ import annotations

from typing import Any

from immp_core.data.provenance import provenance
from service.errors import NotFoundError
from service.stores.metadata import MetadataStore
from service.stores.records import CheckpointRecord, ModelRecord

METRIC_COLUMNS = ("ade", "fde", "mr", "cr")
SPLITS = ("target_val", "target_test")
UNRECORDED = "not recorded (an uploaded recording: its licence is the uploader's)"


def _evaluation(metrics: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Per split: `samples` and the metrics of every planner evaluated on it."""
    if any(split in metrics for split in SPLITS):
        return {
            split: {
                "samples": metrics[split].get("samples"),
                "planners": {
                    name: values
                    for name, values in metrics[split].items()
                    if isinstance(values, dict) and name != "change_vs"
                },
            }
            for split in SPLITS
            if isinstance(metrics.get(split), dict)
        }
    if "merged" not in metrics:
        return {}
    planners = {"merged": metrics["merged"]}
    if "best_single" in metrics:
        planners["best_single"] = metrics["best_single"]["metrics"]
    return {"target_test": {"samples": metrics.get("samples"), "planners": planners}}


# The alternatives a verdict sets the merged planner against, as the job's `change_vs`
# names them, and how the card says them.
VERDICT_ALTERNATIVES = {
    "constant_velocity": "constant velocity",
    "best_member": "the pool's best member (chosen on val)",
    "merged_before_finetune": "the merge before its fine-tune",
}


def merge_verdict(metrics: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Per split: the merged ADE's change against each alternative (negative: the merge
    is better), and whether the merged planner trained on that split."""
    verdict = {}
    for split in SPLITS:
        block = metrics.get(split)
        if not isinstance(block, dict) or not isinstance(block.get("change_vs"), dict):
            continue
        verdict[split] = {
            "samples": block.get("samples"),
            "held_out": "merged" not in block.get("in_sample", []),
            "ade_change_vs": {
                name: block["change_vs"][name]
                for name in VERDICT_ALTERNATIVES
                if block["change_vs"].get(name) is not None
            },
        }
    return verdict


def verdict_lines(card: dict[str, Any]) -> list[str]:
    """One sentence per split: how the merged planner's ADE compares with each alternative."""
    lines = []
    for split, block in card["verdict"].items():
        changes = [
            f"{abs(change) * 100:.1f} % {'below' if change < 0 else 'above'} "
            f"{VERDICT_ALTERNATIVES[name]}"
            for name, change in block["ade_change_vs"].items()
        ]
        where = f"On target {split.removeprefix('target_')} ({block['samples']} windows"
        where += ")" if block["held_out"] else "; not held out: the merged planner trained on it)"
        lines.append(f"- {where}, the merged planner's ADE is " + ", ".join(changes) + ".")
    return lines


def _best_member(metrics: dict[str, Any]) -> dict[str, Any] | None:
    best = metrics.get("best_member") or metrics.get("best_single")
    if not isinstance(best, dict):
        return None
    return {key: best[key] for key in ("checkpoint_id", "label", "rule") if key in best}


def _member_rows(store: MetadataStore, lineage: dict[str, Any]) -> list[dict[str, Any]]:
    rows = []
    for member in lineage.get("members", []):
        origin = provenance(member.get("domain", ""))
        rows.append(
            {
                "checkpoint_id": member.get("checkpoint_id"),
                "label": member.get("label"),
                "domain": member.get("domain"),
                "selection": member.get("selection"),
                "epoch": member.get("epoch"),
                "source": None if origin is None else origin.source,
                "licence": None if origin is None else origin.licence,
            }
        )
    return rows


def _weights(model: ModelRecord, members: list[dict[str, Any]]) -> dict[str, Any] | None:
    if not model.weights:
        return None
    labels = {m["checkpoint_id"]: m["label"] for m in members}
    groups = sorted({group for per_group in model.weights.values() for group in per_group})
    return {
        "groups": groups,
        "by_member": {
            labels.get(checkpoint_id) or checkpoint_id: per_group
            for checkpoint_id, per_group in model.weights.items()
        },
    }


def _target(store: MetadataStore, dataset_id: str | None) -> dict[str, Any] | None:
    if dataset_id is None:
        return None
    try:
        dataset = store.get_dataset(dataset_id)
    except NotFoundError:
        return {"dataset_id": dataset_id, "source": "deleted", "licence": UNRECORDED}
    return {
        "dataset_id": dataset.id,
        "name": dataset.name,
        "fps": dataset.fps,
        "sha256": dataset.sha256,
        "samples": dataset.splits,
        "uploaded_at": dataset.created_at.isoformat(),
        "source": f"uploaded table '{dataset.name}', cut in time 60 / 20 / 20 %",
        "licence": UNRECORDED,
    }


def _budget(store: MetadataStore, model: ModelRecord, members: int) -> dict[str, Any]:
    budget: dict[str, Any] = {"members": members, "params": model.lineage.get("params", {})}
    if model.job_id is not None:
        job = store.get_job(model.job_id)
        if job.started_at is not None and job.finished_at is not None:
            budget["job_wall_seconds"] = round(
                (job.finished_at - job.started_at).total_seconds(), 1
            )
    return budget


def model_card(store: MetadataStore, model: ModelRecord) -> dict[str, Any]:
    """The card of one merged model as JSON-ready data."""
    checkpoint: CheckpointRecord = store.get_checkpoint(model.checkpoint_id)
    named = store.find_model_version(model.id)
    members = _member_rows(store, model.lineage)
    return {
        "model": {
            "id": model.id,
            "ref": None if named is None else f"{named.name}@{named.version}",
            "created_at": model.created_at.isoformat(),
            "architecture": checkpoint.architecture,
            "config": checkpoint.config,
            "checkpoint_id": checkpoint.id,
            "sha256": checkpoint.sha256,
            "job_id": model.job_id,
        },
        "method": model.lineage.get("method"),
        "budget": _budget(store, model, len(members)),
        "members": members,
        "weights": _weights(model, members),
        "evaluation": _evaluation(model.metrics),
        "verdict": merge_verdict(model.metrics),
        "best_member": _best_member(model.metrics),
        "target": _target(store, model.lineage.get("target_dataset_id")),
    }


def _md_table(headers: list[str], rows: list[list[Any]]) -> str:
    def cell(value: Any) -> str:
        if isinstance(value, float):
            return f"{value:.4g}"
        return "-" if value is None else str(value).replace("|", "\\|")

    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def evaluation_rows(card: dict[str, Any]) -> list[list[Any]]:
    """[split, planner, samples, ADE, FDE, MR, CR] rows of a card's evaluation."""
    return [
        [split.removeprefix("target_"), planner, block["samples"]]
        + [values.get(key) for key in METRIC_COLUMNS]
        for split, block in card["evaluation"].items()
        for planner, values in block["planners"].items()
    ]


def weight_rows(card: dict[str, Any]) -> list[list[Any]]:
    weights = card["weights"]
    if weights is None:
        return []
    return [
        [member] + [per_group.get(group) for group in weights["groups"]]
        for member, per_group in weights["by_member"].items()
    ]


def data_rows(card: dict[str, Any]) -> list[list[Any]]:
    """[data, role, source, licence]: each member domain once, then the target."""
    seen: dict[str, dict[str, Any]] = {}
    for member in card["members"]:
        seen.setdefault(member["domain"], member)
    rows = [
        [domain, "pool member", m["source"] or "not a shipped domain", m["licence"] or "unknown"]
        for domain, m in seen.items()
    ]
    target = card["target"]
    if target is not None:
        rows.append(
            [
                target.get("name", target["dataset_id"]),
                "target",
                target["source"],
                target["licence"],
            ]
        )
    return rows


def card_markdown(card: dict[str, Any]) -> str:
    model = card["model"]
    title = model["ref"] or model["id"]
    best = card["best_member"]
    parts = [
        f"# Model card: {title}",
        "",
        f"- id `{model['id']}`, {model['architecture']} planner, created {model['created_at']}",
        f"- weights: checkpoint `{model['checkpoint_id']}` (sha256 `{model['sha256']}`)",
        f"- made by merge job `{model['job_id']}` with method `{card['method']}`",
        f"- budget: {card['budget']['members']} members; "
        + ", ".join(f"{key} = {value}" for key, value in card["budget"]["params"].items())
        + (
            f", {card['budget']['job_wall_seconds']} s of job time"
            if "job_wall_seconds" in card["budget"]
            else ""
        ),
        "",
        "## Members",
        "",
        _md_table(
            ["label", "domain", "selection", "epoch", "checkpoint"],
            [
                [m["label"], m["domain"], m["selection"], m["epoch"], m["checkpoint_id"]]
                for m in card["members"]
            ],
        ),
        "",
        "## Learned merge weights",
        "",
    ]
    if card["weights"] is None:
        parts.append("None: a closed-form merge.")
    else:
        parts.append(_md_table(["member", *card["weights"]["groups"]], weight_rows(card)))
    parts += ["", "## Did the merge help?", ""]
    parts += verdict_lines(card) or ["Not recorded: the job evaluated no alternative."]
    parts += ["", "## Evaluation on the target", ""]
    if best is not None:
        parts += [f"Best member: {best.get('label')} ({best.get('rule')}).", ""]
    parts.append(
        _md_table(["split", "planner", "samples", "ADE", "FDE", "MR", "CR"], evaluation_rows(card))
    )
    parts += [
        "",
        "## Data: provenance and licence",
        "",
        _md_table(["data", "role", "source", "licence"], data_rows(card)),
        "",
    ]
    return "\n".join(parts)
