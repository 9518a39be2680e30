"""End to end against a real uvicorn server and a real SQLite file, with a really trained pool.

A tiny GameTheoretic planner is pre-merged (Alg. 1) for one epoch on a few hundred real
samples of two ETH-UCY scenes; the pool goes in over the API, a THÖR run is uploaded as
the target, a merge job runs to its model, `/plan` answers, the listings show all; all of it
through `ZooClient`, as a user's script would.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from conftest import BACKENDS, pretrain_tiny_pool

from service.client import ZooClient
from service.demo import THOR_FPS, scene_at, thor_table

# Every test here runs on SQLite and on PostgreSQL.
pytestmark = pytest.mark.parametrize("backend", BACKENDS, indirect=True)

SOURCES = ("hotel", "zara1")
TINY = {"hidden": 8}


@pytest.fixture(scope="module")
def trained_pool(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return pretrain_tiny_pool(tmp_path_factory.mktemp("pool"), "gametheoretic", SOURCES, TINY)


def test_pool_upload_merge_plan_and_listing(service_env, trained_pool) -> None:
    env = service_env
    zoo = ZooClient(env.url, env.user_token, progress=False)
    pushed = zoo.push_pool(trained_pool)
    pool_ids = {row["id"] for row in pushed}
    # theta_0 and two files per domain: after one epoch the planner's 4 best-of and 1
    # interval roles hold the same tensors, stored once (the other roles are aliases in
    # the manifest), and so do the forecaster's best-ADE and interval roles.
    assert len(pool_ids) == 1 + 2 * len(SOURCES)
    assert {row["id"] for row in zoo.push_pool(trained_pool)} == pool_ids  # known: no copies

    table = thor_table()
    dataset = zoo.upload_dataset(table, name="thor1", fps=THOR_FPS)
    assert min(dataset["splits"].values()) > 100

    accepted = zoo.submit_job(
        architecture="gametheoretic",
        target_dataset_id=dataset["id"],
        pool_filter={"domains": list(SOURCES), "selections": ["best_ade", "epoch"]},
        epochs=2,
        finetune_epochs=0,
        seed=0,
    )
    job = zoo.watch_job(accepted["id"], poll_s=0.2)
    assert job["status"] == "succeeded", (job["error"], job["log_tail"])
    assert len(job["request"]["checkpoint_ids"]) == 2 * len(SOURCES)  # both components
    assert zoo.jobs(sort="-created_at")[0]["id"] == job["id"]

    model = zoo.model(job["model_id"])
    assert set(model["weights"]) == set(job["request"]["checkpoint_ids"])
    test_metrics = model["metrics"]["target_test"]
    for name in ("merged", "constant_velocity", "best_member"):
        assert math.isfinite(test_metrics[name]["ade"]), name
    forecasters = {row["id"] for row in pushed if row["component"] == "forecaster"}
    assert len(forecasters) == len(SOURCES)
    for checkpoint_id, groups in model["weights"].items():
        stage_of_groups = {group.partition("/")[1] == "/" for group in groups}
        assert stage_of_groups == {checkpoint_id in forecasters}

    scenes = [scene_at(table, fraction)[0] for fraction in (0.82, 0.9, 0.95)]
    plans = zoo.plan(model["id"], scenes)["plans"]
    assert len(plans) == len(scenes)
    for plan, scene in zip(plans, scenes, strict=True):
        assert len(plan) == 12 and all(len(p) == 2 and all(map(math.isfinite, p)) for p in plan)
        assert math.dist(plan[0], scene["ego_history"][-1]) < 2.0

    listed_ids = {item["id"] for item in zoo.checkpoints()}
    assert pool_ids <= listed_ids
    assert model["checkpoint_id"] in listed_ids
    assert len(listed_ids) == len(pool_ids) + 1
    admin = env.http.get("/admin/pool", headers=env.admin, params={"limit": 200}).json()
    assert {item["id"] for item in admin["items"]} == listed_ids
