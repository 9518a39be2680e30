"""Export of a really merged model: safetensors bytes, and a TorchScript file that plans
like `/plan` when loaded by plain `torch.jit.load` in a process without this package."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from immp_core.checkpoints import load_checkpoint
from service.demo import scene_at, thor_table

# Runs in a fresh interpreter; importing immp_core or service there would raise.
ROBOT = """
import json, sys
sys.modules["immp_core"] = None
sys.modules["service"] = None
import torch
planner = torch.jit.load(sys.argv[1])
inputs = json.load(open(sys.argv[2]))
ego = torch.tensor(inputs["ego"], dtype=torch.float64)
neighbors = torch.tensor(inputs["neighbors"], dtype=torch.float64).reshape(len(ego), -1, 8, 2)
print(json.dumps(planner(ego, neighbors).tolist()))
"""


@pytest.fixture(scope="module")
def scenes() -> list[dict]:
    table = thor_table()
    return [scene_at(table, fraction)[0] for fraction in (0.82, 0.9, 0.95)]


def nan_arrays(scenes: list[dict]) -> dict[str, list]:
    width = max(len(s["neighbors"]) for s in scenes)
    ego = np.full((len(scenes), 8, 2), np.nan)
    neighbors = np.full((len(scenes), width, 8, 2), np.nan)
    for i, scene in enumerate(scenes):
        ego[i] = scene["ego_history"]
        for j, neighbor in enumerate(scene["neighbors"]):
            for t, point in enumerate(neighbor["history"]):
                if point is not None:
                    neighbors[i, j, t] = point
    return {"ego": ego.tolist(), "neighbors": neighbors.tolist()}


def export(env, ref: str, file_format: str):
    return env.http.get(f"/models/{ref}/export", headers=env.auth(), params={"format": file_format})


def test_safetensors_export_is_the_merged_checkpoint(module_service_env, merged_on_thor) -> None:
    env, model_id = module_service_env, merged_on_thor["model_id"]
    r = export(env, model_id, "safetensors")
    assert r.status_code == 200, r.text
    assert f'filename="{model_id}.safetensors"' in r.headers["content-disposition"]
    model = env.http.get(f"/models/{model_id}", headers=env.auth()).json()
    assert r.content == env.http.get(model["file_url"], headers=env.auth()).content
    assert load_checkpoint(r.content).meta.selection == "merged"


def test_torchscript_plans_like_plan_without_the_package(
    module_service_env, merged_on_thor, scenes, tmp_path: Path
) -> None:
    env = module_service_env
    env.http.put(
        f"/models/{merged_on_thor['model_id']}/name", headers=env.auth(), json={"name": "thor"}
    )
    r = export(env, "thor@latest", "torchscript")
    assert r.status_code == 200, r.text
    (tmp_path / "planner.pt").write_bytes(r.content)
    (tmp_path / "scenes.json").write_text(json.dumps(nan_arrays(scenes)))
    robot = subprocess.run(
        [sys.executable, "-I", "-c", ROBOT, "planner.pt", "scenes.json"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert robot.returncode == 0, robot.stderr
    served = env.http.post(
        "/plan", headers=env.auth(), json={"model_id": "thor@latest", "scenes": scenes}
    ).json()
    assert served["model_id"] == merged_on_thor["model_id"]
    assert any(len(s["neighbors"]) for s in scenes)
    np.testing.assert_allclose(json.loads(robot.stdout), served["plans"], atol=1e-5)


def test_unknown_export_format_is_a_problem(module_service_env, merged_on_thor) -> None:
    r = export(module_service_env, merged_on_thor["model_id"], "onnx")
    assert (r.status_code, r.json()["code"]) == (422, "validation_error")
