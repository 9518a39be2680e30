"""The worker: given a job id, open its own stores, merge, evaluate, register the model.

Runs in a spawned process (never a forked one: the server's threads, sockets and any
CUDA context must not be copied). It shares nothing with the server but the database
and the blob store, and it writes every outcome, including its own failure, to the row.
"""

from __future__ import annotations

import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import timedelta
from typing import Any, Protocol

import torch

from immp_core.checkpoints import Checkpoint, CheckpointMeta, checkpoint_to_bytes, load_checkpoint
from immp_core.data.domains import split_tracks
from immp_core.data.readers.table import read_table
from immp_core.data.samples import SampleSet
from immp_core.device import resolve_device
from immp_core.errors import ImmpError, OperationCancelledError
from immp_core.merge import MergeResult, run_merge
from immp_core.merge.learned import FINETUNE_KEY_PREFIX
from immp_core.models.registry import architecture_class
from service.errors import JobTimeLimitError
from service.jobs.evaluation import evaluate_job
from service.jobs.reporter import LOG_LINES_KEPT, JobReporter, now
from service.stores.blobs import BlobStore, blob_store_for_url, sha256_hex
from service.stores.metadata import MetadataStore, metadata_store_for_url
from service.stores.records import DatasetRecord, JobResult, JobStatus, NewCheckpoint

# Share of the progress bar the merge itself takes; the evaluation follows.
MERGE_SHARE = 0.9


@dataclass
class JobInputs:
    dataset: DatasetRecord
    theta0_id: str
    theta0: Checkpoint
    member_ids: list[str]
    members: list[Checkpoint]
    splits: dict[str, SampleSet]


def main(
    job_id: str,
    database_url: str,
    blob_url: str,
    parent_pid: int,
    owner: str,
    lease_seconds: float,
) -> None:
    """Entry point of a spawned worker process: run the job claimed under `owner`."""
    run_job(
        metadata_store_for_url(database_url),
        blob_store_for_url(blob_url),
        job_id,
        JobClaim(owner, timedelta(seconds=lease_seconds), parent_pid),
    )


@dataclass(frozen=True)
class JobClaim:
    """Whose attempt this is: every write of the worker lands only while it still holds it."""

    owner: str
    lease: timedelta
    parent_pid: int


class JobProgress(Protocol):
    """Where a running merge reports to: the job's row, or the stream of a Ray task."""

    def log(self, message: str) -> None: ...

    def progress(self, fraction: float, loss: float | None) -> None: ...

    def should_stop(self) -> bool: ...


@dataclass
class JobOutcome:
    """What a merge job computed, before anything is stored: the merged file and its rows.

    Plain bytes and JSON-ready dicts, so it crosses from a Ray worker to the server intact.
    """

    data: bytes  # the merged checkpoint file
    meta: CheckpointMeta
    architecture: str
    config: dict[str, Any] | None
    lineage: dict[str, Any]
    weights: dict[str, dict[str, float]] | None
    evaluation: dict[str, Any]
    metrics: dict[str, Any]
    summary: str  # the log line that closes the job


def job_device(request: dict[str, Any], *, default: str | None) -> torch.device:
    """CUDA for a job that asks for a GPU (refused with the reason if there is none)."""
    return resolve_device("cuda" if request.get("gpu") else default)


def run_job(store: MetadataStore, blobs: BlobStore, job_id: str, claim: JobClaim) -> None:
    """Run one job to an end state; the row says succeeded, failed (why) or cancelled.

    A job cancelled or retaken meanwhile keeps what the canceller or new owner wrote:
    this worker's conditional writes no longer land, and it stops.
    """
    job = store.get_job(job_id)
    with JobReporter(store, job_id, claim.owner, claim.lease, claim.parent_pid) as reporter:
        try:
            reporter.log(f"attempt {job.attempts}: loading the pool and the target dataset")
            phase = time.perf_counter()
            inputs = load_inputs(store, blobs, job.request)
            reporter.log(f"loaded in {time.perf_counter() - phase:.1f} s")
            outcome = compute_job(
                job_id, job.request, inputs, reporter, job_device(job.request, default=None)
            )
            reporter.check_parent()
            succeed(store, blobs, job_id, claim.owner, reporter, outcome)
        except OperationCancelledError:
            stopped(store, job_id, claim.owner, reporter)
        except ImmpError as exc:
            fail(store, job_id, claim.owner, reporter, f"{exc.code}: {exc.message}")
        except Exception as exc:  # the row must say why, whatever broke
            reporter.lines.extend(traceback.format_exc().splitlines()[-12:])
            fail(store, job_id, claim.owner, reporter, internal_error(exc))


def compute_job(
    job_id: str,
    request: dict[str, Any],
    inputs: JobInputs,
    report: JobProgress,
    device: torch.device,
) -> JobOutcome:
    """Merge, evaluate and write the merged file; no store is touched."""
    counts = {split: len(samples) for split, samples in inputs.splits.items()}
    report.log(
        f"merging {len(inputs.members)} checkpoints with '{request['method']}' "
        f"on {counts['train']} train / {counts['val']} val samples ({device.type})"
    )
    phase = time.perf_counter()
    result = run_merge(
        request["method"],
        inputs.theta0,
        inputs.members,
        inputs.splits["train"],
        inputs.splits["val"],
        request["params"],
        progress=lambda fraction, loss: report.progress(MERGE_SHARE * fraction, loss),
        should_stop=within_time_limit(report.should_stop, request),
        device=device,
    )
    report.log(
        f"merged in {time.perf_counter() - phase:.1f} s; evaluating it, constant "
        f"velocity and the val-chosen best member on {counts['val']} val / "
        f"{counts['test']} test samples"
    )
    phase = time.perf_counter()
    evaluation = evaluate_job(
        inputs.theta0, inputs.member_ids, inputs.members, inputs.splits, result
    )
    evaluated_s = time.perf_counter() - phase
    if report.should_stop():
        raise OperationCancelledError("cancelled after merging, before registering")
    test = evaluation["target_test"]
    summary = (
        f"evaluated in {evaluated_s:.1f} s; registered model: "
        f"target-test ADE {test['merged']['ade']:.3f}, "
        f"constant velocity {test['constant_velocity']['ade']:.3f}, best member "
        f"(chosen on val) {test['best_member']['ade']:.3f}"
    )
    return merged_outcome(job_id, inputs, result, evaluation, summary)


def succeed(
    store: MetadataStore,
    blobs: BlobStore,
    job_id: str,
    owner: str,
    reporter: JobReporter,
    outcome: JobOutcome,
) -> None:
    """Store the merged file, then status, checkpoint and model in one transaction."""
    reporter.lines.append(reporter.stamped(outcome.summary))
    # Only if still ours: a cancel that won leaves no model, and a cancel after this is
    # refused.
    store.complete_job(
        job_id,
        owner,
        job_result(blobs, outcome),
        progress=1.0,
        current_loss=reporter.loss,
        log="\n".join(reporter.lines[-LOG_LINES_KEPT:]),
    )


def stopped(store: MetadataStore, job_id: str, owner: str, reporter: JobReporter) -> None:
    """The cancel wrote the row; only a job still cancelled under this claim (not retaken
    by another owner) gets the line that its worker stopped."""
    reporter.lines.append(reporter.stamped("stopped: cancelled on request"))
    store.end_job(
        job_id,
        owner,
        JobStatus.CANCELLED,
        from_status=JobStatus.CANCELLED,
        log="\n".join(reporter.lines[-LOG_LINES_KEPT:]),
    )


def internal_error(exc: BaseException) -> str:
    return f"internal_error: {type(exc).__name__}: {exc}"


def within_time_limit(
    should_stop: Callable[[], bool], request: dict[str, Any]
) -> Callable[[], bool]:
    """`should_stop`, raising JobTimeLimitError once the job's wall-clock limit has passed.

    The limit (`max_seconds`, from IMMP_MAX_JOB_SECONDS at submission) counts from the
    start of this attempt; jobs submitted before it existed have none.
    """
    limit = request.get("max_seconds")
    if limit is None:
        return should_stop
    deadline = time.monotonic() + float(limit)

    def check() -> bool:
        if time.monotonic() > deadline:
            raise JobTimeLimitError(f"the job ran past its wall-clock limit of {limit:g} s")
        return should_stop()

    return check


def fail(store: MetadataStore, job_id: str, owner: str, reporter: JobReporter, error: str) -> None:
    reporter.lines.append(reporter.stamped(f"failed: {error}"))
    store.end_job(
        job_id,
        owner,
        JobStatus.FAILED,
        error=error,
        finished_at=now(),
        log="\n".join(reporter.lines[-LOG_LINES_KEPT:]),
    )


def load_inputs(store: MetadataStore, blobs: BlobStore, request: dict[str, Any]) -> JobInputs:
    table, theta0, members = job_files(store, blobs, request)
    dataset = store.get_dataset(request["target_dataset_id"])
    theta0_id = request["theta0_checkpoint_id"]
    return inputs_from_files(
        dataset, table, theta0_id, theta0, list(request["checkpoint_ids"]), members
    )


def inputs_from_files(
    dataset: DatasetRecord,
    table: bytes,
    theta0_id: str,
    theta0: bytes,
    member_ids: list[str],
    members: Sequence[bytes],
) -> JobInputs:
    """The job's inputs from the files themselves: all a worker anywhere needs."""
    recording = read_table(table, dataset.fps, dataset.name)
    return JobInputs(
        dataset,
        theta0_id,
        load_checkpoint(theta0),
        member_ids,
        [load_checkpoint(member) for member in members],
        split_tracks([recording]),
    )


def job_files(
    store: MetadataStore, blobs: BlobStore, request: dict[str, Any]
) -> tuple[bytes, bytes, list[bytes]]:
    """The target table, theta_0's file and the members' files of a job, from the blob store."""
    dataset = store.get_dataset(request["target_dataset_id"])
    return (
        blobs.get(dataset.sha256),
        _file(store, blobs, request["theta0_checkpoint_id"]),
        [_file(store, blobs, checkpoint_id) for checkpoint_id in request["checkpoint_ids"]],
    )


def _file(store: MetadataStore, blobs: BlobStore, checkpoint_id: str) -> bytes:
    return blobs.get(store.get_checkpoint(checkpoint_id).blob_key)


def merged_outcome(
    job_id: str,
    inputs: JobInputs,
    result: MergeResult,
    evaluation: dict[str, Any],
    summary: str,
) -> JobOutcome:
    """The merged state as a `merged` checkpoint file, with its lineage and metrics."""
    evaluation = {**evaluation, **finetune_decision(result)}
    labels = [member["label"] for member in result.lineage["members"]]
    ids_by_label = dict(zip(labels, inputs.member_ids, strict=True))
    weights = (
        None
        if result.weights is None
        else {ids_by_label[label]: groups for label, groups in result.weights.items()}
    )
    lineage = {
        **result.lineage,
        "checkpoint_ids": inputs.member_ids,
        "theta0_checkpoint_id": inputs.theta0_id,
        "target_dataset_id": inputs.dataset.id,
        "job_id": job_id,
        "members": [
            {**member, "checkpoint_id": checkpoint_id}
            for member, checkpoint_id in zip(
                result.lineage["members"], inputs.member_ids, strict=True
            )
        ],
        "weights": weights,
    }
    meta = CheckpointMeta(
        # The merged model plans: it is of the last stage, whatever its members' stages.
        component=architecture_class(inputs.theta0.architecture).stages[-1],
        domain=inputs.dataset.name,
        selection="merged",
        epoch=None,
        metrics=evaluation["target_test"]["merged"],
        theta0_sha256=inputs.theta0.meta.theta0_sha256,
        lineage=lineage,
    )
    data = checkpoint_to_bytes(
        Checkpoint(inputs.theta0.architecture, inputs.theta0.config, meta, result.state)
    )
    return JobOutcome(
        data=data,
        meta=meta,
        architecture=inputs.theta0.architecture,
        config=inputs.theta0.config,
        lineage=lineage,
        weights=weights,
        evaluation=evaluation,
        metrics={**evaluation, "history": result.history},
        summary=summary,
    )


def finetune_decision(result: MergeResult) -> dict[str, Any]:
    """{"finetune": whether the fine-tune was kept, its val gain and that gain's standard
    error} for a job that fine-tuned, else nothing: the user sees why a fine-tune that
    gained a little on val was dropped, or kept."""
    selected = result.lineage.get("selected", {})
    decision = {
        key.removeprefix(FINETUNE_KEY_PREFIX): value
        for key, value in selected.items()
        if key.startswith(FINETUNE_KEY_PREFIX)
    }
    # FinetuneChoice.summary: its val_ade is the held-out val ADE of the state judged,
    # measured before any refit saw val.
    return {"finetune": decision} if decision else {}


def job_result(blobs: BlobStore, outcome: JobOutcome) -> JobResult:
    """The merged file written as a blob, and the rows that register it."""
    # Blob before rows: a crash or a lost race in between leaves an orphan blob, which the
    # sweep removes once it is older than the grace period.
    key = blobs.put(outcome.data)
    checkpoint = NewCheckpoint(
        sha256=sha256_hex(outcome.data),
        architecture=outcome.architecture,
        component=outcome.meta.component,
        domain=outcome.meta.domain,
        selection="merged",
        epoch=None,
        metrics=outcome.meta.metrics,
        theta0_sha256=outcome.meta.theta0_sha256,
        size=len(outcome.data),
        blob_key=key,
        config=outcome.config,
    )
    return JobResult(
        checkpoint=checkpoint,
        lineage=outcome.lineage,
        weights=outcome.weights,
        model_metrics=outcome.evaluation,
        job_metrics=outcome.metrics,
    )
