"""`/plan` over HTTP against the same model's in-process forward, at 1 and 32 clients.

A merged-model stand-in (the GameTheoretic planner at the paper's hidden size 64) is
registered in a fresh data directory, `immp serve` runs it in a child process on
127.0.0.1 (once per `--workers` count, 1 and 2 by default), and real THÖR scenes are
planned one scene per request. Each client thread has its own keep-alive connection,
through two clients: `http` is the standard library's http.client (a thin client, as a
robot's would be: this machine's 2 cores run the clients too, and ZooClient's httpx
costs several times the server's own work per request), and `ZooClient` is the
package's client. The baselines are the same scenes planned in this process at its
best: the eager model (`plan_world`) and its TorchScript trace (what the server runs),
each at 1 thread and at torch's default, one scene per call (the 1-client baseline: the
lowest p50) and 32 scenes per call (the 32-client baseline: the highest throughput).
Both sides wait as every `immp` verb does (immp_core/openmp.py). Printed: p50 /
p99 latency and throughput of each, the CPU time per request of the server (all its
processes) and of this process and, with one worker, the mean scenes per server forward
(its /metrics) for the HTTP rows, and the two target ratios per worker count, all from
this one run. A last HTTP row, "http stack alone", times the same client against an app
that answers every request with a fixed real answer under the same uvicorn
(fixed_answer_app.py): its ratios are the most any app on this stack can reach here.
Not a test.

    .venv/bin/python benchmarks/bench_plan.py [--requests 200] [--workers 1,2]
"""

from __future__ import annotations

import os

from immp_core.openmp import default_waits, describe_waits

# As `immp serve` runs (immp_core/cli.py), so the in-process baseline waits as the server
# does; set before torch is imported.
os.environ.update(default_waits(os.environ))

import argparse
import http.client
import importlib.util
import json
import tempfile
import threading
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
import torch
from served import Server, running_fixed_answer_server, running_server

from immp_core.checkpoints import Checkpoint, CheckpointMeta, checkpoint_to_bytes, read_header
from immp_core.export import traced_planner
from immp_core.planning import Scene, plan_world
from immp_core.pretrain import initial_checkpoint
from service import schema
from service.auth import create_token
from service.checkpoints import register_checkpoint
from service.client import ZooClient, checkpoint_metadata
from service.demo import scene_at, thor_table
from service.plan_batcher import plan_requests
from service.routes.plan import PlanOut
from service.settings import Settings
from service.stores.blobs import blob_store_for_url
from service.stores.metadata import metadata_store_for_url
from service.stores.records import NewModel, Role
from service.stores.sql import create_sql_engine

CLIENTS = (1, 32)
STACK_ALONE = "http stack alone"


def server_http_stack() -> str:
    """What uvicorn's `auto` picks in this interpreter (the server's): the C parser and
    loop where installed, else h11 on asyncio."""
    parser = "httptools" if importlib.util.find_spec("httptools") else "h11"
    loop = "uvloop" if importlib.util.find_spec("uvloop") else "asyncio"
    return f"{parser} on {loop}"


def register_model(data_dir: Path) -> tuple[str, str, Checkpoint]:
    """A model row backed by a `merged` checkpoint; returns (model id, user token, ckpt)."""
    settings = Settings(state_dir=data_dir)
    engine = create_sql_engine(settings.db_url)
    schema.upgrade(engine)
    engine.dispose()
    store = metadata_store_for_url(settings.db_url)
    blobs = blob_store_for_url(settings.blobs_url)
    theta0 = initial_checkpoint("gametheoretic", {"hidden": 64}, seed=0)
    generator = torch.Generator().manual_seed(1)
    state = {
        k: v + 0.01 * torch.randn(v.shape, generator=generator) for k, v in theta0.state.items()
    }
    meta = CheckpointMeta("planner", "bench", "merged", None, {}, theta0.meta.theta0_sha256)
    merged = Checkpoint(theta0.architecture, theta0.config, meta, state)
    records = []
    for ckpt in (theta0, merged):
        data = checkpoint_to_bytes(ckpt)
        header_json = json.dumps(checkpoint_metadata(read_header(data)))
        record, _ = register_checkpoint(
            store,
            blobs,
            data,
            header_json,
            filename=None,
            max_bytes=settings.max_upload_bytes,
            limits=settings.model_limits,
        )
        records.append(record)
    model = store.add_model(
        NewModel(checkpoint_id=records[1].id, job_id=None, lineage={}, weights=None, metrics={})
    )
    token, _ = create_token(store, "bench", Role.USER)
    return model.id, token, merged


class ThinClient:
    """POST /plan over one keep-alive http.client connection (reopened if the server
    closed it while idle)."""

    def __init__(self, url: str, token: str) -> None:
        parts = urlsplit(url)
        self.host, self.port = parts.hostname or "127.0.0.1", parts.port or 80
        self.headers = {"Authorization": f"Bearer {token}", "Content-Type": "application/json"}
        self.connection = http.client.HTTPConnection(self.host, self.port, timeout=60)

    def plan(self, body: bytes) -> dict:
        for attempt in (0, 1):
            try:
                self.connection.request("POST", "/plan", body, self.headers)
                response = self.connection.getresponse()
                break
            except (http.client.RemoteDisconnected, BrokenPipeError, ConnectionResetError):
                self.connection.close()
                if attempt:
                    raise
        data = response.read()
        if response.status != 200:
            raise SystemExit(f"/plan answered {response.status}: {data[:300]!r}")
        return dict(json.loads(data))


def forward_totals(url: str) -> tuple[float, float]:
    """(scenes, forwards) the server's /plan forwards have carried so far (/metrics)."""
    with urllib.request.urlopen(f"{url}/metrics", timeout=30) as response:
        text = response.read().decode()
    series = {
        line.split(" ")[0]: float(line.split(" ")[1])
        for line in text.splitlines()
        if line.startswith("immp_plan_forward_scenes_")
    }
    return series["immp_plan_forward_scenes_sum"], series["immp_plan_forward_scenes_count"]


def percentile_ms(samples: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(samples) * 1e3, q))


def run_clients(
    clients: int, requests: int, call: Callable[[int, int], None]
) -> tuple[list[float], float]:
    """Per-call latencies and total wall time of `requests` calls spread over `clients` threads.

    `call(client, i)` makes request `i` as client number `client`.
    """
    latencies: list[float] = []
    lock = threading.Lock()

    def client(index: int) -> None:
        mine = []
        for i in range(index, requests, clients):
            start = time.perf_counter()
            call(index, i)
            mine.append(time.perf_counter() - start)
        with lock:
            latencies.extend(mine)

    threads = [threading.Thread(target=client, args=(k,)) for k in range(clients)]
    start = time.perf_counter()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return latencies, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=int, default=200, help="requests per setting")
    parser.add_argument(
        "--workers",
        default="1,2",
        help="comma-separated `immp serve --workers` counts, each measured in turn",
    )
    args = parser.parse_args()

    table = thor_table()
    scenes_json = [scene_at(table, f)[0] for f in np.linspace(0.05, 0.9, 16)]
    scenes = [Scene(s["ego_history"], [n["history"] for n in s["neighbors"]]) for s in scenes_json]
    with tempfile.TemporaryDirectory() as tmp:
        model_id, token, merged = register_model(Path(tmp) / "immp")
        print(
            f"torch threads {torch.get_num_threads()} here (the server plans at "
            f"IMMP_PLAN_THREADS, default {Settings.model_fields['plan_threads'].default}), "
            f"{args.requests} requests of 1 scene each, "
            f"OpenMP waits {describe_waits()}, "
            f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs, "
            f"server HTTP parser {server_http_stack()}"
        )
        print(
            f"{'clients':>7s} {'path':>26s} {'p50 ms':>8s} {'p99 ms':>8s} {'scenes/s':>9s} "
            f"{'server CPU ms/req':>18s} {'client CPU ms/req':>18s} {'scenes/forward':>14s}"
        )
        over_http: dict[tuple[int, str], tuple[float, float]] = {}
        for workers in (int(count) for count in args.workers.split(",")):
            with running_server(Path(tmp) / "immp", workers=workers) as server:
                over_http |= measure_http(
                    server, workers, model_id, token, scenes_json, args.requests
                )
        answer = fixed_answer(model_id, merged, scenes[0])
        with running_fixed_answer_server(answer, Path(tmp)) as server:
            stack_alone = measure_stack_alone(server, model_id, scenes_json, args.requests)
    singles, batched = measure_in_process(merged, scenes, args.requests)
    single_name = min(singles, key=singles.__getitem__)
    batched_name = max(batched, key=batched.__getitem__)
    print(
        f"baselines: 1 scene per call {single_name} (p50 {singles[single_name]:.2f} ms), "
        f"{max(CLIENTS)} per call {batched_name} ({batched[batched_name]:.1f} scenes/s)"
    )
    # The same ratios against the eager model at torch's default threads, the baseline of
    # this bench before the server planned through the trace.
    eager_name = f"in-process eager {torch.get_num_threads()}t"
    for against, (single, many) in (
        ("best", (single_name, batched_name)),
        ("eager default", (eager_name, eager_name)),
    ):
        for name in dict.fromkeys(name for _, name in over_http):
            latency_ratio = over_http[1, name][0] / singles[single]
            throughput_ratio = over_http[max(CLIENTS), name][1] / batched[many]
            print(
                f"{name} against {against}: 1 client: http p50 / in-process p50 = "
                f"{latency_ratio:.2f}x (target <= 2x); {max(CLIENTS)} clients: http scenes/s / "
                f"in-process batched scenes/s = {throughput_ratio:.2f} (target >= 0.50)"
            )
    # No app served by this stack answers faster than the stack with nothing behind it.
    print(
        f"{STACK_ALONE} against best, the most any app on this stack can reach: 1 client: "
        f"p50 / in-process p50 = {stack_alone[1][0] / singles[single_name]:.2f}x; "
        f"{max(CLIENTS)} clients: scenes/s / in-process batched scenes/s = "
        f"{stack_alone[max(CLIENTS)][1] / batched[batched_name]:.2f}"
    )


def row(clients: int, name: str, latencies: list[float], rate: float, tail: str = "") -> None:
    p50, p99 = percentile_ms(latencies, 50), percentile_ms(latencies, 99)
    print(f"{clients:7d} {name:>26s} {p50:8.2f} {p99:8.2f} {rate:9.1f}{tail}")


def measure_http(
    server: Server,
    workers: int,
    model_id: str,
    token: str,
    scenes_json: list[dict],
    requests: int,
) -> dict[tuple[int, str], tuple[float, float]]:
    """(clients, path) -> (p50 ms, scenes/s) over HTTP, each row printed as it is measured."""
    bodies = plan_bodies(model_id, scenes_json)
    # One connection per client thread, as robots would have, made before the clock starts.
    thin = [ThinClient(server.url, token) for _ in range(max(CLIENTS))]
    zoos = [ZooClient(server.url, token, timeout=60) for _ in range(max(CLIENTS))]

    def over_http(client: int, i: int) -> None:
        thin[client].plan(bodies[i % len(bodies)])

    def over_zoo_client(client: int, i: int) -> None:
        zoos[client].plan(model_id, [scenes_json[i % len(scenes_json)]])

    for client in range(max(CLIENTS)):
        over_http(client, client)  # connects; the first also builds the model
        over_zoo_client(client, client)
    for _ in range(4 * workers):  # every worker builds its model before the clock starts
        over_http(0, 0)
    results = {}
    for clients in CLIENTS:
        for path, call in (("http", over_http), ("http ZooClient", over_zoo_client)):
            name = f"{path} {workers}w"
            carried, forwards = forward_totals(server.url)
            latencies, wall, server_cpu, client_cpu = timed_clients(server, clients, requests, call)
            carried_now, forwards_now = forward_totals(server.url)
            # /metrics is one worker's own: the mean is read with one worker only.
            per_forward = (
                f"{(carried_now - carried) / max(forwards_now - forwards, 1):14.1f}"
                if workers == 1
                else f"{'-':>14s}"
            )
            results[clients, name] = percentile_ms(latencies, 50), requests / wall
            tail = f" {server_cpu:18.3f} {client_cpu:18.3f} {per_forward}"
            row(clients, name, latencies, requests / wall, tail)
    return results


def plan_bodies(model_id: str, scenes_json: list[dict]) -> list[bytes]:
    """One `/plan` request body per scene."""
    return [json.dumps({"model_id": model_id, "scenes": [s]}).encode() for s in scenes_json]


def timed_clients(
    server: Server, clients: int, requests: int, call: Callable[[int, int], None]
) -> tuple[list[float], float, float, float]:
    """`run_clients`' latencies and wall time, and the CPU ms per request of the server and
    of this process over them."""
    server_cpu, client_cpu = server.cpu_seconds(), time.process_time()
    latencies, wall = run_clients(clients, requests, call)
    return (
        latencies,
        wall,
        (server.cpu_seconds() - server_cpu) / requests * 1e3,
        (time.process_time() - client_cpu) / requests * 1e3,
    )


def fixed_answer(model_id: str, merged: Checkpoint, scene: Scene) -> bytes:
    """The bytes `/plan` answers for `scene`, for the stack-alone server to send back."""
    plans = plan_requests(traced_planner(merged.build_model()), [[scene]])[0]
    assert isinstance(plans, np.ndarray)
    return PlanOut(model_id=model_id, plans=plans.tolist()).model_dump_json().encode()


def measure_stack_alone(
    server: Server, model_id: str, scenes_json: list[dict], requests: int
) -> dict[int, tuple[float, float]]:
    """clients -> (p50 ms, requests/s) of the thin client against the fixed-answer app."""
    bodies = plan_bodies(model_id, scenes_json)
    thin = [ThinClient(server.url, "unused") for _ in range(max(CLIENTS))]
    for client in range(max(CLIENTS)):
        thin[client].plan(bodies[client % len(bodies)])  # connects before the clock starts

    def call(client: int, i: int) -> None:
        thin[client].plan(bodies[i % len(bodies)])

    results = {}
    for clients in CLIENTS:
        latencies, wall, server_cpu, client_cpu = timed_clients(server, clients, requests, call)
        results[clients] = percentile_ms(latencies, 50), requests / wall
        tail = f" {server_cpu:18.3f} {client_cpu:18.3f} {'-':>14s}"
        row(clients, STACK_ALONE, latencies, requests / wall, tail)
    return results


def measure_in_process(
    merged: Checkpoint, scenes: list[Scene], requests: int
) -> tuple[dict[str, float], dict[str, float]]:
    """The baselines, this process at its best: the eager model (`plan_world`) and its trace
    (what the server runs), at 1 thread and torch's default; per variant the p50 ms of one
    scene per call and the scenes/s of 32 scenes per call."""
    model = merged.build_model()
    traced = traced_planner(model)

    def eager(batch: list[Scene]) -> None:
        plan_world(model, batch)

    def in_trace(batch: list[Scene]) -> None:
        plan_requests(traced, [batch])  # the server's forward, without the server

    singles: dict[str, float] = {}
    batched: dict[str, float] = {}
    batch = [scenes[i % len(scenes)] for i in range(max(CLIENTS))]
    default_threads = torch.get_num_threads()
    for threads in sorted({1, default_threads}):
        torch.set_num_threads(threads)
        for path, plan in (("eager", eager), ("traced", in_trace)):
            name = f"in-process {path} {threads}t"
            plan(batch)
            latencies, wall = run_clients(
                1, requests, lambda _c, i, plan=plan: plan([scenes[i % len(scenes)]])
            )
            singles[name] = percentile_ms(latencies, 50)
            row(1, name, latencies, requests / wall)
            started = time.process_time()
            latencies, wall = run_clients(
                1, requests // len(batch) + 1, lambda _c, _i, plan=plan: plan(batch)
            )
            per_scene_cpu = (time.process_time() - started) / (len(latencies) * len(batch)) * 1e3
            batched[name] = len(latencies) * len(batch) / wall
            tail = f" {'':18s} {per_scene_cpu:18.3f} (per scene)"
            row(max(CLIENTS), f"{name} x{len(batch)}", latencies, batched[name], tail)
    torch.set_num_threads(default_threads)
    return singles, batched


if __name__ == "__main__":
    main()
