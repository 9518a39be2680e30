"""The README tutorial, run as written: its shell block, then its Python block, against
the real server the shell block starts (on a free port instead of 8000)."""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from service.settings import Settings
from service.stores.metadata import metadata_store_for_url

REPO = Path(__file__).resolve().parents[2]
BLOCK = r"<!-- tutorial:{name} -->\n```\w+\n(.*?)\n```"


def tutorial_block(name: str) -> str:
    match = re.search(BLOCK.format(name=name), (REPO / "README.md").read_text(), re.DOTALL)
    assert match, f"README has no tutorial:{name} block"
    return match.group(1)


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def test_the_readme_tutorial_runs_as_written(tmp_path: Path) -> None:
    # The tutorial's relative paths: `.venv` is the interpreter running this test, `data` the
    # checkout's; PYTHONPATH makes the commands run this checkout's code.
    (tmp_path / ".venv").symlink_to(Path(sys.executable).parent.parent)
    (tmp_path / "data").symlink_to(REPO / "data")
    (tmp_path / "tutorial.py").write_text(tutorial_block("python"))
    port = str(free_port())
    shell = tutorial_block("cli").replace("8000", port)
    script = (
        "set -euo pipefail\ntrap 'kill $(jobs -p) 2>/dev/null' EXIT\n"
        + shell
        + "\n.venv/bin/python tutorial.py\n"
    )
    run = subprocess.run(
        ["bash", "-c", script],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=900,
        env={**os.environ, "PYTHONPATH": str(REPO), "IMMP_CACHE_DIR": str(tmp_path / "cache")},
    )
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    out = run.stdout
    # The CLI card, then the Python one after the second merge moved `production`.
    assert "# Model card: lobby@1" in out and "# Model card: lobby@2" in out
    assert "| lobby | target |" in out
    plans = (tmp_path / "plans.csv").read_text().splitlines()
    assert plans[0] == "scene,step,x,y" and len(plans) == 13 and plans[1].startswith("s1,1,")
    assert isinstance(torch.jit.load(tmp_path / "lobby.pt"), torch.jit.ScriptModule)
    served, on_robot = re.search(r"served (\[.*?\]) on the robot (\[.*?\])", out).groups()
    assert json.loads(served) == pytest.approx(json.loads(on_robot), abs=1e-5)

    # The shell's trap has stopped the server; its SQLite file says what the names hold.
    store = metadata_store_for_url(Settings(state_dir=tmp_path / "zoo").db_url)
    assert [v.version for v in store.list_model_versions("lobby")] == [1, 2]
    assert store.get_alias("lobby", "production").version == 2
