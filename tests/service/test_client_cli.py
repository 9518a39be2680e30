"""`ZooClient` errors, the plan CSV, and `immp plan` / `immp model pull` over real HTTP."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from service.client import ZooClient, ZooError
from service.errors import InvalidInputError
from service.plan_csv import read_histories, write_plans

REPO = Path(__file__).resolve().parents[2]

# Two scenes: an ego walking +x and one neighbour; scene b's ego misses its oldest point.
HISTORIES = "scene,agent,step,x,y\n" + "".join(
    f"{scene},{agent},{step},{step * speed},{offset}\n"
    for scene in ("a", "b")
    for agent, speed, offset in (("ego", 0.4, 0.0), ("ped7", 0.3, 1.5))
    for step in range(8)
    if (scene, agent, step) != ("b", "ego", 0)
)


def immp(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "immp_core.cli", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, **(env or {})},
    )


def test_histories_csv_to_scenes() -> None:
    labels, scenes = read_histories(HISTORIES)
    assert labels == ["a", "b"]
    assert scenes[0]["ego_history"][7] == pytest.approx([2.8, 0.0])
    assert scenes[0]["neighbors"][0]["history"][0] == [0.0, 1.5]
    assert scenes[1]["ego_history"][0] is None and scenes[1]["ego_history"][1] is not None
    lines = write_plans(["a"], [[[1.0, 2.0]] * 12]).splitlines()
    assert lines[:2] == ["scene,step,x,y", "a,1,1.000000,2.000000"] and len(lines) == 13


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("scene,agent,x,y\n", "line 1: the header"),
        ("scene,agent,step,x,y\na,ego,8,0,0\n", "line 2: field 'step': 8 is outside 0..7"),
        ("scene,agent,step,x,y\na,ego,1,0,nan\n", "line 2: field 'y': not a finite number"),
        ("scene,agent,step,x,y\na,ego,1,zero,0\n", "line 2: field 'x': not a number"),
        ("scene,agent,step,x,y\na,ped,1,0,0\n", "scene 'a' has no agent 'ego'"),
        ("scene,agent,step,x,y\na,ego,1,0,0\na,ego,1,0,0\n", "line 3: scene 'a' agent 'ego'"),
    ],
)
def test_bad_histories_name_the_line_and_field(text: str, message: str) -> None:
    with pytest.raises(InvalidInputError, match=message):
        read_histories(text)


def test_client_errors_carry_the_problem_code(service_env) -> None:
    zoo = ZooClient(service_env.url, service_env.user_token)
    with zoo, pytest.raises(ZooError) as refused:
        zoo.model("nobody@latest")
    assert (refused.value.code, refused.value.status) == ("model_name_not_found", 404)
    with ZooClient("http://127.0.0.1:9", "x") as nowhere, pytest.raises(ZooError) as down:
        nowhere.models()
    assert down.value.code == "unreachable"


def test_cli_plans_a_csv_and_pulls_a_model(
    service_env, tiny_models, register_model, tmp_path: Path
) -> None:
    env = service_env
    model_id = register_model(env, tiny_models, seed=3)
    remote = {"IMMP_URL": env.url, "IMMP_TOKEN": env.user_token}
    named = immp("model", "name", model_id, "lobby", env=remote)
    assert (named.returncode, named.stdout.strip()) == (0, "lobby@1"), named.stderr
    (tmp_path / "histories.csv").write_text(HISTORIES)
    out = tmp_path / "plans.csv"
    done = immp(
        "plan",
        "lobby@latest",
        "--histories",
        str(tmp_path / "histories.csv"),
        "--out",
        str(out),
        env=remote,
    )
    assert done.returncode == 0, done.stderr
    _, scenes = read_histories(HISTORIES)
    with ZooClient(env.url, env.user_token) as zoo:
        expected = zoo.plan(model_id, scenes)["plans"]
    rows = out.read_text().splitlines()
    assert rows[0] == "scene,step,x,y" and len(rows) == 1 + 2 * 12
    assert [float(v) for v in rows[13].split(",")[2:]] == pytest.approx(expected[1][0], abs=1e-6)

    pulled = immp(
        "model",
        "pull",
        "lobby@1",
        "--format",
        "torchscript",
        "--out",
        str(tmp_path / "m.pt"),
        env=remote,
    )
    assert pulled.returncode == 0, pulled.stderr
    assert isinstance(torch.jit.load(tmp_path / "m.pt"), torch.jit.ScriptModule)

    no_token = immp("model", "card", model_id, env={"IMMP_TOKEN": ""})
    assert no_token.returncode == 2 and "--token" in no_token.stderr
    unknown = immp("job", "cancel", "job_nope", env=remote)
    assert unknown.returncode == 2 and "job_not_found" in unknown.stderr
