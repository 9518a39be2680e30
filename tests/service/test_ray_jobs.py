"""Merge jobs on a real Ray cluster, a head and a worker node, through a real `immp serve`.

Every Ray process (both nodes, their workers, and the API server, which is the driver)
runs in a network namespace this module creates with only `lo` up: Ray puts the
machine's outward address in place of 127.0.0.1, and nothing may leave the machine. The
test reaches the server through a Unix socket. The Ray nodes also run in their own mount
namespace with the server's state folder (SQLite file and blobs) hidden under an empty
tmpfs: a task can only merge what travels through Ray's object store.
"""

from __future__ import annotations

import contextlib
import os
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import func, select

from service import schema
from service.app import create_app
from service.auth import create_token
from service.demo import THOR_FPS, thor_table
from service.errors import InvalidInputError
from service.settings import Settings
from service.stores.metadata import metadata_store_for_url
from service.stores.orm import ModelRow
from service.stores.records import Role
from service.stores.sql import create_sql_engine

REPO = Path(__file__).resolve().parents[2]
NAMESPACE = f"immp-ray-test-{os.getpid()}"
RAY = str(Path(sys.executable).with_name("ray"))
HEAD_PORT = 6380
# Ray nodes as small as they go: at most one CPU each, no dashboard, a small object store.
NODE_OPTIONS = (
    "--disable-usage-stats",
    "--node-ip-address=127.0.0.1",
    "--object-store-memory=100000000",
)
ENDED = ("succeeded", "failed", "cancelled")
LEASE_SECONDS = 8  # many heartbeats (2 s) long, even on a loaded machine
# A job that is still running when a test kills something under it, even on a quiet
# machine: every epoch runs (no early stop), and there are many of them.
LONG_JOB = {"epochs": 60, "params": {"patience": 60}}


def in_namespace(*command: str) -> list[str]:
    return ["ip", "netns", "exec", NAMESPACE, *command]


def ray_environment() -> dict[str, str]:
    return {
        **os.environ,
        "RAY_AUTH_MODE": "disabled",
        # Ray's workers import the project from this checkout, as a node's install would.
        "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])),
    }


@dataclass
class RayNode:
    """One `ray start`: its daemons keep its process group, so killpg ends the node."""

    process: subprocess.Popen[bytes]

    def kill(self) -> None:
        with contextlib.suppress(ProcessLookupError):  # the node is gone already
            os.killpg(self.process.pid, signal.SIGKILL)


@dataclass
class Cluster:
    """A head that places no merge (as in docker/compose.yaml) and worker nodes beside it."""

    state_dir: Path
    temp_dir: str
    address: str = f"127.0.0.1:{HEAD_PORT}"
    nodes: list[RayNode] = field(default_factory=list)

    def start_head(self) -> None:
        self._start("--head", f"--port={HEAD_PORT}", "--num-cpus=0", "--include-dashboard=false")

    def add_worker(self, *options: str) -> RayNode:
        return self._start(f"--address={self.address}", "--num-cpus=1", *options)

    def _start(self, *options: str) -> RayNode:
        node = start_node(self.state_dir, self.temp_dir, *options)
        self.nodes.append(node)
        return node


class ApiServer:
    """`immp serve --uds` in the namespace with the Ray executor, the cluster's driver."""

    def __init__(self, root: Path, state_dir: Path, address: str) -> None:
        self.root = root
        self.state_dir = state_dir
        self.address = address
        self.socket_path = root / "api.sock"
        self.process: subprocess.Popen[bytes] | None = None
        self.http = httpx.Client(
            transport=httpx.HTTPTransport(uds=str(self.socket_path)),
            base_url="http://immp",
            timeout=60,
        )

    def start(self) -> None:
        self.socket_path.unlink(missing_ok=True)  # a killed server leaves its socket file
        with (self.root / "server.log").open("ab") as log:
            self.process = subprocess.Popen(
                in_namespace(
                    *(sys.executable, "-m", "immp_core.cli", "serve"),
                    *("--uds", str(self.socket_path), "--state-dir", str(self.state_dir)),
                ),
                env={
                    **ray_environment(),
                    "IMMP_JOB_EXECUTOR": "ray",
                    "IMMP_RAY_ADDRESS": self.address,
                    "IMMP_MAX_ACTIVE_JOBS_PER_TOKEN": "8",
                    "IMMP_JOB_LEASE_SECONDS": str(LEASE_SECONDS),
                },
                cwd=REPO,
                stdout=log,
                stderr=subprocess.STDOUT,
            )
        deadline = time.monotonic() + 180
        while True:
            try:
                if self.http.get("/readyz").status_code == 200:
                    return
            except httpx.TransportError:
                pass
            if self.process.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"server not ready: {(self.root / 'server.log').read_text()}")
            time.sleep(0.2)

    def kill(self) -> None:
        assert self.process is not None
        self.process.kill()
        self.process.wait(timeout=30)

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=60)
            except subprocess.TimeoutExpired:
                self.process.kill()
        self.http.close()


@dataclass
class Service:
    http: httpx.Client
    auth: dict[str, str]
    database_url: str
    cluster: Cluster
    worker: RayNode
    server: ApiServer


@pytest.fixture(scope="module")
def namespace() -> Iterator[str]:
    if shutil.which("ip") is None:
        pytest.skip("no `ip` command (iproute2): cannot create a network namespace")
    made = subprocess.run(["ip", "netns", "add", NAMESPACE], capture_output=True, text=True)
    if made.returncode != 0:
        pytest.skip(f"cannot create a network namespace: {made.stderr.strip()}")
    try:
        subprocess.run(in_namespace("ip", "link", "set", "lo", "up"), check=True)
        yield NAMESPACE
    finally:
        subprocess.run(["ip", "netns", "delete", NAMESPACE], check=False)


def start_node(state_dir: Path, temp_dir: str, *options: str) -> RayNode:
    # The node's own mount namespace, where the server's state folder is an empty tmpfs.
    start = shlex.join([RAY, "start", *options, *NODE_OPTIONS, f"--temp-dir={temp_dir}"])
    hidden = f"mount -t tmpfs tmpfs {shlex.quote(str(state_dir))} && exec {start}"
    process = subprocess.Popen(
        in_namespace("unshare", "--mount", "--propagation", "private", "sh", "-c", hidden),
        env=ray_environment(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    node = RayNode(process)
    try:
        _, stderr = process.communicate(timeout=120)  # `ray start` returns once the node is up
    except subprocess.TimeoutExpired:
        node.kill()
        raise
    if process.returncode != 0:
        node.kill()
        raise RuntimeError(f"ray start {options} failed: {stderr.decode()[-2000:]}")
    return node


@pytest.fixture(scope="module")
def service(namespace: str, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    root = tmp_path_factory.mktemp("ray")
    state_dir = root / "state"
    state_dir.mkdir()
    settings = Settings(state_dir=state_dir)
    engine = create_sql_engine(settings.db_url)
    schema.upgrade(engine)
    engine.dispose()
    token, _ = create_token(metadata_store_for_url(settings.db_url), "ray", Role.CONTRIBUTOR)
    # Short: Ray's socket paths under it must fit in 107 characters.
    temp_dir = tempfile.mkdtemp(prefix="immp-ray-", dir="/tmp")
    cluster = Cluster(state_dir, temp_dir)
    server: ApiServer | None = None
    try:
        cluster.start_head()
        # The worker declares a GPU that it does not have: what a GPU job asks for must
        # reach the task (it is placed there, then finds no CUDA).
        worker = cluster.add_worker("--num-gpus=1")
        server = ApiServer(root, state_dir, cluster.address)
        server.start()
        auth = {"Authorization": f"Bearer {token}"}
        yield Service(server.http, auth, settings.db_url, cluster, worker, server)
    finally:
        if server is not None:
            server.stop()
        for node in cluster.nodes:
            node.kill()
        shutil.rmtree(temp_dir, ignore_errors=True)


@pytest.fixture(scope="module")
def job_body(service: Service, tiny_models, upload_parts) -> dict[str, Any]:
    """A merge of two tiny members for the THÖR run, registered once for the module."""
    ids = []
    for ckpt in (tiny_models.theta0, tiny_models.member("eth"), tiny_models.member("zara1")):
        r = service.http.post("/checkpoints", headers=service.auth, **upload_parts(ckpt))
        assert r.status_code == 201, r.text
        ids.append(r.json()["id"])
    r = service.http.post(
        "/datasets",
        headers=service.auth,
        files={"file": ("thor1.csv", thor_table())},
        data={"name": "thor1", "fps": str(THOR_FPS)},
    )
    assert r.status_code == 201, r.text
    return {
        "architecture": tiny_models.theta0.architecture,
        "target_dataset_id": r.json()["id"],
        "checkpoint_ids": ids[1:],
        "epochs": 2,
        "finetune_epochs": 0,
    }


def submit(service: Service, body: dict[str, Any]) -> str:
    r = service.http.post("/merge-jobs", headers=service.auth, json=body)
    assert r.status_code == 202, r.text
    return str(r.json()["id"])


def job(service: Service, job_id: str) -> dict[str, Any]:
    r = service.http.get(f"/merge-jobs/{job_id}", headers=service.auth)
    assert r.status_code == 200, r.text
    return dict(r.json())


def wait(service: Service, job_ids: list[str], condition, timeout: float = 240) -> list[dict]:
    deadline = time.monotonic() + timeout
    while True:
        jobs = [job(service, job_id) for job_id in job_ids]
        if all(condition(j) for j in jobs):
            return jobs
        if time.monotonic() > deadline:
            raise AssertionError(f"never reached: {[(j['status'], j['log_tail']) for j in jobs]}")
        time.sleep(0.2)


def models_of(service: Service, job_id: str) -> int:
    engine = create_sql_engine(service.database_url)
    with engine.connect() as conn:
        count = conn.execute(
            select(func.count()).select_from(ModelRow).where(ModelRow.job_id == job_id)
        ).scalar_one()
    engine.dispose()
    return int(count)


def on_ray(j: dict[str, Any]) -> bool:
    """Running: the task left Ray's queue and the merge reports progress."""
    started = any("running on Ray node" in line for line in j["log_tail"])
    return j["status"] == "running" and started and j["progress"] > 0


def test_the_ray_executor_needs_the_head_address(tmp_path) -> None:
    settings = Settings(state_dir=tmp_path, job_executor="ray")
    with pytest.raises(InvalidInputError, match="IMMP_RAY_ADDRESS") as refused:
        create_app(settings)
    assert refused.value.code == "invalid_settings"


def test_a_job_runs_as_a_ray_task_and_registers_its_model(service, job_body) -> None:
    job_id = submit(service, job_body)
    (done,) = wait(service, [job_id], lambda j: j["status"] in ENDED)
    assert done["status"] == "succeeded", (done["error"], done["log_tail"])
    log = "\n".join(done["log_tail"])
    # The files went through the object store to a node that cannot see the state folder.
    assert "put into the Ray object store" in log and "declares 1 CPU" in log
    assert "running on Ray node" in log and "registered model" in log
    assert done["progress"] == 1.0 and done["attempts"] == 1
    model = service.http.get(f"/models/{done['model_id']}", headers=service.auth)
    assert model.status_code == 200 and model.json()["job_id"] == job_id


def test_cancel_reaches_the_ray_task(service, job_body) -> None:
    job_id = submit(service, {**job_body, "epochs": 400})
    wait(service, [job_id], on_ray)
    r = service.http.post(f"/merge-jobs/{job_id}/cancel", headers=service.auth)
    assert r.status_code == 200 and r.json()["status"] == "cancelled", r.text
    # Written only once the task has ended after the cancel, however Ray ends it (each way
    # is driven in test_ray_follow.py): TaskCancelledError, a plain end of the stream, or
    # the task outlived its grace and its worker was killed.
    # 60 s once ran out on a slow, loaded 2-core machine; the bound is for an async event.
    (cancelled,) = wait(
        service, [job_id], lambda j: "stopped: cancelled on request" in j["log_tail"][-1], 180
    )
    assert cancelled["status"] == "cancelled" and cancelled["model_id"] is None


def test_a_gpu_job_declares_a_gpu_to_ray(service, job_body) -> None:
    job_id = submit(service, {**job_body, "gpu": True})
    (failed,) = wait(service, [job_id], lambda j: j["status"] in ENDED)
    log = "\n".join(failed["log_tail"])
    # Placed on the only node that declares a GPU, which then has no CUDA to run on.
    assert "declares 1 CPU and 1 GPU" in log and "GPU ids 0" in log, log
    assert failed["status"] == "failed" and "CUDA is not available" in failed["error"]


def test_killing_the_node_that_runs_a_job_retries_it_once(service, job_body) -> None:
    # The worker is the only node with a CPU, so the job runs there.
    job_id = submit(service, {**job_body, **LONG_JOB})
    wait(service, [job_id], on_ray)
    service.worker.kill()
    (requeued,) = wait(service, [job_id], lambda j: j["attempts"] == 2)
    log = "\n".join(requeued["log_tail"])
    assert "its Ray task was lost" in log and "re-queued for attempt 2" in log, log
    # The attempt waits in Ray's queue until a node with a CPU joins, then runs there.
    service.cluster.add_worker()
    (done,) = wait(service, [job_id], lambda j: j["status"] in ENDED)
    assert done["status"] == "succeeded" and done["attempts"] == 2, done
    assert sum("running on Ray node" in line for line in done["log_tail"]) == 2
    assert models_of(service, job_id) == 1


def test_the_compose_join_script_adds_a_resourceless_node_then_becomes_its_command(
    service,
) -> None:
    # docker/ray-join.sh as an API replica runs it, with a driver in place of `immp serve`.
    probe = (
        "import os, ray; ray.init(address=os.environ['IMMP_RAY_ADDRESS']); "
        "alive = [n for n in ray.nodes() if n['Alive']]; "
        "print(len(alive), ray.cluster_resources().get('CPU'), os.getpid())"
    )
    joined = subprocess.Popen(
        in_namespace("sh", str(REPO / "docker" / "ray-join.sh"), sys.executable, "-c", probe),
        env={
            **ray_environment(),
            "IMMP_RAY_ADDRESS": service.cluster.address,
            # The image has `ray` on its PATH; here it is beside this interpreter.
            "PATH": os.pathsep.join([str(Path(RAY).parent), os.environ.get("PATH", "")]),
        },
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    node = RayNode(joined)
    service.cluster.nodes.append(node)  # its daemons are killed with the cluster
    stdout, stderr = joined.communicate(timeout=120)
    assert joined.returncode == 0, stderr.decode()[-2000:]
    # The last line is the probe's; `ray start` prints before it.
    alive, cpus, pid = stdout.decode().splitlines()[-1].split()
    # exec: the command is the script's own process, not a child of a shell.
    assert int(pid) == joined.pid
    # The new node offers nothing: the one live worker's CPU is all the cluster has.
    assert float(cpus) == 1.0 and int(alive) >= 2, (alive, cpus)


def test_a_job_whose_server_died_is_retaken_once_after_its_lease(service, job_body) -> None:
    job_id = submit(service, {**job_body, **LONG_JOB})
    wait(service, [job_id], on_ray)
    # The driver dies: Ray ends the tasks it owned, and the job's lease runs out.
    service.server.kill()
    service.server.start()
    (done,) = wait(service, [job_id], lambda j: j["status"] in ENDED)
    assert done["status"] == "succeeded" and done["attempts"] == 2, done
    log = "\n".join(done["log_tail"])
    assert "lease ran out" in log and "re-queued for attempt 2" in log, log
    assert models_of(service, job_id) == 1


def test_sigterm_stops_the_server_that_drives_ray_cleanly(service) -> None:
    # ray.init installs a SIGTERM handler of its own; the executor puts uvicorn's back, so
    # SIGTERM drains the server, gives its jobs back, and uvicorn ends by re-raising the
    # signal (with Ray's handler left in place the process aborts: -SIGABRT).
    process = service.server.process
    assert process is not None
    process.terminate()
    assert process.wait(timeout=60) == -signal.SIGTERM
    assert "Application shutdown complete" in (service.server.root / "server.log").read_text()


def test_the_namespace_has_only_loopback(namespace) -> None:
    links = subprocess.run(
        in_namespace("ip", "-o", "link", "show", "up"), capture_output=True, text=True, check=True
    )
    assert [line.split(":")[1].strip() for line in links.stdout.splitlines()] == ["lo"]
