"""`/plan` batching and caching: shared forwards change no plan, and no write goes unseen.

Concurrent requests for one model share forwards (service/plan_batcher.py); each one
still gets the plans it gets alone, and a bad scene fails only its own request. "The
same" is up to float32 rounding: BLAS picks its kernels by batch size (a single row is
multiplied by another kernel than many), so plans may differ in the last bit of float32
(~1e-7 m here); PLAN_ROUNDING_M is far below any real difference (millimetres).
Forwards run at the torch threads asked for (IMMP_PLAN_THREADS), a lone small request's
on the event loop and a shared or large one on the worker thread. Tokens and model
references are served from memory, but a token revoked or an alias
moved through this process is followed by the very next request.
"""

from __future__ import annotations

import asyncio
import hashlib
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import torch

from immp_core.export import traced_planner
from immp_core.models.registry import build
from immp_core.planning import Scene, SceneError, plan_world
from service.demo import scene_at, thor_table
from service.plan_batcher import INLINE_MAX_SCENES, PlanBatcher

PLAN_ROUNDING_M = 1e-5
CONFIGS = {
    "gametheoretic": {"hidden": 8},
    "dipp": {"hidden": 8, "heads": 2, "feedforward": 16},
    "dtpp": {"hidden": 8, "heads": 2, "feedforward": 16},
}


@pytest.fixture(scope="module")
def thor_scenes() -> list[dict]:
    """Real THÖR scenes of 0 to 6 neighbours, as `/plan` takes them."""
    table = thor_table()
    return [scene_at(table, at)[0] for at in np.linspace(0.05, 0.9, 12)]


def as_scene(scene: dict) -> Scene:
    return Scene(scene["ego_history"], [n["history"] for n in scene["neighbors"]])


def without_current_point(scene: dict) -> dict:
    return {**scene, "ego_history": [*scene["ego_history"][:7], None]}


@pytest.mark.parametrize("architecture", sorted(CONFIGS))
def test_one_forward_for_concurrent_requests_changes_no_plan(architecture, thor_scenes) -> None:
    model = build(architecture, CONFIGS[architecture])
    requests = [[as_scene(s)] for s in thor_scenes[:5]]
    requests += [
        [as_scene(without_current_point(thor_scenes[5]))],
        [as_scene(s) for s in thor_scenes[6:]],
    ]
    alone = [plan_world(model, request) for request in requests if request is not requests[5]]
    batcher = PlanBatcher()

    async def concurrently() -> list[np.ndarray | BaseException]:
        traced = traced_planner(model)
        calls = [batcher.plan("mdl_x", traced, request) for request in requests]
        return await asyncio.gather(*calls, return_exceptions=True)

    try:
        outcomes = asyncio.run(concurrently())
    finally:
        batcher.close()
    assert batcher.forwards == 1
    assert isinstance(outcomes[5], SceneError)
    assert "scenes[0].ego_history: the last (current) point is missing" in str(outcomes[5])
    planned = [outcome for index, outcome in enumerate(outcomes) if index != 5]
    for got, expected in zip(planned, alone, strict=True):
        assert isinstance(got, np.ndarray)
        np.testing.assert_allclose(got, expected, rtol=0, atol=PLAN_ROUNDING_M)


def test_batches_hold_at_most_max_batch_scenes(thor_scenes) -> None:
    model = build("gametheoretic", CONFIGS["gametheoretic"])
    traced = traced_planner(model)
    sizes: list[int] = []
    batcher = PlanBatcher(max_batch_scenes=4, on_forward=sizes.append)

    async def concurrently() -> list[np.ndarray]:
        return await asyncio.gather(
            *(batcher.plan("mdl_x", traced, [as_scene(s)]) for s in thor_scenes[:10])
        )

    try:
        outcomes = asyncio.run(concurrently())
    finally:
        batcher.close()
    assert batcher.forwards == 3 and sizes == [4, 4, 2]
    alone = np.concatenate([plan_world(model, [as_scene(s)]) for s in thor_scenes[:10]])
    np.testing.assert_allclose(np.concatenate(outcomes), alone, rtol=0, atol=PLAN_ROUNDING_M)


def test_a_lone_small_request_is_planned_on_the_loop_and_others_on_the_worker(
    thor_scenes,
) -> None:
    where: list[tuple[str, int]] = []

    def planner(ego: torch.Tensor, _neighbors: torch.Tensor) -> torch.Tensor:
        on_loop = threading.current_thread() is loop_thread
        where.append(("loop" if on_loop else "worker", len(ego)))
        return torch.zeros(len(ego), 12, 2, dtype=torch.float64)

    scene = as_scene(thor_scenes[0])
    batcher = PlanBatcher()
    loop_thread = threading.current_thread()  # asyncio.run's loop runs on this thread

    async def requests() -> None:
        await batcher.plan("mdl_x", planner, [scene])  # type: ignore[arg-type]
        await batcher.plan("mdl_x", planner, [scene] * (INLINE_MAX_SCENES + 1))  # type: ignore[arg-type]
        # Three at once share one forward, on the worker.
        await asyncio.gather(*(batcher.plan("mdl_x", planner, [scene]) for _ in range(3)))  # type: ignore[arg-type]

    try:
        asyncio.run(requests())
    finally:
        batcher.close()
    assert where == [("loop", 1), ("worker", INLINE_MAX_SCENES + 1), ("worker", 3)]


@pytest.mark.parametrize("threads", [1, 2])
def test_forwards_run_at_the_threads_asked_for(threads, thor_scenes) -> None:
    seen: list[int] = []

    def planner(ego: torch.Tensor, _neighbors: torch.Tensor) -> torch.Tensor:
        seen.append(torch.get_num_threads())
        return torch.zeros(len(ego), 12, 2, dtype=torch.float64)

    default = torch.get_num_threads()
    batcher = PlanBatcher(threads=threads)
    try:
        asyncio.run(batcher.plan("mdl_x", planner, [as_scene(thor_scenes[0])]))  # type: ignore[arg-type]
    finally:
        batcher.close()
        torch.set_num_threads(default)
    assert seen == [threads]


def test_concurrent_http_plans_equal_one_at_a_time(
    service_env, tiny_models, register_model, thor_scenes
) -> None:
    env = service_env
    model_id = register_model(env, tiny_models, seed=3)
    bodies = [{"model_id": model_id, "scenes": [scene]} for scene in thor_scenes]
    bodies[4] = {"model_id": model_id, "scenes": [without_current_point(thor_scenes[4])]}
    bodies[7] = {"model_id": model_id, "scenes": thor_scenes[7:10]}

    def post(body: dict) -> tuple[int, dict]:
        r = env.http.post("/plan", headers=env.auth(), json=body)
        return r.status_code, r.json()

    alone = [post(body) for body in bodies]
    with ThreadPoolExecutor(len(bodies)) as pool:
        together = list(pool.map(post, bodies * 3))
    assert alone[4][0] == 422 and alone[4][1]["code"] == "invalid_scene"
    for (status, got), (status_alone, expected) in zip(together, alone * 3, strict=True):
        assert status == status_alone
        if status != 200:
            assert got == expected  # the same problem, word for word
            continue
        assert got["model_id"] == expected["model_id"] == model_id
        np.testing.assert_allclose(got["plans"], expected["plans"], rtol=0, atol=PLAN_ROUNDING_M)
    assert sum(status == 200 for status, _ in alone) == len(bodies) - 1
    # /metrics counts the scenes of every forward (at most one forward per request).
    series = {
        line.split(" ")[0]: float(line.split(" ")[1])
        for line in env.http.get("/metrics").text.splitlines()
        if line.startswith("immp_plan_forward_scenes_")
    }
    scenes_sent = 4 * sum(len(body["scenes"]) for body in bodies)
    assert series["immp_plan_forward_scenes_sum"] == scenes_sent
    assert 0 < series["immp_plan_forward_scenes_count"] <= 4 * len(bodies)


def test_a_revoked_token_is_refused_by_the_next_plan(
    service_env, tiny_models, register_model, thor_scenes
) -> None:
    env = service_env
    model_id = register_model(env, tiny_models, seed=4)
    body = {"model_id": model_id, "scenes": thor_scenes[:1]}
    for _ in range(2):  # the second one is answered from memory
        assert env.http.post("/plan", headers=env.auth(), json=body).status_code == 200
    assert env.http.get(f"/models/{model_id}", headers=env.auth()).status_code == 200
    store = env.app.state.metadata_store
    token = store.find_token(hashlib.sha256(env.user_token.encode()).hexdigest())
    store.revoke_token(token.id)
    r = env.http.post("/plan", headers=env.auth(), json=body)
    assert (r.status_code, r.json()["code"]) == (401, "invalid_token")
    r = env.http.get(f"/models/{model_id}", headers=env.auth())
    assert (r.status_code, r.json()["code"]) == (401, "invalid_token")


def test_a_moved_alias_is_followed_by_the_next_plan(
    service_env, tiny_models, register_model, thor_scenes
) -> None:
    env = service_env
    first, second = (register_model(env, tiny_models, seed=seed) for seed in (5, 6))
    for model_id in (first, second):
        env.http.put(f"/models/{model_id}/name", headers=env.auth(), json={"name": "hall"})
    store = env.app.state.metadata_store
    body = {"model_id": "hall@live", "scenes": thor_scenes[:1]}
    store.set_alias("hall", "live", 1)
    for _ in range(2):  # the second one is answered from memory
        assert env.http.post("/plan", headers=env.auth(), json=body).json()["model_id"] == first
    # Moved in the store itself, as any write path of this process does.
    store.set_alias("hall", "live", 2)
    assert env.http.post("/plan", headers=env.auth(), json=body).json()["model_id"] == second
    store.delete_alias("hall", "live")
    r = env.http.post("/plan", headers=env.auth(), json=body)
    assert (r.status_code, r.json()["code"]) == (404, "alias_not_found")
