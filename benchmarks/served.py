"""A fresh service as a user starts it, for benchmarks that go through the API.

`immp db upgrade` and `immp token create` on a new data directory, then `immp serve` on a
free port of 127.0.0.1 in a child process; what the benchmark gets is a `ZooClient` with
a contributor token (a user's rights and pushing checkpoints), the client users script
with.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import httpx

from service.client import ZooClient

REPO = Path(__file__).resolve().parents[1]


def _immp(*args: str) -> str:
    command = [sys.executable, "-m", "immp_core.cli", *args]
    return subprocess.run(command, cwd=REPO, check=True, capture_output=True, text=True).stdout


@dataclass(frozen=True)
class Server:
    """A running `immp serve`: where it answers, and its process (for its memory and CPU)."""

    url: str
    pid: int

    def memory_mb(self, field: str) -> float:
        """A /proc status field of the server process (Linux): VmRSS now, VmHWM its peak."""
        status = Path(f"/proc/{self.pid}/status").read_text()
        line = next(line for line in status.splitlines() if line.startswith(f"{field}:"))
        return int(line.split()[1]) / 1024  # kB

    def cpu_seconds(self) -> float:
        """CPU time the server has used so far (user + system, all threads of the server
        process and of its live child processes: `--workers`)."""
        return sum(_cpu_seconds(pid) for pid in _process_tree(self.pid))


def _process_tree(pid: int) -> list[int]:
    """`pid` and its live descendants (Linux /proc)."""
    tree, index = [pid], 0
    while index < len(tree):
        for task in Path(f"/proc/{tree[index]}/task").iterdir():
            tree.extend(int(child) for child in (task / "children").read_text().split())
        index += 1
    return tree


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@contextmanager
def _running(
    command: list[str], log_path: Path, cwd: Path, env: dict[str, str] | None = None
) -> Iterator[tuple[str, int]]:
    """`command` + `--port P` in a child process on a free loopback port P, once its
    /readyz answers 200: (its URL, its pid); it stops after."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    log = log_path.open("wb")
    server = subprocess.Popen(
        [*command, "--port", str(port)],
        cwd=cwd,
        stdout=log,
        stderr=subprocess.STDOUT,
        env=None if env is None else {**os.environ, **env},
    )
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                if httpx.get(f"{url}/readyz").status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if server.poll() is not None or time.monotonic() > deadline:
                raise SystemExit(f"server did not start; see {log_path}")
            time.sleep(0.2)
        yield url, server.pid
    finally:
        server.terminate()
        server.wait(timeout=60)
        log.close()


@contextmanager
def running_server(data_dir: Path, workers: int = 1) -> Iterator[Server]:
    """`immp serve --data-dir data_dir --workers N` on a free loopback port; it stops after."""
    command = [sys.executable, "-m", "immp_core.cli", "serve"]
    command += ["--data-dir", str(data_dir), "--workers", str(workers)]
    with _running(command, data_dir / "server.log", REPO) as (url, pid):
        yield Server(url, pid)


@contextmanager
def running_fixed_answer_server(answer: bytes, log_dir: Path) -> Iterator[Server]:
    """`fixed_answer_app.py` (every request answered with `answer`) under uvicorn as
    `immp serve` runs it (its default parser and loop, the access log on), one worker."""
    answer_path = log_dir / "fixed-answer.json"
    answer_path.write_bytes(answer)
    command = [sys.executable, "-m", "uvicorn", "fixed_answer_app:app", "--host", "127.0.0.1"]
    env = {"IMMP_FIXED_ANSWER": str(answer_path)}
    with _running(command, log_dir / "fixed-answer.log", REPO / "benchmarks", env) as (url, pid):
        yield Server(url, pid)


@contextmanager
def served_with_server(data_dir: Path) -> Iterator[tuple[ZooClient, Server]]:
    """A client of `immp serve --data-dir data_dir` with a contributor token (it pushes the
    pool as well as merging), and the server; the server stops after."""
    _immp("db", "upgrade", "--data-dir", str(data_dir))
    token = _immp("token", "create", "--role", "contributor", "--data-dir", str(data_dir)).strip()
    with (
        running_server(data_dir) as server,
        ZooClient(server.url, token, timeout=120, progress=False) as client,
    ):
        yield client, server


@contextmanager
def served(data_dir: Path) -> Iterator[ZooClient]:
    """`served_with_server`'s client alone."""
    with served_with_server(data_dir) as (client, _server):
        yield client
