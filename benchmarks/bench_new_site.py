"""The new-site check through the service, done as a user would (issue 9, "The bar").

A shipped scene plays a site no pool source has seen: the pool is pre-merged with
`immp pretrain --all-sources-for SITE` (every domain holding the site's recording is
left out) or taken from `--pool DIR`, pushed over `POST /checkpoints` to a fresh
`immp serve`, and the site's raw recording is uploaded over `POST /datasets` the way a
robot team would have it: at its raw frame rate (ETH-UCY frame numbers count at 25 fps),
in its own world frame (a coordinate and a frame offset) and with points missing
(a seeded share of rows dropped). `--clock seconds` uploads it as a tracker's log
instead: timestamps in seconds (fps 1) and agents under text labels (`ped-<id>`), which
read as the same windows. One `POST /merge-jobs` with the API defaults follows.
Printed: the job's target-test figures (the later 20 % of the recording in time) for the
merged planner, constant velocity and the pool's best member chosen on target val, and
the merged ADE relative to each (the bar: at least 5 % below constant velocity).
`--no-refit` sets the one non-default parameter `finetune_refit: false`, to compare;
`--param NAME=JSON` sets any other method parameter of the job.

    .venv/bin/python benchmarks/bench_new_site.py --site zara2 --epochs 1 --epoch-samples 300 \
        --fraction 0.35                                                # a smoke test
    .venv/bin/python benchmarks/bench_new_site.py --site zara2 --pool DIR   # a pool built before
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from served import REPO, served

from immp_core.data.domains import data_root, get_domain, sources_for

ETH_UCY_FPS = 25.0
OFFSET_XY = (4321.5, -1234.25)  # metres: a site's own map frame
OFFSET_FRAME = 900_000
CLOCK_FPS = {"frames": ETH_UCY_FPS, "seconds": 1.0}  # readings of the `frame` column per s


def site_table(site: str, fraction: float, drop: float, seed: int, clock: str) -> bytes:
    """The first `fraction` of the site's raw recording (in time) as an upload CSV, offset
    and with `drop` of its rows missing, on `clock` ("frames" at 25 fps, or "seconds" with
    text agent labels). A site of several recordings (univ) uploads its longest: a user
    uploads one recording."""
    recordings = [np.loadtxt(data_root() / path) for path in get_domain(site).files["all"]]
    rows = max(recordings, key=len)  # frame, agent, x, y
    first, last = rows[:, 0].min(), rows[:, 0].max()
    kept_span = rows[:, 0] <= first + fraction * (last - first)
    keep = kept_span & (np.random.default_rng(seed).random(len(rows)) >= drop)
    lines = [
        f"{_time(int(frame) + OFFSET_FRAME, clock)},{_agent(int(agent), clock)},"
        f"{x + OFFSET_XY[0]:.4f},{y + OFFSET_XY[1]:.4f}"
        for frame, agent, x, y in rows[keep]
    ]
    return ("frame,agent_id,x,y\n" + "\n".join(lines) + "\n").encode()


def _time(frame: int, clock: str) -> str:
    return str(frame) if clock == "frames" else repr(frame / ETH_UCY_FPS)


def _agent(agent: int, clock: str) -> str:
    return str(agent) if clock == "frames" else f"ped-{agent}"


def build_pool(args: argparse.Namespace, out: Path) -> Path:
    command = [sys.executable, "-m", "immp_core.cli", "pretrain", "--arch", args.arch]
    command += ["--all-sources-for", args.site, "--out", str(out), "--epochs", str(args.epochs)]
    command += ["--interval", str(args.interval), "--seed", str(args.seed), "--no-progress"]
    if args.epoch_samples is not None:
        command += ["--epoch-samples", str(args.epoch_samples)]
    if args.ema_decay is not None:
        command += ["--ema-decay", str(args.ema_decay)]
    print("$ immp " + " ".join(command[3:]), flush=True)
    start = time.perf_counter()
    subprocess.run(command, cwd=REPO, check=True)
    print(f"  pool built in {time.perf_counter() - start:.0f} s")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--site", default="zara2", help="the shipped scene playing the new site")
    parser.add_argument("--arch", default="gametheoretic")
    parser.add_argument("--pool", type=Path, help="an `immp pretrain` pool to push (no build)")
    parser.add_argument(
        "--pool-out", type=Path, help="build the pool here and keep it (default: a temp folder)"
    )
    parser.add_argument("--epochs", type=int, default=1, help="pool build: epochs per stage")
    parser.add_argument("--interval", type=int, default=1, help="pool build: keep every C-th")
    parser.add_argument(
        "--epoch-samples", type=int, default=300, help="pool build: samples per epoch"
    )
    parser.add_argument(
        "--ema-decay", type=float, help="pool build: keep moving averages of weights"
    )
    parser.add_argument("--drop", type=float, default=0.05, help="share of rows left out")
    parser.add_argument(
        "--fraction", type=float, default=1.0, help="upload the first part of the recording"
    )
    parser.add_argument(
        "--clock",
        choices=CLOCK_FPS,
        default="frames",
        help="upload frame numbers at 25 fps, or timestamps in seconds with text agent labels",
    )
    parser.add_argument("--seed", type=int, default=0)
    add_job_parameters(parser)
    args = parser.parse_args()

    sources = sources_for(args.site)
    print(f"site {args.site}; pool sources (none holds its recording): {', '.join(sources)}")
    with tempfile.TemporaryDirectory() as tmp:
        pool_dir = args.pool or build_pool(args, args.pool_out or Path(tmp) / "pool")
        table = site_table(args.site, args.fraction, args.drop, args.seed, args.clock)
        with served(Path(tmp) / "immp") as zoo:
            pushed = zoo.push_pool(pool_dir)
            print(f"pushed {len(pushed)} checkpoint files from {pool_dir}")
            fps = CLOCK_FPS[args.clock]
            dataset = zoo.upload_dataset(table, name=f"{args.site}-site", fps=fps)
            print(
                f"uploaded {args.fraction:.0%} of the recording as {args.clock} (fps {fps:g}), "
                f"offset {OFFSET_XY} m and "
                f"{OFFSET_FRAME} frames, {args.drop:.0%} of rows dropped: windows per split "
                f"{dataset['splits']}"
            )
            body = {
                "architecture": args.arch,
                "target_dataset_id": dataset["id"],
                "pool_filter": {"domains": sources},
                **job_parameters(args),
            }
            start = time.perf_counter()
            job = zoo.watch_job(zoo.submit_job(**body)["id"])
            params = job["request"]["params"]
            print(
                f"job with the API defaults ({len(job['request']['checkpoint_ids'])} members, "
                f"{params['epochs']} merge epochs at lr {params['lr']}, "
                f"{params['finetune_epochs']} fine-tune) in {time.perf_counter() - start:.0f} s"
            )
            report(job["metrics"])


def add_job_parameters(parser: argparse.ArgumentParser) -> None:
    """`--no-refit` and `--param NAME=JSON`: the job's method parameters off the defaults."""
    parser.add_argument(
        "--no-refit", action="store_true", help="the job serves the fine-tune val chose, not refit"
    )
    parser.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=JSON",
        help="a method parameter of the job, e.g. finetune_blend=0.5 (repeatable)",
    )


def job_parameters(args: argparse.Namespace) -> dict:
    """The job body's `params` from `--no-refit` and `--param`, or nothing (the defaults)."""
    params = {"finetune_refit": False} if args.no_refit else {}
    for item in args.param:
        name, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--param: expected NAME=JSON, got {item!r}")
        try:
            params[name] = json.loads(value)
        except json.JSONDecodeError as error:
            raise SystemExit(f"--param {name}: not JSON ({error})") from None
    return {"params": params} if params else {}


def report(metrics: dict) -> None:
    best = metrics["best_member"]
    for split in ("target_val", "target_test"):
        figures = metrics[split]
        print(f"{split} ({figures['samples']} windows):  ADE    FDE    vs merged ADE")
        names = ["merged", "merged_before_finetune", "constant_velocity", "best_member"]
        for name in (n for n in names if n in figures):
            change = figures["change_vs"].get(name)
            relative = "" if change is None else f"merged {100 * change:+.1f} %"
            label = f"best member ({best['label']})" if name == "best_member" else name
            if name in figures.get("in_sample", []):
                label += " (trained on this split)"
            print(
                f"  {label:42s} {figures[name]['ade']:.3f}  {figures[name]['fde']:.3f}  {relative}"
            )
    if "finetune" in metrics:
        tune = metrics["finetune"]
        error = tune["val_gain_standard_error"]
        print(
            f"fine-tune at {tune['lr']:g}: val gain {tune['val_gain']:+.4f} m, agent-clustered "
            f"standard error {'-' if error is None else f'{error:.4f}'}: "
            f"{'kept' if tune['kept'] else 'not kept, the merge is served'}"
        )
        if tune["blend"] != 1.0:
            print(f"  judged and served at share {tune['blend']:g} of its change")
        if tune.get("refit_epochs"):
            print(
                f"  its val ADE before the refit {tune['val_ade']:.3f}; refit on train + val for "
                f"{tune['refit_epochs']} epochs"
            )
    change = metrics["target_test"]["change_vs"]["constant_velocity"]
    verdict = "meets" if change is not None and change <= -0.05 else "misses"
    print(f"the bar (merged ADE at least 5 % below constant velocity on test): {verdict}")


if __name__ == "__main__":
    main()
