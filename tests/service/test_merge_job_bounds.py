"""Every merge-job parameter has an upper bound: past it, 422 naming the field, no job.

The review queued 100 jobs at `epochs=500, finetune_epochs=500`; epochs were bounded
since, but batch sizes, learning rates, patience, seeds and the lambda grids were not.
"""

from __future__ import annotations

from typing import Any

import pytest

from immp_core.merge import merge_method, merge_methods
from immp_core.merge.registry import MethodParameter

DECLARED = [(m, p) for m in merge_methods() for p in merge_method(m).declared()]
NUMERIC = [(m, p) for m, p in DECLARED if p.kind not in ("str", "bool")]


def past_maximum(parameter: MethodParameter) -> list[Any]:
    """Values just past what `parameter` accepts: one too large, or one too many."""
    assert parameter.maximum is not None
    if parameter.kind == "floats":
        assert parameter.max_items is not None
        return [[parameter.maximum * 2], [0.5] * (parameter.max_items + 1)]
    if parameter.kind == "int":
        return [int(parameter.maximum) + 1]
    return [parameter.maximum * 2]


@pytest.fixture(scope="module")
def target(module_service_env, tiny_models, upload_parts, eth_dataset) -> dict[str, Any]:
    env = module_service_env
    ids = []
    for ckpt in (tiny_models.theta0, tiny_models.member("eth"), tiny_models.member("zara1")):
        r = env.http.post("/checkpoints", headers=env.auth(), **upload_parts(ckpt))
        assert r.status_code == 201, r.text
        ids.append(r.json()["id"])
    return {
        "architecture": tiny_models.theta0.architecture,
        "target_dataset_id": eth_dataset(env),
        "checkpoint_ids": ids[1:],
    }


def refused(env: Any, body: dict[str, Any], field: str) -> None:
    before = env.snapshot()["rows"]["merge_jobs"]
    r = env.http.post("/merge-jobs", headers=env.auth(), json=body)
    assert r.status_code == 422, r.text
    assert r.headers["content-type"] == "application/problem+json"
    assert r.json()["field"] == field, r.json()
    assert env.snapshot()["rows"]["merge_jobs"] == before


def test_every_numeric_parameter_declares_a_maximum() -> None:
    for method, parameter in NUMERIC:
        assert parameter.maximum is not None, (method, parameter.name)
        if parameter.kind == "floats":
            assert parameter.max_items is not None, (method, parameter.name)


@pytest.mark.parametrize(
    ("method", "parameter"), NUMERIC, ids=[f"{m}-{p.name}" for m, p in NUMERIC]
)
def test_a_parameter_past_its_maximum_is_refused_naming_it(
    module_service_env, target, method, parameter
) -> None:
    for value in past_maximum(parameter):
        body = {**target, "method": method, "params": {parameter.name: value}}
        refused(module_service_env, body, f"params.{parameter.name}")


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"epochs": 501}, "epochs"),
        ({"finetune_epochs": 501}, "finetune_epochs"),
        ({"seed": 2**31}, "seed"),
        ({"checkpoint_ids": [f"ck_{i}" for i in range(65)]}, "checkpoint_ids"),
    ],
)
def test_a_shorthand_past_its_maximum_is_refused_naming_it(
    module_service_env, target, changes, field
) -> None:
    refused(module_service_env, {**target, **changes}, field)


def test_the_bounds_are_in_the_published_schemas(module_service_env) -> None:
    env = module_service_env
    immp = env.http.get("/merge-methods/immp", headers=env.auth()).json()["parameters"]
    assert immp["properties"]["batch_size"]["maximum"] == 4096
    assert immp["properties"]["lr"]["anyOf"][0]["maximum"] == 1.0
    ties = env.http.get("/merge-methods/ties", headers=env.auth()).json()["parameters"]
    lambdas = ties["properties"]["lambdas"]["anyOf"][0]
    assert (lambdas["maxItems"], lambdas["items"]["maximum"]) == (64, 100.0)
    job = env.http.get("/openapi.json").json()["components"]["schemas"]["MergeJobIn"]
    assert job["properties"]["seed"]["maximum"] == 2**31 - 1
