"""A DTPP pool through the service: upload checked against its tensors, a merge job, /plan."""

from __future__ import annotations

import math

from immp_core.checkpoints import Checkpoint, checkpoint_to_bytes
from service.demo import scene_at, thor_table

DTPP_TINY = {"hidden": 8, "heads": 2, "feedforward": 16, "layers": 1}


def test_dtpp_checkpoints_upload_merge_and_plan(
    service_env, upload_parts, make_tiny_models, merge_job_on_thor
) -> None:
    env = service_env
    models = make_tiny_models("dtpp", DTPP_TINY)
    # The upload is checked against DTPP's own tensors: DIPP's tensors under its name fail.
    theta0 = models.theta0
    dipp_state = make_tiny_models("dipp", DTPP_TINY).theta0.state
    impostor = Checkpoint("dtpp", theta0.config, theta0.meta, dipp_state)
    before = env.snapshot()
    r = env.http.post(
        "/checkpoints",
        headers=env.auth(),
        **upload_parts(theta0, data=checkpoint_to_bytes(impostor)),
    )
    assert r.status_code == 422, r.text
    assert "tree." in r.json()["detail"] or "plan_decoder" in r.json()["detail"], r.text
    assert env.snapshot() == before

    job = merge_job_on_thor(env, models)
    model = env.http.get(f"/models/{job['model_id']}", headers=env.auth()).json()
    merged = env.http.get(f"/checkpoints/{model['checkpoint_id']}", headers=env.auth()).json()
    assert (merged["architecture"], merged["selection"]) == ("dtpp", "merged")
    assert all(
        set(groups) == {"ego", "surr", "inter", "else"} for groups in model["weights"].values()
    )
    assert math.isfinite(job["metrics"]["target_test"]["merged"]["ade"])

    scene, _ = scene_at(thor_table(), 0.85)
    r = env.http.post(
        "/plan", headers=env.auth(), json={"model_id": model["id"], "scenes": [scene]}
    )
    assert r.status_code == 200, r.text
    plan = r.json()["plans"][0]
    assert len(plan) == 12 and all(math.isfinite(v) for point in plan for v in point)
    assert math.dist(plan[0], scene["ego_history"][-1]) < 2.0
