"""Named models: versions of a name, aliases that move, and `/plan` by `name@alias`."""

from __future__ import annotations

import pytest

# A walker going +x at 1 m per 0.4 s step with one neighbour beside it.
SCENE = {
    "ego_history": [[float(step), 0.0] for step in range(8)],
    "neighbors": [{"history": [[float(step), 1.5] for step in range(8)]}],
}


@pytest.fixture
def two_models(service_env, tiny_models, register_model) -> tuple[str, str]:
    return (
        register_model(service_env, tiny_models, seed=1),
        register_model(service_env, tiny_models, seed=2),
    )


def plan(env, ref: str):
    return env.http.post("/plan", headers=env.auth(), json={"model_id": ref, "scenes": [SCENE]})


def put_alias(env, alias: str, version: int, name: str = "lobby"):
    return env.http.put(
        f"/model-names/{name}/aliases/{alias}", headers=env.auth(), json={"version": version}
    )


def test_naming_gives_versions_and_an_alias_moves_what_plan_serves(service_env, two_models):
    env, (first, second) = service_env, two_models
    r = env.http.put(f"/models/{first}/name", headers=env.auth(), json={"name": "lobby"})
    assert (r.status_code, r.json()["version"], r.json()["ref"]) == (201, 1, "lobby@1")
    again = env.http.put(f"/models/{first}/name", headers=env.auth(), json={"name": "lobby"})
    assert (again.status_code, again.json()["version"]) == (200, 1)
    r = env.http.put(f"/models/{second}/name", headers=env.auth(), json={"name": "lobby"})
    assert r.json()["version"] == 2
    assert env.http.get(f"/models/{second}", headers=env.auth()).json()["name"] == "lobby"

    by_id = {ref: plan(env, ref).json() for ref in (first, second)}
    assert by_id[first]["plans"] != by_id[second]["plans"]
    assert put_alias(env, "production", 1).json()["ref"] == "lobby@production"
    served = plan(env, "lobby@production").json()
    assert served == by_id[first]
    put_alias(env, "production", 2)
    assert plan(env, "lobby@production").json() == by_id[second]
    assert plan(env, "lobby@1").json() == by_id[first]
    assert plan(env, "lobby@latest").json()["model_id"] == second
    assert env.http.get("/models/lobby@production", headers=env.auth()).json()["id"] == second

    listing = env.http.get("/model-names/lobby", headers=env.auth()).json()
    assert [v["model_id"] for v in listing["versions"]] == [first, second]
    assert listing["aliases"] == {"production": 2}
    named = env.http.get("/models", headers=env.auth(), params={"name": "lobby"}).json()
    assert sorted(m["id"] for m in named["items"]) == sorted([first, second])

    r = env.http.delete("/model-names/lobby/aliases/production", headers=env.auth())
    assert r.status_code == 204
    assert plan(env, "lobby@production").json()["code"] == "alias_not_found"


@pytest.mark.parametrize(
    ("ref", "status", "code"),
    [
        ("lobby@9", 404, "model_version_not_found"),
        ("lobby@staging", 404, "alias_not_found"),
        ("nobody@latest", 404, "model_name_not_found"),
        ("@production", 422, "invalid_model_ref"),
        ("lobby@", 422, "invalid_model_ref"),
        ("Lobby@1", 422, "invalid_name"),
        ("mdl_missing", 404, "model_not_found"),
    ],
)
def test_bad_references_are_problems(service_env, two_models, ref, status, code) -> None:
    env = service_env
    env.http.put(f"/models/{two_models[0]}/name", headers=env.auth(), json={"name": "lobby"})
    r = plan(env, ref)
    assert (r.status_code, r.json()["code"]) == (status, code), r.text


def test_naming_and_alias_refusals(service_env, two_models) -> None:
    env, (first, _second) = service_env, two_models
    env.http.put(f"/models/{first}/name", headers=env.auth(), json={"name": "lobby"})
    before = env.snapshot()
    other = env.http.put(f"/models/{first}/name", headers=env.auth(), json={"name": "atrium"})
    assert (other.status_code, other.json()["code"]) == (409, "model_already_named")
    for alias, version, code in (
        ("latest", 1, "invalid_name"),
        ("9lives", 1, "invalid_name"),
        ("production", 5, "model_version_not_found"),
    ):
        r = put_alias(env, alias, version)
        assert r.json()["code"] == code, (alias, r.text)
    bad_name = env.http.put(f"/models/{first}/name", headers=env.auth(), json={"name": "../x"})
    assert bad_name.json()["code"] == "invalid_name"
    missing = env.http.put("/models/mdl_none/name", headers=env.auth(), json={"name": "lobby"})
    assert missing.json()["code"] == "model_not_found"
    assert env.snapshot() == before
