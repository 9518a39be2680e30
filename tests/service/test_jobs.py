"""Merge jobs over HTTP: checks before queuing, a job to its model, cancel, /models, /plan."""

from __future__ import annotations

import math
import time

import pytest
from conftest import BACKENDS

from immp_core.checkpoints import Checkpoint
from service.demo import THOR_FPS, scene_at, thor_table

# Every test here runs on SQLite and on PostgreSQL.
pytestmark = pytest.mark.parametrize("backend", BACKENDS, indirect=True)

GROUPS = {"ego", "surr", "inter", "else"}


def wait_for(env, job_id: str, done, timeout: float = 600) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = env.http.get(f"/merge-jobs/{job_id}", headers=env.auth()).json()
        if done(job):
            return job
        time.sleep(0.2)
    raise AssertionError(f"job never reached the state: {job}")


def finished(job: dict) -> bool:
    return job["status"] in ("succeeded", "failed", "cancelled")


def upload_thor_dataset(env) -> str:
    r = env.http.post(
        "/datasets",
        headers=env.auth(),
        files={"file": ("thor1.csv", thor_table())},
        data={"name": "thor1", "fps": str(THOR_FPS)},
    )
    assert r.status_code == 201, r.text
    return r.json()["id"]


@pytest.fixture(scope="module")
def pool(module_service_env, tiny_models, upload_parts) -> dict[str, str]:
    env = module_service_env
    ids = {}
    for name, ckpt in (
        ("init", tiny_models.theta0),
        ("eth", tiny_models.member("eth", "best_ade")),
        ("hotel", tiny_models.member("hotel", "best_fde")),
        ("zara1", tiny_models.member("zara1", "epoch", 5)),
    ):
        r = env.http.post("/checkpoints", headers=env.auth(), **upload_parts(ckpt))
        assert r.status_code == 201, r.text
        ids[name] = r.json()["id"]
    ids["dataset"] = upload_thor_dataset(env)
    return ids


def job_body(pool: dict[str, str], **changes) -> dict:
    return {
        "architecture": "gametheoretic",
        "target_dataset_id": pool["dataset"],
        "checkpoint_ids": [pool["eth"], pool["hotel"], pool["zara1"]],
        "epochs": 1,
        **changes,
    }


@pytest.mark.parametrize(
    ("changes", "status", "code"),
    [
        ({"target_dataset_id": "ds_nope"}, 404, "dataset_not_found"),
        ({"checkpoint_ids": ["ck_nope"]}, 404, "checkpoint_not_found"),
        ({"method": "frankenmerge"}, 422, "unknown_name"),
        ({"granularity": "neuron"}, 422, "invalid_parameter"),
        ({"method": "average", "epochs": 3}, 422, "invalid_parameter"),
        ({"architecture": "dipp"}, 422, "incompatible_checkpoints"),
        ({"checkpoint_ids": None, "pool_filter": {"domains": ["nowhere"]}}, 422, "empty_pool"),
        ({"pool_filter": {"domains": ["eth"]}}, 422, "validation_error"),
        ({"checkpoint_ids": None}, 422, "validation_error"),
        ({"epochs": -1}, 422, "validation_error"),
        ({"seed": 1.5}, 422, "validation_error"),
        ({"colour": "blue"}, 422, "validation_error"),
    ],
)
def test_bad_requests_are_refused_before_queuing(
    module_service_env, pool, changes, status, code
) -> None:
    env = module_service_env
    before = env.snapshot()["rows"]["merge_jobs"]
    r = env.http.post("/merge-jobs", headers=env.auth(), json=job_body(pool, **changes))
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == "application/problem+json"
    assert r.json()["code"] == code
    assert env.snapshot()["rows"]["merge_jobs"] == before


def test_theta0_and_duplicates_are_not_members(module_service_env, pool) -> None:
    env = module_service_env
    for ids in ([pool["init"], pool["eth"]], [pool["eth"], pool["eth"]]):
        r = env.http.post(
            "/merge-jobs", headers=env.auth(), json=job_body(pool, checkpoint_ids=ids)
        )
        assert r.status_code == 422, r.text


def test_mixed_theta0_is_refused(module_service_env, pool, upload_parts) -> None:
    import torch

    from immp_core.checkpoints import SHARED_DOMAIN, CheckpointMeta, state_sha256
    from immp_core.models.registry import build

    env = module_service_env
    torch.manual_seed(1)
    model = build("gametheoretic", {"hidden": 8})
    state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    theta0 = Checkpoint(
        "gametheoretic",
        model.config_dict(),
        CheckpointMeta("planner", SHARED_DOMAIN, "init", None, {}, state_sha256(state)),
        state,
    )
    other = Checkpoint(
        "gametheoretic",
        model.config_dict(),
        CheckpointMeta("planner", "univ", "best_ade", 3, {"ade": 1.0}, state_sha256(state)),
        {k: v + 0.01 for k, v in state.items()},
    )
    for ckpt in (theta0, other):
        r = env.http.post("/checkpoints", headers=env.auth(), **upload_parts(ckpt))
        assert r.status_code == 201, r.text
    other_id = r.json()["id"]
    r = env.http.post(
        "/merge-jobs",
        headers=env.auth(),
        json=job_body(pool, checkpoint_ids=[pool["eth"], other_id]),
    )
    assert (r.status_code, r.json()["code"]) == (422, "incompatible_checkpoints")
    assert "theta_0" in r.json()["detail"]
    # A filter over both pools is refused the same way; one narrowed to a pool is fine.
    r = env.http.post(
        "/merge-jobs",
        headers=env.auth(),
        json=job_body(pool, checkpoint_ids=None, pool_filter={"selections": ["best_ade"]}),
    )
    assert (r.status_code, r.json()["code"]) == (422, "incompatible_checkpoints")


def test_job_runs_to_a_model_that_plans(module_service_env, pool) -> None:
    env = module_service_env
    r = env.http.post(
        "/merge-jobs",
        headers=env.auth(),
        json=job_body(
            pool,
            checkpoint_ids=None,
            pool_filter={"domains": ["eth", "hotel", "zara1"]},
            finetune_epochs=1,
        ),
    )
    assert r.status_code == 202, r.text
    accepted = r.json()
    assert accepted["status"] == "queued"
    assert r.headers["location"] == f"/merge-jobs/{accepted['id']}"
    job = wait_for(env, accepted["id"], finished)
    assert job["status"] == "succeeded", (job["error"], job["log_tail"])
    assert job["progress"] == 1.0 and job["attempts"] == 1 and job["error"] is None
    assert math.isfinite(job["current_loss"])
    assert any("registered model" in line for line in job["log_tail"])
    assert sorted(job["request"]["checkpoint_ids"]) == sorted(
        [pool["eth"], pool["hotel"], pool["zara1"]]
    )
    assert job["request"]["theta0_checkpoint_id"] == pool["init"]

    model = env.http.get(f"/models/{job['model_id']}", headers=env.auth()).json()
    member_ids = job["request"]["checkpoint_ids"]
    assert model["lineage"]["checkpoint_ids"] == member_ids
    assert model["lineage"]["target_dataset_id"] == pool["dataset"]
    assert set(model["weights"]) == set(member_ids)
    assert all(set(groups) == GROUPS for groups in model["weights"].values())
    test_metrics = model["metrics"]
    assert test_metrics == job["metrics"]["target_test"]
    assert set(test_metrics["members"]) == set(member_ids)
    best = test_metrics["best_single"]
    assert best["metrics"]["ade"] == min(m["ade"] for m in test_metrics["members"].values())
    assert {"ade", "fde", "mr", "cr"} <= set(test_metrics["merged"])

    # The merged weights are a checkpoint of selection "merged" in the same registry.
    merged = env.http.get(f"/checkpoints/{model['checkpoint_id']}", headers=env.auth()).json()
    assert (merged["selection"], merged["domain"]) == ("merged", "thor1")
    listed = env.http.get("/admin/pool", headers=env.admin, params={"selection": "merged"})
    assert [item["id"] for item in listed.json()["items"]] == [model["checkpoint_id"]]

    scene, future = scene_at(thor_table(), 0.85)
    cache = env.app.state.model_cache
    loads = cache.loads
    for _ in range(2):
        r = env.http.post(
            "/plan",
            headers=env.auth(),
            json={"model_id": model["id"], "scenes": [scene, scene]},
        )
        assert r.status_code == 200, r.text
    assert cache.loads == loads + 1  # built once, then served from the cache
    plans = r.json()["plans"]
    assert len(plans) == 2 and plans[0] == plans[1]
    assert len(plans[0]) == 12 and all(math.isfinite(v) for p in plans[0] for v in p)
    # World frame out: the plan starts next to the ego, not at the origin.
    last = scene["ego_history"][-1]
    assert math.dist(plans[0][0], last) < 2.0
    assert math.dist(plans[0][-1], future[-1]) < 10.0


def test_closed_form_method_has_no_learned_weights(module_service_env, pool) -> None:
    env = module_service_env
    r = env.http.post(
        "/merge-jobs", headers=env.auth(), json=job_body(pool, method="average", epochs=None)
    )
    assert r.status_code == 202, r.text
    job = wait_for(env, r.json()["id"], finished)
    assert job["status"] == "succeeded", (job["error"], job["log_tail"])
    model = env.http.get(f"/models/{job['model_id']}", headers=env.auth()).json()
    assert model["weights"] is None and model["lineage"]["method"] == "average"


def test_cancel_stops_a_running_job(module_service_env, pool) -> None:
    env = module_service_env
    r = env.http.post("/merge-jobs", headers=env.auth(), json=job_body(pool, epochs=200))
    job_id = r.json()["id"]
    wait_for(env, job_id, lambda job: job["status"] == "running" and job["progress"] > 0)
    r = env.http.post(f"/merge-jobs/{job_id}/cancel", headers=env.auth())
    assert r.status_code == 200, r.text
    assert r.json()["status"] == "cancelled"
    job = wait_for(
        env, job_id, lambda job: "stopped: cancelled on request" in job["log_tail"][-1], 30
    )
    assert job["status"] == "cancelled" and job["model_id"] is None and job["progress"] < 0.5
    again = env.http.post(f"/merge-jobs/{job_id}/cancel", headers=env.auth())
    assert (again.status_code, again.json()["code"]) == (409, "conflict")
    listed = env.http.get("/merge-jobs", headers=env.auth(), params={"status": "cancelled"})
    assert job_id in [item["id"] for item in listed.json()["items"]]


def test_cancel_a_queued_job_and_unknown_ids(module_service_env, pool) -> None:
    env = module_service_env
    assert env.http.get("/merge-jobs/job_nope", headers=env.auth()).status_code == 404
    assert env.http.post("/merge-jobs/job_nope/cancel", headers=env.auth()).status_code == 404
    r = env.http.get("/models/mdl_nope", headers=env.auth())
    assert (r.status_code, r.json()["code"]) == (404, "model_not_found")
    r = env.http.post("/merge-jobs", json=job_body(pool))
    assert r.status_code == 401


def test_mixed_configs_are_refused_at_upload_and_submit(
    service_env, tiny_models, upload_parts
) -> None:
    """Same theta_0 tensors, two configs (the imitation loss changes no tensor)."""
    env = service_env
    theta0, member = tiny_models.theta0, tiny_models.member("eth", "best_ade")
    mse_config = {**theta0.config, "imitation_loss": "mse"}
    mse_theta0 = Checkpoint(theta0.architecture, mse_config, theta0.meta, theta0.state)
    hotel = tiny_models.member("hotel", "best_ade")
    mse_member = Checkpoint(hotel.architecture, mse_config, hotel.meta, hotel.state)
    ids = {}
    for name, ckpt in (("init", theta0), ("eth", member)):
        r = env.http.post("/checkpoints", headers=env.auth(), **upload_parts(ckpt))
        assert r.status_code == 201, r.text
        ids[name] = r.json()["id"]
    assert r.json()["config"] == theta0.config

    # Without its own theta_0 the MSE member is refused, and nothing is written.
    before = env.snapshot()
    r = env.http.post("/checkpoints", headers=env.auth(), **upload_parts(mse_member))
    assert (r.status_code, r.json()["code"]) == (422, "theta0_mismatch"), r.text
    assert env.snapshot() == before

    for name, ckpt in (("mse_init", mse_theta0), ("mse", mse_member)):
        r = env.http.post("/checkpoints", headers=env.auth(), **upload_parts(ckpt))
        assert r.status_code == 201, r.text
        ids[name] = r.json()["id"]
    body = {"architecture": theta0.architecture, "target_dataset_id": upload_thor_dataset(env)}

    before = env.snapshot()["rows"]["merge_jobs"]
    r = env.http.post(
        "/merge-jobs", headers=env.auth(), json={**body, "checkpoint_ids": [ids["eth"], ids["mse"]]}
    )
    assert (r.status_code, r.json()["code"]) == (422, "incompatible_checkpoints"), r.text
    assert "config" in r.json()["detail"]
    assert env.snapshot()["rows"]["merge_jobs"] == before

    # One config alone is fine, and the job starts from the theta_0 of that config.
    r = env.http.post(
        "/merge-jobs",
        headers=env.auth(),
        json={**body, "checkpoint_ids": [ids["mse"]], "method": "average"},
    )
    assert r.status_code == 202, r.text
    job = env.app.state.metadata_store.get_job(r.json()["id"])
    assert job.request["theta0_checkpoint_id"] == ids["mse_init"]
    assert wait_for(env, job.id, finished)["status"] == "succeeded"
