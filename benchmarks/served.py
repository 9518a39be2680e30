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
def running_server(data_dir: Path, workers: int = 1) -> Iterator[Server]:
    """`immp serve --data-dir data_dir --workers N` on a free loopback port; it stops after."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    log = (data_dir / "server.log").open("wb")
    command = ["serve", "--port", str(port), "--data-dir", str(data_dir), "--workers", str(workers)]
    server = subprocess.Popen(
        [sys.executable, "-m", "immp_core.cli", *command],
        cwd=REPO,
        stdout=log,
        stderr=subprocess.STDOUT,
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
                raise SystemExit(f"server did not start; see {data_dir / 'server.log'}")
            time.sleep(0.2)
        yield Server(url, server.pid)
    finally:
        server.terminate()
        server.wait(timeout=60)
        log.close()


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
