"""`/plan`'s direct path answers every body exactly as FastAPI's declared route does.

A request sent as `application/json` takes the direct path (service/plan_fast_path.py);
the same body sent as `application/vnd.immp+json`, which FastAPI also reads as JSON, takes
the declared route's own handler. Both must give the same status and the same JSON, valid
or not, through a real server; a well-formed request never reaches the declared route.
"""

from __future__ import annotations

import json
from typing import Any

import pytest

from service.routes import plan as plan_routes

DIRECT = "application/json"
DECLARED = "application/vnd.immp+json"


def _ego(length: int = 8) -> list[Any]:
    return [[0.4 * i, 0.1 * i] for i in range(length)]


def _bodies(model_id: str, thor_scenes: list[dict]) -> dict[str, str]:
    scenes = json.dumps(thor_scenes[:3])
    return {
        "real scenes": json.dumps({"model_id": model_id, "scenes": thor_scenes[:3]}),
        "integers, nulls and a missing neighbour point": json.dumps(
            {
                "model_id": model_id,
                "scenes": [
                    {
                        "ego_history": [None, [1, 0], *_ego()[2:]],
                        "neighbors": [{"history": [None] * 7 + [[2, 3]]}],
                    }
                ],
            }
        ),
        "a scene without its current point": json.dumps(
            {"model_id": model_id, "scenes": [{"ego_history": [*_ego()[:7], None]}]}
        ),
        "an unknown model": json.dumps({"model_id": "mdl_unknown", "scenes": thor_scenes[:1]}),
        "NaN literal": f'{{"model_id": "{model_id}", "scenes": [{{"ego_history": '
        f"[[NaN, 0], {json.dumps(_ego()[1:])[1:]}}}]}}",
        "a boolean coordinate": json.dumps(
            {"model_id": model_id, "scenes": [{"ego_history": [[True, 0], *_ego()[1:]]}]}
        ),
        "seven points": json.dumps({"model_id": model_id, "scenes": [{"ego_history": _ego(7)}]}),
        "an extra field": json.dumps({"model_id": model_id, "scenes": thor_scenes[:1], "x": 1}),
        "no scenes": json.dumps({"model_id": model_id, "scenes": []}),
        "a coordinate too far": json.dumps(
            {"model_id": model_id, "scenes": [{"ego_history": [[1e9, 0], *_ego()[1:]]}]}
        ),
        "not JSON": '{"model_id": ' + scenes,
        "a JSON list": scenes,
    }


@pytest.fixture(scope="module")
def thor_scenes() -> list[dict]:
    from service.demo import scene_at, thor_table

    table = thor_table()
    return [scene_at(table, at)[0] for at in (0.1, 0.4, 0.7)]


def test_direct_and_declared_paths_answer_alike(
    service_env, tiny_models, register_model, thor_scenes
) -> None:
    env = service_env
    model_id = register_model(env, tiny_models, seed=5)
    statuses = {}
    for case, body in _bodies(model_id, thor_scenes).items():
        answers = []
        for content_type in (DIRECT, DECLARED):
            headers = {**env.auth(), "Content-Type": content_type}
            r = env.http.post("/plan", headers=headers, content=body)
            answers.append((r.status_code, r.headers["content-type"], r.json()))
        assert answers[0] == answers[1], case
        statuses[case] = answers[0][0]
    # The cases span what the route does: plans, refused scenes, unknown models, bad bodies.
    assert statuses["real scenes"] == statuses["integers, nulls and a missing neighbour point"]
    assert statuses["real scenes"] == 200
    assert statuses["an unknown model"] == 404
    assert {statuses["a scene without its current point"], statuses["NaN literal"]} == {422}


def test_a_well_formed_plan_never_reaches_the_declared_route(
    service_env, tiny_models, register_model, thor_scenes, monkeypatch
) -> None:
    env = service_env
    model_id = register_model(env, tiny_models, seed=6)
    reached = []
    declared_answer = plan_routes.answer

    async def counted(body, service):
        reached.append(body.model_id)
        return await declared_answer(body, service)

    # The declared route's endpoint looks `answer` up in its module; the direct path has
    # its own reference, so only the declared route is counted.
    monkeypatch.setattr(plan_routes, "answer", counted)
    bodies = _bodies(model_id, thor_scenes)
    for case in ("real scenes", "a scene without its current point", "an unknown model"):
        headers = {**env.auth(), "Content-Type": DIRECT}
        env.http.post("/plan", headers=headers, content=bodies[case])
    assert reached == []  # planned, refused or not found, all on the direct path
    headers = {**env.auth(), "Content-Type": DECLARED}
    assert env.http.post("/plan", headers=headers, content=bodies["real scenes"]).status_code == 200
    assert reached == [model_id]
    metrics = env.http.get("/metrics").text
    assert 'immp_http_requests_total{method="POST",route="/plan",status="200"} 2.0' in metrics
