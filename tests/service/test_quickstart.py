"""`immp quickstart` (`make run`) keeps its admin token off stdout (issue 12: the review
found it printed there, where logs and terminals keep it).

The default pool is written beforehand (a tiny theta_0 and one member), so the run skips
its pre-merging and goes straight to registering and serving.
"""

from __future__ import annotations

import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

import httpx

from immp_core.pool import write_pool
from service.bootstrap import POOL_FOLDER, TOKEN_FILE

REPO = Path(__file__).resolve().parents[2]
READY_LINE = "next, in another shell"


def unused_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def test_quickstart_keeps_the_admin_token_in_an_owner_only_file(tmp_path, tiny_models) -> None:
    state = tmp_path / "immp"
    write_pool(state / POOL_FOLDER, tiny_models.theta0, [tiny_models.member("hotel")])
    port = unused_port()
    command = [sys.executable, "-m", "immp_core.cli", "quickstart", "--port", str(port)]
    log = tmp_path / "quickstart.log"
    with open(log, "wb") as out:
        process = subprocess.Popen(
            [*command, "--state-dir", str(state)], stdout=out, stderr=subprocess.STDOUT, cwd=REPO
        )
    try:
        deadline = time.monotonic() + 120
        while READY_LINE not in log.read_text() and time.monotonic() < deadline:
            assert process.poll() is None, log.read_text()
            time.sleep(0.2)
        printed = log.read_text()
        assert READY_LINE in printed, printed
        token_path = state / TOKEN_FILE
        secret = token_path.read_text().strip()
        assert secret and secret not in printed
        assert str(token_path) in printed
        assert stat.S_IMODE(token_path.stat().st_mode) == 0o600
        url = f"http://127.0.0.1:{port}"
        while time.monotonic() < deadline:
            try:
                pool = httpx.get(
                    f"{url}/admin/pool", headers={"Authorization": f"Bearer {secret}"}, timeout=5
                )
                break
            except httpx.TransportError:
                time.sleep(0.2)
        assert pool.status_code == 200, pool.text
        assert len(pool.json()["items"]) == 2
    finally:
        process.terminate()
        process.wait(timeout=30)
