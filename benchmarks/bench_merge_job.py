"""A merge job end to end through the API: 50 members, a ~1,000-window target, fine-tuning.

A fresh `immp serve` (real uvicorn, SQLite, blobs) receives theta_0 and 50 members of the
GameTheoretic planner at the paper's hidden size 64 over `POST /checkpoints`, the THÖR
run `exp-1-run-2` (1,052 windows) over `POST /datasets`, and one `POST /merge-jobs` with
the API defaults (IMMP at the tuned budget, then the fine-tune, early stopping on target
val); `--no-early-stop` sets patience to the epochs, so every merge and fine-tune epoch
runs (the worst case of the default budget). The members are theta_0 plus seeded noise (training 50
real ones costs more CPU than this machine has); the work per epoch does not depend on
what the members learned. Printed: upload time, the job's wall time from submit to
`succeeded` (target <= 60 s) with the phases its log reports, and the same merge and
evaluation run in this process through the core on the same files (the baseline), as a
ratio. `--profile` adds a cProfile of the in-process run. On a machine shared far beyond
its cores, run the server at one intra-op thread (`OMP_NUM_THREADS=1 ... --threads 1`):
at torch's default two threads, under a load average of ~20 on 2 cores, the same job ran
8-15x slower per step than at one (measured; README, Benchmarks).

    .venv/bin/python benchmarks/bench_merge_job.py [--members 50] [--threads 2] [--no-early-stop]
        [--epochs N] [--finetune-epochs N] [--param NAME=JSON] [--profile]
"""

from __future__ import annotations

import os

from immp_core.openmp import default_waits

# As `immp serve` runs (immp_core/cli.py), so the in-process baseline waits as the server
# does; set before torch is imported.
os.environ.update(default_waits(os.environ))

import argparse
import cProfile
import pstats
import tempfile
import time
from collections import Counter
from pathlib import Path

import torch
from bench_new_site import add_job_parameters, job_parameters
from served import served

from immp_core.checkpoints import Checkpoint, CheckpointMeta, checkpoint_to_bytes, load_checkpoint
from immp_core.data.domains import split_tracks
from immp_core.data.readers.table import read_table
from immp_core.merge import run_merge
from immp_core.pretrain import initial_checkpoint
from service.demo import THOR_FPS, thor_table
from service.jobs.evaluation import evaluate_job
from service.jobs.submit import job_defaults

ARCHITECTURE = "gametheoretic"
TARGET_S = 60.0


def pool_files(members: int) -> list[bytes]:
    """theta_0's file, then `members` member files (theta_0 + seeded noise, one domain each)."""
    theta0 = initial_checkpoint(ARCHITECTURE, {"hidden": 64}, seed=0)
    files = [checkpoint_to_bytes(theta0)]
    generator = torch.Generator().manual_seed(0)
    for index in range(members):
        scale = 0.005 * (1 + index % 5)
        state = {
            k: v + scale * torch.randn(v.shape, generator=generator)
            for k, v in theta0.state.items()
        }
        meta = CheckpointMeta(
            "planner", f"source{index:02d}", "best_ade", None, {}, theta0.meta.theta0_sha256
        )
        files.append(checkpoint_to_bytes(Checkpoint(ARCHITECTURE, theta0.config, meta, state)))
    return files


def in_process(files: list[bytes], table: bytes, params: dict) -> dict[str, float]:
    """The worker's work through the core alone: load, merge, evaluate; seconds per phase."""
    times: dict[str, float] = {}
    start = time.perf_counter()
    theta0, *members = [load_checkpoint(data) for data in files]
    splits = split_tracks([read_table(table, THOR_FPS, "thor1")])
    times["load"] = time.perf_counter() - start
    start = time.perf_counter()
    result = run_merge("immp", theta0, members, splits["train"], splits["val"], params)
    times["merge"] = time.perf_counter() - start
    start = time.perf_counter()
    ids = [f"m{i}" for i in range(len(members))]
    evaluate_job(theta0, ids, members, splits, result)
    times["evaluate"] = time.perf_counter() - start
    times["total"] = sum(times.values())
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--members", type=int, default=50)
    parser.add_argument("--threads", type=int, default=2, help="torch threads in this process")
    parser.add_argument("--profile", action="store_true", help="cProfile the in-process run")
    parser.add_argument("--no-early-stop", action="store_true", help="run every epoch")
    parser.add_argument("--epochs", type=int, help="merge epochs (default: the API's)")
    parser.add_argument("--finetune-epochs", type=int, help="fine-tune epochs (default: the API's)")
    add_job_parameters(parser)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    files = pool_files(args.members)
    table = thor_table()
    defaults = job_defaults("immp", ARCHITECTURE)
    overrides = {
        name: value
        for name, value in (("epochs", args.epochs), ("finetune_epochs", args.finetune_epochs))
        if value is not None
    }
    overrides.update(job_parameters(args).get("params", {}))
    epochs = {**defaults, **overrides}
    if args.no_early_stop:
        overrides["patience"] = max(1, epochs["epochs"], epochs["finetune_epochs"])
    with tempfile.TemporaryDirectory() as tmp, served(Path(tmp) / "immp") as zoo:
        paths = [Path(tmp) / f"{i:02d}.safetensors" for i in range(len(files))]
        for path, data in zip(paths, files, strict=True):
            path.write_bytes(data)
        start = time.perf_counter()
        ids = [zoo.upload_checkpoint(path)["id"] for path in paths]
        dataset = zoo.upload_dataset(table, name="thor1", fps=THOR_FPS)
        upload_s = time.perf_counter() - start
        print(
            f"uploads: {len(files)} checkpoints ({sum(map(len, files)) / 1e6:.1f} MB) and a "
            f"{len(table) / 1e6:.1f} MB table {dataset['splits']} in {upload_s:.1f} s"
        )
        body = {
            "architecture": ARCHITECTURE,
            "target_dataset_id": dataset["id"],
            "checkpoint_ids": ids[1:],
            "params": overrides,
        }
        start = time.perf_counter()
        job = zoo.watch_job(zoo.submit_job(**body)["id"], poll_s=0.25)
        job_s = time.perf_counter() - start
        params = job["request"]["params"]
        # Epoch 0 of each stage and of the fine-tune is the evaluation before training.
        ran = Counter(
            (entry["phase"], entry.get("stage"))
            for entry in job["metrics"]["history"]
            if entry["epoch"] > 0
        )
        epochs = ", ".join(f"{count} {phase} ({stage})" for (phase, stage), count in ran.items())
        print(
            f"job: {job_s:.1f} s submit -> succeeded (target <= {TARGET_S:.0f} s); epochs run: "
            f"{epochs}; lr {params['lr']}, batch {params['batch_size']}"
        )
        for line in job["log_tail"]:
            print(f"  | {line}")
        test = job["metrics"]["target_test"]
        print(
            f"  target-test ADE merged {test['merged']['ade']:.3f}, constant velocity "
            f"{test['constant_velocity']['ade']:.3f}, best member {test['best_member']['ade']:.3f}"
        )

    profiler = cProfile.Profile() if args.profile else None
    if profiler is not None:
        profiler.enable()
    local = in_process(files, table, params)
    if profiler is not None:
        profiler.disable()
    phases = ", ".join(f"{name} {seconds:.1f} s" for name, seconds in local.items())
    print(f"in-process baseline (same files, params, {args.threads} threads): {phases}")
    print(f"job / in-process: {job_s / local['total']:.2f}x")
    if profiler is not None:
        pstats.Stats(profiler).sort_stats("cumulative").print_stats(25)


if __name__ == "__main__":
    main()
