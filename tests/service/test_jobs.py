"""Merge jobs over HTTP: checks before queuing, a job to its model, cancel, /models, /plan."""

from __future__ import annotations

import math
import time
from dataclasses import replace
from typing import Any

import pytest
from conftest import BACKENDS

from immp_core.baselines.constant_velocity import constant_velocity_plan
from immp_core.checkpoints import Checkpoint, load_checkpoint
from immp_core.data.domains import split_tracks
from immp_core.data.readers.table import read_table
from immp_core.evaluate import evaluate
from immp_core.experiment.budget import Budget
from immp_core.merge import merge_method, merge_methods
from immp_core.merge.registry import MethodParameter
from service.demo import THOR_FPS, scene_at, thor_table

# Every test here runs on SQLite and on PostgreSQL.
pytestmark = pytest.mark.parametrize("backend", BACKENDS, indirect=True)

GROUPS = {"ego", "surr", "inter", "else"}
# GameTheoretic merges its forecaster as a stage of its own, with its own weight columns.
FORECASTER_GROUPS = {"forecaster/surr", "forecaster/inter", "forecaster/else"}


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
        "finetune_epochs": 0,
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


def test_job_runs_to_a_model_that_plans(module_service_env, pool, tiny_models) -> None:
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
    # Planner checkpoints only: the forecasters they carry are the forecaster stage's pool.
    assert all(set(groups) == GROUPS | FORECASTER_GROUPS for groups in model["weights"].values())
    assert model["lineage"]["stages"][0] == {
        "stage": "forecaster",
        "members": [member["label"] for member in model["lineage"]["members"]],
        "carried": True,
    }
    # The model shows the job's evaluation (the job adds the training history).
    assert model["metrics"] == {k: v for k, v in job["metrics"].items() if k != "history"}
    assert {"ade", "fde", "mr", "cr"} <= set(model["metrics"]["target_test"]["merged"])
    check_evaluation(model["metrics"], pool, tiny_models, merged_file(env, model))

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


def test_forecaster_checkpoints_merge_as_their_own_stage(
    module_service_env, pool, tiny_models, upload_parts
) -> None:
    env = module_service_env
    trained = tiny_models.member("eth", "best_ade", None, seed=3)
    forecaster = Checkpoint(
        trained.architecture,
        trained.config,
        replace(trained.meta, component="forecaster"),
        {
            name: tensor if name.startswith("forecaster.") else tiny_models.theta0.state[name]
            for name, tensor in trained.state.items()
        },
    )
    r = env.http.post("/checkpoints", headers=env.auth(), **upload_parts(forecaster))
    assert r.status_code == 201, r.text
    forecaster_id = r.json()["id"]
    body = job_body(pool, checkpoint_ids=[forecaster_id, pool["eth"], pool["hotel"]])
    r = env.http.post("/merge-jobs", headers=env.auth(), json=body)
    assert r.status_code == 202, r.text
    job = wait_for(env, r.json()["id"], finished)
    assert job["status"] == "succeeded", (job["error"], job["log_tail"])
    model = env.http.get(f"/models/{job['model_id']}", headers=env.auth()).json()
    weights = model["weights"]
    assert set(weights[forecaster_id]) == FORECASTER_GROUPS
    assert set(weights[pool["eth"]]) == set(weights[pool["hotel"]]) == GROUPS
    merged = env.http.get(f"/checkpoints/{model['checkpoint_id']}", headers=env.auth()).json()
    assert merged["component"] == "planner"
    # The best member beside the merge is a planner someone trained, never the forecaster.
    assert model["metrics"]["best_member"]["checkpoint_id"] in (pool["eth"], pool["hotel"])


def test_closed_form_method_has_no_learned_weights(module_service_env, pool) -> None:
    env = module_service_env
    r = env.http.post(
        "/merge-jobs",
        headers=env.auth(),
        json=job_body(pool, method="average", epochs=None, finetune_epochs=None),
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


def merged_file(env, model: dict) -> Checkpoint:
    r = env.http.get(f"/checkpoints/{model['checkpoint_id']}/file", headers=env.auth())
    assert r.status_code == 200
    return load_checkpoint(r.content)


def check_evaluation(metrics: dict, pool: dict, tiny_models, merged: Checkpoint) -> None:
    """Every figure of a job's evaluation, recomputed here from the uploaded table and files."""
    splits = split_tracks([read_table(thor_table(), THOR_FPS, "thor1")])
    members = {
        pool["eth"]: tiny_models.member("eth", "best_ade"),
        pool["hotel"]: tiny_models.member("hotel", "best_fde"),
        pool["zara1"]: tiny_models.member("zara1", "epoch", 5),
    }
    val_ade = {i: evaluate(m.build_model(), splits["val"])["ade"] for i, m in members.items()}
    assert metrics["members_val_ade"] == pytest.approx(val_ade, rel=1e-5)
    best_id = min(val_ade, key=val_ade.__getitem__)
    assert metrics["best_member"]["checkpoint_id"] == best_id  # chosen on VAL
    merged_model = merged.build_model()
    for split in ("val", "test"):
        figures = metrics[f"target_{split}"]
        assert figures["samples"] == len(splits[split])
        expected = {
            "merged": evaluate(merged_model, splits[split]),
            "constant_velocity": evaluate(constant_velocity_plan, splits[split]),
            "best_member": evaluate(members[best_id].build_model(), splits[split]),
        }
        for name, values in expected.items():
            assert figures[name]["ade"] == pytest.approx(values["ade"], rel=1e-5), (split, name)
        # The job fine-tuned: the merge before it is evaluated too, and it is another model.
        assert math.isfinite(figures["merged_before_finetune"]["ade"])
        cv_ade = figures["constant_velocity"]["ade"]
        assert figures["change_vs"]["constant_velocity"] == pytest.approx(
            figures["merged"]["ade"] / cv_ade - 1
        )
        assert set(figures["change_vs"]) == {
            "merged_before_finetune",
            "constant_velocity",
            "best_member",
        }
    # The fine-tune's decision: kept, the served model is its refit on train and val (so
    # val is no longer held out for it); dropped, the served model is the merge.
    tune = metrics["finetune"]
    assert set(tune) == {
        "kept",
        "lr",
        "val_gain",
        "val_gain_standard_error",
        "val_ade",
        "refit_epochs",
        "blend",
    }
    assert tune["blend"] == 1.0
    val = metrics["target_val"]
    before = val["merged_before_finetune"]["ade"]
    assert tune["val_ade"] == pytest.approx(before - tune["val_gain"], abs=1e-5)
    assert metrics["target_test"]["in_sample"] == []
    if tune["kept"]:
        assert tune["refit_epochs"] > 0 and val["in_sample"] == ["merged"]
    else:
        assert tune["refit_epochs"] == 0 and val["in_sample"] == []
        assert val["merged"]["ade"] == pytest.approx(before, abs=1e-5)


def submitted_params(env, body: dict) -> dict[str, Any]:
    """The parameters a queued job will merge with; the job is cancelled straight away."""
    r = env.http.post("/merge-jobs", headers=env.auth(), json=body)
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    params = env.app.state.metadata_store.get_job(job_id).request["params"]
    env.http.post(f"/merge-jobs/{job_id}/cancel", headers=env.auth())
    return params


def test_defaults_are_the_tuned_budget(module_service_env, pool) -> None:
    env = module_service_env
    body = job_body(pool)
    del body["epochs"], body["finetune_epochs"]
    params = submitted_params(env, body)
    tuned = Budget().merge_params("immp", "gametheoretic")
    assert params == merge_method("immp").resolve({**tuned, "seed": 0})
    # The budget differs from the method's own defaults (it fine-tunes, among others).
    assert params["finetune_epochs"] > 0
    assert params["finetune_lr"] is None  # the fine-tune's rate is chosen on target val
    assert params != merge_method("immp").resolve({"seed": 0})
    # A closed-form method takes the budget's batch size and its own defaults.
    body = {**body, "method": "ties"}
    assert submitted_params(env, body) == merge_method("ties").resolve(
        {"batch_size": Budget().batch_size}
    )


def other_value(parameter: MethodParameter) -> Any:
    """A valid value of `parameter` that is not its default."""
    if parameter.choices:
        return next(c for c in parameter.choices if c != parameter.default)
    if parameter.kind == "floats":
        return [0.5, 0.25]
    if parameter.kind == "bool":
        return not parameter.default
    if parameter.kind == "int":
        return int(parameter.default or parameter.minimum or 0) + 1
    return float(parameter.default or 1.0) / 2


def bad_value(parameter: MethodParameter) -> Any:
    """A value `parameter` refuses."""
    if parameter.kind == "str":
        return "no-such-choice" if parameter.choices else 42
    if parameter.kind == "floats":
        return []
    if parameter.kind == "bool":
        return 1  # a number, not true or false
    return -1 if parameter.minimum is not None and parameter.minimum >= 0 else "many"


DECLARED = [(m, p) for m in merge_methods() for p in merge_method(m).declared()]


@pytest.mark.parametrize("method", merge_methods())
def test_every_declared_parameter_is_settable(module_service_env, pool, method) -> None:
    env = module_service_env
    chosen = {p.name: other_value(p) for p in merge_method(method).declared()}
    body = job_body(pool, method=method, params=chosen)
    del body["epochs"], body["finetune_epochs"]
    assert submitted_params(env, body) == merge_method(method).resolve(chosen)


@pytest.mark.parametrize(
    ("method", "parameter"), DECLARED, ids=[f"{m}-{p.name}" for m, p in DECLARED]
)
def test_a_bad_parameter_is_refused_naming_it(module_service_env, pool, method, parameter) -> None:
    env = module_service_env
    before = env.snapshot()["rows"]["merge_jobs"]
    body = job_body(pool, method=method, params={parameter.name: bad_value(parameter)})
    del body["epochs"], body["finetune_epochs"]
    r = env.http.post("/merge-jobs", headers=env.auth(), json=body)
    assert r.status_code == 422, r.text
    assert r.headers["content-type"] == "application/problem+json"
    assert (r.json()["code"], r.json()["field"]) == (
        "invalid_parameter",
        f"params.{parameter.name}",
    )
    assert env.snapshot()["rows"]["merge_jobs"] == before


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"params": {"colour": "blue"}}, "params.colour"),
        ({"method": "average", "params": {"lr": 0.1}}, "params.lr"),
        ({"epochs": 2, "params": {"epochs": 3}}, "epochs"),
        ({"params": {"finetune_epochs": 10**6}}, "params.finetune_epochs"),
        ({"method": "average", "epochs": 3}, "epochs"),
    ],
)
def test_unknown_conflicting_or_huge_parameters_are_refused(
    module_service_env, pool, changes, field
) -> None:
    env = module_service_env
    body = {**job_body(pool), "finetune_epochs": None, **changes}
    if body.get("method") == "average":
        body.pop("finetune_epochs")
    r = env.http.post("/merge-jobs", headers=env.auth(), json=body)
    assert r.status_code == 422, r.text
    assert (r.json()["code"], r.json()["field"]) == ("invalid_parameter", field)
