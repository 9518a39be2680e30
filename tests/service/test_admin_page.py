"""`GET /admin/ui`: pool, jobs and a merge-weight heatmap as escaped, script-free HTML."""

from __future__ import annotations

import pytest

from service.stores.records import JobStatus, NewModel

HOSTILE_GROUP = "<script>alert(1)</script>"


@pytest.fixture(scope="module")
def zoo(module_service_env, tiny_models, upload_parts) -> dict[str, str]:
    """Two registered checkpoints, and a finished job whose model has a hostile group name."""
    env = module_service_env
    ids = {}
    for name, ckpt in (("theta0", tiny_models.theta0), ("member", tiny_models.member("eth"))):
        r = env.http.post("/checkpoints", headers=env.auth(), **upload_parts(ckpt))
        assert r.status_code == 201, r.text
        ids[name] = r.json()["id"]
    store = env.app.state.metadata_store
    job = store.add_job({"method": "immp"})
    weights = {ids["theta0"]: {"planner": 0.2, HOSTILE_GROUP: 0.9}, ids["member"]: {"planner": 0.6}}
    model = store.add_model(
        NewModel(
            checkpoint_id=ids["member"], job_id=job.id, lineage={}, weights=weights, metrics={}
        )
    )
    store.update_job(job.id, status=JobStatus.SUCCEEDED, progress=1.0, model_id=model.id)
    return {**ids, "job": job.id, "model": model.id}


def page(env, bearer: str | None, **params: str):
    headers = {} if bearer is None else env.auth(bearer)
    return env.http.get("/admin/ui", headers=headers, params=params)


def test_page_lists_the_pool_and_the_jobs(module_service_env, zoo) -> None:
    r = page(module_service_env, module_service_env.admin_token)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith("text/html")
    for key in ("theta0", "member", "job", "model"):
        assert zoo[key] in r.text
    assert "0.500" in r.text  # the member's val ADE from its metrics
    assert "<script" not in r.text.lower() and "<svg" not in r.text


@pytest.mark.parametrize("which", ["model", "job"])
def test_heatmap_of_a_model_is_escaped_svg(module_service_env, zoo, which) -> None:
    r = page(module_service_env, module_service_env.admin_token, model=zoo[which])
    assert r.status_code == 200, r.text
    assert "<script" not in r.text.lower()
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in r.text
    svg = r.text[r.text.index("<svg") : r.text.index("</svg>")]
    # Three weights given (the member has no entry for the hostile group): three cells.
    assert svg.count("<rect") == 3
    assert "0.900" in svg and "0.200" in svg and "0.600" in svg


def test_unknown_model_is_a_404_problem(module_service_env, zoo) -> None:
    r = page(module_service_env, module_service_env.admin_token, model="mdl_nope")
    assert r.status_code == 404
    assert r.json()["code"] == "model_not_found"


def test_page_needs_an_admin_token(module_service_env, zoo) -> None:
    assert page(module_service_env, None).status_code == 401
    assert page(module_service_env, module_service_env.user_token).status_code == 403
    # A token in the query string is not accepted: it would land in access logs.
    token = module_service_env.admin_token
    assert page(module_service_env, None, token=token).status_code == 401
