"""`immp demo`: a guided walk through the service, as a user's script would do it.

Upload a real target recording (a THÖR run cut into the upload table format) ->
submit a merge job over the registered pool (progress printed) -> read the merged
model's lineage and target-test metrics -> `/plan` for scenes of the recording's test span.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from immp_core import OBS_STEPS, PRED_STEPS
from immp_core.data.domains import data_root
from immp_core.data.readers.table import read_table
from immp_core.data.readers.thor import read_thor
from immp_core.data.tracks import to_grid
from service.client import ZooClient

THOR_RUN = Path("thor") / "thor1" / "exp-1-run-2.csv"
# THÖR times are seconds with two decimals: frames at 100 fps are exact integers.
THOR_FPS = 100.0


def thor_table(path: Path | None = None) -> bytes:
    """A shipped THÖR run as an upload CSV `frame,agent_id,x,y` (frame = time * 100)."""
    tracks = read_thor(path or data_root() / THOR_RUN)
    frames = np.round(tracks.t * THOR_FPS).astype(np.int64)
    rows = [
        f"{frame},{agent},{x:.4f},{y:.4f}"
        for frame, agent, x, y in zip(frames, tracks.agent_id, tracks.x, tracks.y, strict=True)
    ]
    return ("frame,agent_id,x,y\n" + "\n".join(rows) + "\n").encode()


def scene_at(table: bytes, fraction: float) -> tuple[dict[str, Any], list[list[float]]]:
    """A /plan scene of the table from `fraction` of its duration on, and the ego's true future."""
    grid = to_grid(read_table(table, THOR_FPS, "demo"))
    # The history as known at each instant (no later raw sample), the future as interpolated.
    history, known = grid.observed_positions, grid.observed_present  # (T, A, 2), (T, A)
    positions, present = grid.positions, grid.present
    start = max(OBS_STEPS - 1, int(fraction * grid.num_steps))
    for now in range(start, grid.num_steps - PRED_STEPS):
        past = slice(now - OBS_STEPS + 1, now + 1)
        future = slice(now + 1, now + 1 + PRED_STEPS)
        egos = np.flatnonzero(known[past].all(0) & present[future].all(0))
        if not len(egos):
            continue
        ego = int(egos[0])
        neighbors = [
            {"history": [_point(history, known, s, agent) for s in range(past.start, past.stop)]}
            for agent in np.flatnonzero(known[now]).tolist()
            if agent != ego
        ]
        scene = {"ego_history": history[past, ego].tolist(), "neighbors": neighbors}
        return scene, positions[future, ego].tolist()
    raise RuntimeError("no complete 8 + 12 step window in the table after that point")


def _point(positions: np.ndarray, present: np.ndarray, step: int, agent: int) -> list[float] | None:
    return positions[step, agent].tolist() if present[step, agent] else None


def _default_token(data_dir: Path) -> str:
    path = data_dir / "admin-token"
    if not path.is_file():
        raise SystemExit(f"no --token given and no {path}; start the service with `make run`")
    return path.read_text().strip()


def run_demo(url: str, token: str, epochs: int | None = None) -> str:
    """The walk-through (any user token will do); returns the merged model's id. The job
    runs with the API defaults (the tuned budget), or `epochs` merge epochs if given."""
    with ZooClient(url, token) as zoo:
        return _walk(zoo, epochs)


def _walk(zoo: ZooClient, epochs: int | None) -> str:
    members = [c for c in zoo.checkpoints() if c["selection"] not in ("init", "merged")]
    if not members:
        raise SystemExit("the pool is empty: register checkpoints first (`make run` does)")
    # The architecture most members share: a server may also hold an older, smaller pool.
    counts = Counter(c["architecture"] for c in members)
    architecture = max(sorted(counts), key=counts.__getitem__)
    domains = sorted({c["domain"] for c in members if c["architecture"] == architecture})
    print(f"1. pool: {counts[architecture]} '{architecture}' checkpoints from {', '.join(domains)}")

    table = thor_table()
    print(f"2. uploading a target recording: THÖR {THOR_RUN.name}, {len(table)} bytes of CSV")
    dataset = zoo.upload_dataset(table, name="thor1-demo", fps=THOR_FPS)
    print(f"   dataset {dataset['id']}: samples per split {dataset['splits']}")

    request = {
        "architecture": architecture,
        "target_dataset_id": dataset["id"],
        "pool_filter": {"domains": domains},
        "method": "immp",
        "granularity": "module",
        "seed": 0,
        **({} if epochs is None else {"epochs": epochs}),
    }
    print(f"3. POST /merge-jobs {json.dumps(request)}")
    job = zoo.watch_job(zoo.submit_job(**request)["id"])

    model = zoo.model(job["model_id"])
    labels = {m["checkpoint_id"]: m["label"] for m in model["lineage"]["members"]}
    print(f"4. model {model['id']}: learned merge weights per checkpoint and module group")
    groups = sorted({g for weights in (model["weights"] or {}).values() for g in weights})
    # A staged merge (GameTheoretic) weighs forecaster checkpoints on `forecaster/...`
    # columns only, and planner checkpoints on the others.
    width = max((len(g) for g in groups), default=0) + 2
    print("   " + " " * 28 + "".join(f"{g:>{width}s}" for g in groups))
    for checkpoint_id, weights in (model["weights"] or {}).items():
        cells = (f"{weights[g]:{width}.3f}" if g in weights else f"{'-':>{width}s}" for g in groups)
        print(f"   {labels[checkpoint_id]:28s}" + "".join(cells))
    metrics = model["metrics"]["target_test"]
    best = model["metrics"]["best_member"]
    change = metrics["change_vs"]["constant_velocity"]
    rows = (
        ("merged", metrics["merged"]),
        ("constant velocity", metrics["constant_velocity"]),
        (f"best member on val ({best['label']})", metrics["best_member"]),
    )
    title = f"target test ({metrics['samples']} samples):"
    # Wide enough for the longest name, so every figure sits under its column's name.
    width = max(len(title), *(len(name) for name, _ in rows)) + 2
    print(f"   {title:{width}s}{'ADE':7s}{'FDE':7s}{'MR':7s}CR")
    for name, values in rows:
        print(
            f"   {name:{width}s}{values['ade']:<7.3f}{values['fde']:<7.3f}{values['mr']:<7.3f}"
            f"{values['cr']:.4f}"
        )
    if change is not None:
        print(f"   the merged planner's ADE against constant velocity: {100 * change:+.1f} %")

    scene, truth = scene_at(table, 0.85)
    plan = zoo.plan(model["id"], [scene])["plans"][0]
    error = float(np.mean(np.hypot(*(np.asarray(plan) - np.asarray(truth)).T)))
    print(
        f"5. POST /plan: ego at {scene['ego_history'][-1]} with {len(scene['neighbors'])} "
        f"neighbours -> 12 points (world frame), first {plan[0]}, last {plan[-1]}; "
        f"ADE against what the person really did: {error:.2f} m"
    )
    return str(model["id"])


def demo(args: argparse.Namespace) -> int:
    token = args.token or _default_token(args.state_dir)
    run_demo(args.url, token, epochs=args.epochs)
    return 0
