"""Fixtures for service tests: migrated data dirs, real servers on 127.0.0.1, tokens, tiny
real checkpoints and target tables cut from the shipped ETH-UCY files.

- `backend`: "sqlite" unless a module or test parametrizes it over `BACKENDS` (indirect);
  "postgresql" runs on a fresh database of the server at IMMP_TEST_POSTGRES_URL (.ci/run
  starts one) and is skipped only when that variable is unset.
- `service_env` / `module_service_env`: a migrated data dir with a real database of the
  `backend`, the app, a real uvicorn server in a thread on a free port, an httpx client,
  an admin and a user token, and `snapshot()` of every row and blob file (for "nothing
  changed" checks).
- `migrated`: settings of a fresh migrated data dir (and `backend` database), nothing running.
- `spawn_server(data_dir)`: `immp serve` in a subprocess (kill it to test restarts).
- `tiny_models`: a seeded theta_0 of a tiny real backbone and members derived from it.
- `upload_parts(ckpt, ...)`: the multipart `files`/`data` of a `POST /checkpoints`.
- `register_merged_model(env, tiny_models, seed)`: a model row over a seeded merged checkpoint.
- `merged_on_thor`: a real finished one-epoch IMMP job on the module's server.
- `eth_table(lines)`: CSV bytes `frame,agent_id,x,y` from `biwi_hotel.txt` (25 fps);
  `eth_dataset(env)` uploads 2,000 of its rows as a dataset and answers the id.
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import torch
import uvicorn
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

from immp_core.checkpoints import (
    SHARED_DOMAIN,
    Checkpoint,
    CheckpointMeta,
    checkpoint_to_bytes,
    state_sha256,
)
from immp_core.data.domains import load_split
from immp_core.models.registry import build
from immp_core.pretrain import pretrain_on_samples
from service import schema
from service.app import create_app
from service.auth import create_token
from service.settings import Settings
from service.stores.records import NewModel, Role
from service.stores.sql import create_sql_engine

REPO = Path(__file__).resolve().parents[2]
ETH_HOTEL = REPO / "data" / "eth_ucy" / "files" / "biwi_hotel.txt"
ETH_FPS = 25.0  # ETH-UCY frame numbers count at 25 fps (annotated every 10th frame)
TEST_MAX_UPLOAD = 512 * 1024
TABLES = (
    "checkpoints",
    "datasets",
    "merge_jobs",
    "models",
    "model_versions",
    "model_aliases",
    "tokens",
)
TINY_ARCHITECTURE = "gametheoretic"
TINY_CONFIG = {"hidden": 8}
TINY_COMPONENT = "planner"
POSTGRES_URL = os.environ.get("IMMP_TEST_POSTGRES_URL")
BACKENDS = [
    "sqlite",
    pytest.param(
        "postgresql",
        marks=pytest.mark.skipif(POSTGRES_URL is None, reason="IMMP_TEST_POSTGRES_URL is unset"),
    ),
]


@pytest.fixture(scope="module")
def backend(request: pytest.FixtureRequest) -> str:
    """The metadata database kind; parametrize it (indirect) over BACKENDS to run on both."""
    return str(getattr(request, "param", "sqlite"))


@contextmanager
def fresh_database(backend: str) -> Iterator[str | None]:
    """None for SQLite (the state dir's own file), else the URL of a new empty PostgreSQL
    database, dropped afterwards."""
    if backend == "sqlite":
        yield None
        return
    assert POSTGRES_URL is not None  # BACKENDS skips postgresql without it
    name = f"immp_test_{secrets.token_hex(6)}"
    server = create_engine(POSTGRES_URL, isolation_level="AUTOCOMMIT")
    with server.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    try:
        yield make_url(POSTGRES_URL).set(database=name).render_as_string(hide_password=False)
    finally:
        with server.connect() as conn:
            # FORCE: servers and workers of the test may still hold connections.
            conn.execute(text(f'DROP DATABASE "{name}" WITH (FORCE)'))
        server.dispose()


def migrated_settings(
    data_dir: Path, database_url: str | None = None, **overrides: Any
) -> Settings:
    """Settings for `data_dir` (and `database_url`, else its SQLite file) at the head revision."""
    if database_url is not None:
        overrides["database_url"] = database_url
    settings = Settings(state_dir=data_dir, max_upload_bytes=TEST_MAX_UPLOAD, **overrides)
    engine = create_sql_engine(settings.db_url)
    schema.upgrade(engine)
    engine.dispose()
    return settings


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@contextmanager
def running_server(app: Any) -> Iterator[str]:
    """The app behind a real uvicorn server in a thread on 127.0.0.1; yields its base URL."""
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=0, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.01)
    port = server.servers[0].sockets[0].getsockname()[1]
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=20)


def snapshot(settings: Settings) -> dict[str, Any]:
    """Every row of every table and every file under the data dir's blob folder."""
    engine = create_sql_engine(settings.db_url)
    with engine.connect() as conn:
        rows = {t: sorted(map(repr, conn.execute(text(f"SELECT * FROM {t}")))) for t in TABLES}
    engine.dispose()
    blob_root = Path(settings.blobs_url.removeprefix("file://"))
    files = (
        sorted(
            (str(p.relative_to(blob_root)), hashlib.sha256(p.read_bytes()).hexdigest())
            for p in blob_root.rglob("*")
            if p.is_file()
        )
        if blob_root.exists()
        else []
    )
    return {"rows": rows, "blobs": files}


@dataclass
class ServiceEnv:
    settings: Settings
    app: Any
    url: str
    http: httpx.Client
    admin_token: str
    user_token: str

    def auth(self, token: str | None = None) -> dict[str, str]:
        return {"Authorization": f"Bearer {token or self.user_token}"}

    @property
    def admin(self) -> dict[str, str]:
        return self.auth(self.admin_token)

    def snapshot(self) -> dict[str, Any]:
        return snapshot(self.settings)


@contextmanager
def service_running(
    data_dir: Path, backend: str = "sqlite", **overrides: Any
) -> Iterator[ServiceEnv]:
    with fresh_database(backend) as database_url:
        settings = migrated_settings(data_dir, database_url, **overrides)
        app = create_app(settings)
        store = app.state.metadata_store
        admin_token, _ = create_token(store, "test-admin", Role.ADMIN)
        # The default token registers checkpoints too, so it is a contributor's.
        user_token, _ = create_token(store, "test-contributor", Role.CONTRIBUTOR)
        with running_server(app) as url, httpx.Client(base_url=url, timeout=60) as http:
            yield ServiceEnv(settings, app, url, http, admin_token, user_token)
        # The app's own pool must let go before the database can be dropped cleanly.
        store.engine.dispose()


@pytest.fixture
def migrated(tmp_path: Path, backend: str) -> Iterator[Settings]:
    """Settings of a fresh data dir whose database is at the head revision (no server)."""
    with fresh_database(backend) as database_url:
        yield migrated_settings(tmp_path / "immp", database_url)


@pytest.fixture
def service_env(tmp_path: Path, backend: str) -> Iterator[ServiceEnv]:
    with service_running(tmp_path / "immp", backend) as env:
        yield env


@pytest.fixture
def service_with(tmp_path: Path) -> Callable[..., Any]:
    """`with service_with(**settings_overrides) as env:` a server with its own settings."""
    return lambda **overrides: service_running(tmp_path / "immp-custom", **overrides)


@pytest.fixture(scope="module")
def module_service_env(
    tmp_path_factory: pytest.TempPathFactory, backend: str
) -> Iterator[ServiceEnv]:
    with service_running(tmp_path_factory.mktemp("service") / "immp", backend) as env:
        yield env


@dataclass
class ServerProcess:
    """`immp serve` in a child process; `kill()` is a crash, `stop()` a clean shutdown."""

    process: subprocess.Popen[bytes]
    url: str
    log_path: Path

    def wait_ready(self, timeout: float = 60) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"server exited: {self.log_path.read_text()}")
            try:
                if httpx.get(f"{self.url}/readyz", timeout=2).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        raise RuntimeError(f"server not ready: {self.log_path.read_text()}")

    def kill(self) -> None:
        self.process.kill()
        self.process.wait(timeout=30)

    def stop(self) -> None:
        self.process.terminate()
        self.process.wait(timeout=30)

    def log(self) -> str:
        return self.log_path.read_text()


@pytest.fixture
def spawn_server(tmp_path: Path) -> Iterator[Callable[..., ServerProcess]]:
    """Start `immp serve --data-dir DIR [--workers N]` on a free port; every child is stopped
    at teardown."""
    started: list[ServerProcess] = []

    def spawn(
        data_dir: Path,
        *,
        wait: bool = True,
        env: dict[str, str] | None = None,
        workers: int = 1,
    ) -> ServerProcess:
        port = free_port()
        log_path = tmp_path / f"server-{port}.log"
        command = [
            sys.executable,
            "-m",
            "immp_core.cli",
            "serve",
            "--port",
            str(port),
            "--data-dir",
            str(data_dir),
            "--workers",
            str(workers),
        ]
        with open(log_path, "wb") as log:
            process = subprocess.Popen(
                command,
                stdout=log,
                stderr=subprocess.STDOUT,
                cwd=REPO,
                env={**os.environ, "IMMP_MAX_UPLOAD_BYTES": str(TEST_MAX_UPLOAD), **(env or {})},
            )
        server = ServerProcess(process, f"http://127.0.0.1:{port}", log_path)
        started.append(server)
        if wait:
            server.wait_ready()
        return server

    yield spawn
    for server in started:
        if server.process.poll() is None:
            server.stop()


@dataclass
class TinyModels:
    """A seeded theta_0 of a tiny real backbone and members that start from it."""

    theta0: Checkpoint
    _members: dict[tuple[str, str, int | None, int], Checkpoint] = field(default_factory=dict)

    @property
    def theta0_sha256(self) -> str:
        return self.theta0.meta.theta0_sha256

    def member(
        self, domain: str, selection: str = "best_ade", epoch: int | None = 5, seed: int = 0
    ) -> Checkpoint:
        """theta_0 plus a seeded small step, as if trained on `domain`."""
        key = (domain, selection, epoch, seed)
        if key not in self._members:
            # The domain's characters, not only its length: hotel and zara1 must differ.
            domain_code = sum(map(ord, domain))
            generator = torch.Generator().manual_seed(seed + 7919 * domain_code + (epoch or 0))
            state = {
                name: tensor + 0.01 * torch.randn(tensor.shape, generator=generator)
                if tensor.is_floating_point()
                else tensor.clone()
                for name, tensor in self.theta0.state.items()
            }
            metrics = {"ade": 0.5 + seed / 100, "fde": 1.0, "cr": 0.01, "mr": 0.3}
            meta = CheckpointMeta(
                TINY_COMPONENT, domain, selection, epoch, metrics, self.theta0_sha256
            )
            # The full config of theta_0: the core merges members of one config only.
            self._members[key] = Checkpoint(
                self.theta0.architecture, dict(self.theta0.config), meta, state
            )
        return self._members[key]


def register_merged_model(env: ServiceEnv, models: TinyModels, seed: int = 0) -> str:
    """A model row over a `merged` checkpoint (theta_0 plus a seeded step), uploaded as a user."""
    for ckpt in (models.theta0, models.member("site", "merged", None, seed)):
        r = env.http.post("/checkpoints", headers=env.auth(), **_upload_parts(ckpt))
        assert r.status_code in (200, 201), r.text
    record = env.app.state.metadata_store.add_model(
        NewModel(checkpoint_id=r.json()["id"], job_id=None, lineage={}, weights=None, metrics={})
    )
    return str(record.id)


@pytest.fixture(scope="session")
def register_model() -> Callable[..., str]:
    """`register_merged_model` for test modules (they cannot import conftest by name in CI)."""
    return register_merged_model


def merge_on_thor(env: ServiceEnv, models: TinyModels, **changes: Any) -> dict[str, Any]:
    """A real one-epoch IMMP job over three tiny members for the THÖR run; its finished row."""
    from service.demo import THOR_FPS, thor_table

    ids = []
    for ckpt in (
        models.theta0,
        models.member("eth", "best_ade"),
        models.member("hotel", "best_fde"),
        models.member("zara1", "epoch", 5),
    ):
        r = env.http.post("/checkpoints", headers=env.auth(), **_upload_parts(ckpt))
        assert r.status_code in (200, 201), r.text
        ids.append(r.json()["id"])
    r = env.http.post(
        "/datasets",
        headers=env.auth(),
        files={"file": ("thor1.csv", thor_table())},
        data={"name": "thor1", "fps": str(THOR_FPS)},
    )
    assert r.status_code == 201, r.text
    body = {
        "architecture": models.theta0.architecture,
        "target_dataset_id": r.json()["id"],
        "checkpoint_ids": ids[1:],
        "epochs": 1,
        "finetune_epochs": 0,  # the default budget fine-tunes; one epoch of merging is enough here
        **changes,
    }
    r = env.http.post("/merge-jobs", headers=env.auth(), json=body)
    assert r.status_code == 202, r.text
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline:
        job: dict[str, Any] = env.http.get(r.headers["location"], headers=env.auth()).json()
        if job["status"] in ("succeeded", "failed", "cancelled"):
            assert job["status"] == "succeeded", job
            return job
        time.sleep(0.2)
    raise AssertionError(f"job did not finish: {job}")


@pytest.fixture(scope="module")
def merged_on_thor(module_service_env: ServiceEnv, tiny_models: TinyModels) -> dict[str, Any]:
    """The finished job of `merge_on_thor` on the module's server (one job per test module)."""
    return merge_on_thor(module_service_env, tiny_models)


def _upload_parts(
    ckpt: Checkpoint,
    *,
    filename: str = "model.safetensors",
    data: bytes | None = None,
    **metadata_changes: Any,
) -> dict[str, Any]:
    """httpx keyword arguments (`files`, `data`) of a `POST /checkpoints` for `ckpt`."""
    metadata = {
        "architecture": ckpt.architecture,
        "component": ckpt.meta.component,
        "domain": ckpt.meta.domain,
        "selection": ckpt.meta.selection,
        "epoch": ckpt.meta.epoch,
        "metrics": ckpt.meta.metrics,
        "theta0_sha256": ckpt.meta.theta0_sha256,
        **metadata_changes,
    }
    body = checkpoint_to_bytes(ckpt) if data is None else data
    return {"files": {"file": (filename, body)}, "data": {"metadata": json.dumps(metadata)}}


@pytest.fixture(scope="session")
def upload_parts() -> Callable[..., dict[str, Any]]:
    """`upload_parts(ckpt, filename=..., data=..., **metadata_changes)` -> httpx kwargs."""
    return _upload_parts


def tiny_models_of(architecture: str, config: dict[str, Any]) -> TinyModels:
    """A seeded theta_0 of `architecture` under `config`, and members made from it."""
    torch.manual_seed(0)
    model = build(architecture, config)
    state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    meta = CheckpointMeta(TINY_COMPONENT, SHARED_DOMAIN, "init", None, {}, state_sha256(state))
    return TinyModels(Checkpoint(architecture, model.config_dict(), meta, state))


@pytest.fixture(scope="session")
def tiny_models() -> TinyModels:
    return tiny_models_of(TINY_ARCHITECTURE, TINY_CONFIG)


@pytest.fixture(scope="session")
def make_tiny_models() -> Callable[[str, dict[str, Any]], TinyModels]:
    """`tiny_models_of` for test modules (they cannot import conftest by name in CI)."""
    return tiny_models_of


@pytest.fixture(scope="session")
def merge_job_on_thor() -> Callable[..., dict[str, Any]]:
    """`merge_on_thor` for test modules (they cannot import conftest by name in CI)."""
    return merge_on_thor


def eth_table_bytes(lines: int, start: int = 0) -> bytes:
    """`lines` rows of biwi_hotel.txt from row `start` as an upload CSV (frame at 25 fps)."""
    raw = ETH_HOTEL.read_text().splitlines()[start : start + lines]
    rows = []
    for line in raw:
        frame, agent, x, y = line.split()
        rows.append(f"{int(float(frame))},{int(float(agent))},{x},{y}")
    return ("frame,agent_id,x,y\n" + "\n".join(rows) + "\n").encode()


@pytest.fixture(scope="session")
def eth_table() -> Callable[..., bytes]:
    return eth_table_bytes


def upload_eth_dataset(env: ServiceEnv, lines: int = 2000, name: str = "hotel") -> str:
    """`POST /datasets` of `eth_table_bytes(lines)` as the env's default token; its id."""
    r = env.http.post(
        "/datasets",
        headers=env.auth(),
        files={"file": (f"{name}.csv", eth_table_bytes(lines))},
        data={"name": name, "fps": str(ETH_FPS)},
    )
    assert r.status_code == 201, r.text
    return str(r.json()["id"])


@pytest.fixture(scope="session")
def eth_dataset() -> Callable[..., str]:
    """`upload_eth_dataset(env, lines=2000, name="hotel")` for test modules."""
    return upload_eth_dataset


def pretrain_tiny_pool(
    pool_dir: Path,
    architecture: str,
    domains: tuple[str, ...],
    config: dict[str, Any],
    train_samples: int = 300,
    val_samples: int = 100,
) -> Path:
    """A really trained pool: one epoch per domain on the first samples of its splits."""
    for domain in domains:
        train, val = load_split(domain, "train"), load_split(domain, "val")
        pretrain_on_samples(
            architecture,
            domain,
            train.subset(np.arange(min(train_samples, len(train)))),
            val.subset(np.arange(min(val_samples, len(val)))),
            pool_dir,
            epochs=1,
            interval=1,
            seed=0,
            config=config,
            progress=False,
        )
    return pool_dir


@pytest.fixture(scope="session")
def tiny_pool_of() -> Callable[..., Path]:
    """`pretrain_tiny_pool` for test modules (they cannot import conftest by name in CI)."""
    return pretrain_tiny_pool
