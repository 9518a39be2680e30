"""`immp demo`, the main job's walk-through, against a real uvicorn server and real pools.

Two pools are registered, a small DIPP one first and a larger GameTheoretic one after: the
demo merges the architecture most members share (a server keeps older pools), uploads the
THÖR run, and prints the merged planner's change against constant velocity.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from service.client import ZooClient
from service.demo import run_demo

TINY = {
    "gametheoretic": {"hidden": 8},
    "dipp": {"hidden": 8, "heads": 2, "feedforward": 16, "layers": 1},
}


@pytest.fixture(scope="module")
def pools(tmp_path_factory: pytest.TempPathFactory, tiny_pool_of) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("pools")
    return (
        tiny_pool_of(root / "dipp", "dipp", ("hotel",), TINY["dipp"], 200, 80),
        tiny_pool_of(
            root / "gametheoretic",
            "gametheoretic",
            ("hotel", "zara1"),
            TINY["gametheoretic"],
            200,
            80,
        ),
    )


def test_demo_merges_the_architecture_most_members_share(service_env, pools, capsys) -> None:
    zoo = ZooClient(service_env.url, service_env.user_token, progress=False)
    for pool_dir in pools:  # the smaller pool first: the listing's first member is DIPP
        zoo.push_pool(pool_dir)
    model_id = run_demo(service_env.url, service_env.user_token, epochs=1)

    printed = capsys.readouterr().out
    assert "1. pool: 4 'gametheoretic' checkpoints from hotel, zara1" in printed
    model = zoo.model(model_id)
    architectures = {c["id"]: c["architecture"] for c in zoo.checkpoints()}
    assert {architectures[member] for member in model["weights"]} == {"gametheoretic"}
    assert architectures[model["checkpoint_id"]] == "gametheoretic"
    test_metrics = model["metrics"]["target_test"]
    change = re.search(r"ADE against constant velocity: ([+-]\d+\.\d) %", printed)
    assert change is not None, printed
    expected = 100 * (test_metrics["merged"]["ade"] / test_metrics["constant_velocity"]["ade"] - 1)
    assert float(change.group(1)) == pytest.approx(expected, abs=0.06)
    # Each row's ADE sits under the header's ADE, however long the best member's label.
    lines = printed.splitlines()
    column = next(line for line in lines if "target test (" in line).index("ADE")
    for name, key in (
        ("merged", "merged"),
        ("constant velocity", "constant_velocity"),
        ("best member on val (", "best_member"),
    ):
        row = next(line for line in lines if line.strip().startswith(name))
        assert row[column:].split()[0] == f"{test_metrics[key]['ade']:.3f}", printed
    assert "5. POST /plan" in printed
