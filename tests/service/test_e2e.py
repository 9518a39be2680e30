"""End to end against a real uvicorn server and a real SQLite file, with a really trained pool.

A tiny GameTheoretic planner is pre-merged (Alg. 1) for one epoch on a few hundred real
samples of two ETH-UCY scenes; the pool goes in over the API, a THÖR run is uploaded as
the target, a merge job runs to its model, `/plan` answers, the admin listing shows all.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import BACKENDS

from immp_core.checkpoints import read_header
from immp_core.data.domains import load_split
from immp_core.pretrain import pretrain_on_samples
from service.bootstrap import checkpoint_metadata, pool_files
from service.demo import THOR_FPS, scene_at, thor_table

# Every test here runs on SQLite and on PostgreSQL.
pytestmark = pytest.mark.parametrize("backend", BACKENDS, indirect=True)

SOURCES = ("hotel", "zara1")
TINY = {"hidden": 8}


@pytest.fixture(scope="module")
def trained_pool(tmp_path_factory: pytest.TempPathFactory) -> Path:
    pool_dir = tmp_path_factory.mktemp("pool")
    for domain in SOURCES:
        train, val = load_split(domain, "train"), load_split(domain, "val")
        pretrain_on_samples(
            "gametheoretic",
            domain,
            train.subset(np.arange(min(300, len(train)))),
            val.subset(np.arange(min(100, len(val)))),
            pool_dir,
            epochs=1,
            interval=1,
            seed=0,
            config=TINY,
            progress=False,
        )
    return pool_dir


def upload_pool(env, pool_dir: Path) -> dict[str, str]:
    ids = {}
    for path in pool_files(pool_dir):
        data = path.read_bytes()
        r = env.http.post(
            "/checkpoints",
            headers=env.auth(),
            files={"file": (path.name, data)},
            data={"metadata": json.dumps(checkpoint_metadata(read_header(data)))},
        )
        assert r.status_code == 201, r.text
        ids[path.name] = r.json()["id"]
    return ids


def test_pool_upload_merge_plan_and_listing(service_env, trained_pool) -> None:
    env = service_env
    pool_ids = upload_pool(env, trained_pool)
    assert len(pool_ids) == 1 + 5 * len(SOURCES)  # theta_0; 4 best-of + 1 interval per domain

    table = thor_table()
    r = env.http.post(
        "/datasets",
        headers=env.auth(),
        files={"file": ("thor1.csv", table)},
        data={"name": "thor1", "fps": str(THOR_FPS)},
    )
    assert r.status_code == 201, r.text
    dataset = r.json()
    assert min(dataset["splits"].values()) > 100

    r = env.http.post(
        "/merge-jobs",
        headers=env.auth(),
        json={
            "architecture": "gametheoretic",
            "target_dataset_id": dataset["id"],
            "pool_filter": {"domains": list(SOURCES), "selections": ["best_ade", "epoch"]},
            "epochs": 2,
            "finetune_epochs": 0,
            "seed": 0,
        },
    )
    assert r.status_code == 202, r.text
    location = r.headers["location"]
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline:
        job = env.http.get(location, headers=env.auth()).json()
        if job["status"] not in ("queued", "running"):
            break
        time.sleep(0.2)
    assert job["status"] == "succeeded", (job["error"], job["log_tail"])
    assert len(job["request"]["checkpoint_ids"]) == 4

    model = env.http.get(f"/models/{job['model_id']}", headers=env.auth()).json()
    assert set(model["weights"]) == set(job["request"]["checkpoint_ids"])
    test_metrics = model["metrics"]["target_test"]
    for name in ("merged", "constant_velocity", "best_member"):
        assert math.isfinite(test_metrics[name]["ade"]), name

    scenes = [scene_at(table, fraction)[0] for fraction in (0.82, 0.9, 0.95)]
    r = env.http.post("/plan", headers=env.auth(), json={"model_id": model["id"], "scenes": scenes})
    assert r.status_code == 200, r.text
    plans = r.json()["plans"]
    assert len(plans) == len(scenes)
    for plan, scene in zip(plans, scenes, strict=True):
        assert len(plan) == 12 and all(len(p) == 2 and all(map(math.isfinite, p)) for p in plan)
        assert math.dist(plan[0], scene["ego_history"][-1]) < 2.0

    listed = env.http.get("/admin/pool", headers=env.admin, params={"limit": 200}).json()
    listed_ids = {item["id"] for item in listed["items"]}
    assert set(pool_ids.values()) <= listed_ids
    assert model["checkpoint_id"] in listed_ids
    assert len(listed_ids) == len(pool_ids) + 1
