"""The bad-input suite: every case gets a 4xx problem+json with its stable code, and the
database rows and the blob directory are exactly as they were before the request."""

from __future__ import annotations

import io
import json
import math
import pickle
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import httpx
import pytest
import torch

from immp_core.checkpoints import Checkpoint, checkpoint_to_bytes
from immp_core.models.registry import build

PROBLEM = "application/problem+json"
Case = Callable[[Any, Any, Callable[..., dict[str, Any]]], httpx.Response]


@pytest.fixture(scope="module")
def env(module_service_env, tiny_models, upload_parts):
    """A registry holding theta_0 and one member that starts from it."""
    http, auth = module_service_env.http, module_service_env.auth()
    ids = []
    for ckpt in (tiny_models.theta0, tiny_models.member("eth")):
        r = http.post("/checkpoints", headers=auth, **upload_parts(ckpt))
        assert r.status_code == 201, r.text
        ids.append(r.json()["id"])
    module_service_env.theta0_id, module_service_env.member_id = ids
    return module_service_env


def post_ckpt(env, parts: dict[str, Any], token: str | None = "user") -> httpx.Response:
    headers = {} if token is None else env.auth(env.user_token if token == "user" else token)
    return env.http.post("/checkpoints", headers=headers, **parts)


def post_table(
    env,
    table: bytes,
    *,
    name: str = "target",
    fps: str = "25",
    filename: str = "t.csv",
    token: str | None = "user",
) -> httpx.Response:
    headers = {} if token is None else env.auth(env.user_token if token == "user" else token)
    return env.http.post(
        "/datasets",
        headers=headers,
        files={"file": (filename, table)},
        data={"name": name, "fps": fps},
    )


def with_tensor(ckpt: Checkpoint, name: str, value: torch.Tensor) -> Checkpoint:
    return replace(ckpt, state={**ckpt.state, name: value})


def first_float(ckpt: Checkpoint) -> str:
    return next(k for k, v in ckpt.state.items() if v.is_floating_point() and v.numel() > 1)


def nan_member(m) -> Checkpoint:
    ckpt = m.member("eth", seed=11)
    name = first_float(ckpt)
    broken = ckpt.state[name].clone()
    broken.view(-1)[0] = math.nan
    return with_tensor(ckpt, name, broken)


def wrong_shapes(m) -> Checkpoint:
    torch.manual_seed(1)
    bigger = build("gametheoretic", {"hidden": 16}).state_dict()
    return replace(m.member("eth", seed=12), state=dict(bigger))


def torch_save_bytes(m) -> bytes:
    buffer = io.BytesIO()
    torch.save(m.theta0.state, buffer)
    return buffer.getvalue()


def corrupt_header(m) -> bytes:
    data = bytearray(checkpoint_to_bytes(m.member("eth", seed=13)))
    data[9:17] = b"\xff" * 8  # inside the JSON header
    return bytes(data)


def table_lines(lines: list[str]) -> bytes:
    return ("\n".join(lines) + "\n").encode()


def eth(t, n: int = 1500) -> list[str]:
    return t(n).decode().splitlines()


CASES: dict[str, tuple[Case, int, str]] = {
    # --- checkpoint files
    "truncated safetensors": (
        lambda e, m, u: post_ckpt(
            e, u(m.member("eth", seed=1), data=checkpoint_to_bytes(m.member("eth", seed=1))[:-64])
        ),
        422,
        "invalid_checkpoint",
    ),
    "corrupt header": (
        lambda e, m, u: post_ckpt(e, u(m.member("eth", seed=13), data=corrupt_header(m))),
        422,
        "invalid_checkpoint",
    ),
    "random bytes": (
        lambda e, m, u: post_ckpt(e, u(m.member("eth"), data=bytes(range(256)) * 8)),
        422,
        "invalid_checkpoint",
    ),
    "empty file": (
        lambda e, m, u: post_ckpt(e, u(m.member("eth"), data=b"")),
        422,
        "invalid_checkpoint",
    ),
    "pickle file": (
        lambda e, m, u: post_ckpt(e, u(m.member("eth"), data=pickle.dumps({"w": [1.0, 2.0]}))),
        415,
        "pickle_refused",
    ),
    "torch.save zip": (
        lambda e, m, u: post_ckpt(e, u(m.member("eth"), data=torch_save_bytes(m))),
        415,
        "pickle_refused",
    ),
    "wrong shapes": (lambda e, m, u: post_ckpt(e, u(wrong_shapes(m))), 422, "invalid_checkpoint"),
    "NaN tensor": (lambda e, m, u: post_ckpt(e, u(nan_member(m))), 422, "invalid_checkpoint"),
    "missing tensor": (
        lambda e, m, u: post_ckpt(
            e,
            u(
                replace(
                    m.member("eth", seed=14),
                    state={
                        k: v for i, (k, v) in enumerate(m.member("eth", seed=14).state.items()) if i
                    },
                )
            ),
        ),
        422,
        "invalid_checkpoint",
    ),
    "float64 tensor": (
        lambda e, m, u: post_ckpt(
            e,
            u(
                with_tensor(
                    m.member("eth", seed=15),
                    first_float(m.theta0),
                    m.member("eth", seed=15).state[first_float(m.theta0)].double(),
                )
            ),
        ),
        422,
        "invalid_checkpoint",
    ),
    "unknown architecture in metadata": (
        lambda e, m, u: post_ckpt(e, u(m.member("eth", seed=16), architecture="transformer9000")),
        422,
        "unknown_architecture",
    ),
    "unknown architecture in header": (
        lambda e, m, u: post_ckpt(
            e,
            u(
                replace(m.member("eth", seed=17), architecture="transformer9000"),
                architecture="gametheoretic",
            ),
        ),
        422,
        "invalid_checkpoint",
    ),
    "component not a stage": (
        lambda e, m, u: post_ckpt(
            e,
            u(
                replace(
                    m.member("eth", seed=18),
                    meta=replace(m.member("eth", seed=18).meta, component="decoder"),
                ),
                component="decoder",
            ),
        ),
        422,
        "invalid_checkpoint",
    ),
    "theta_0 not registered": (
        lambda e, m, u: post_ckpt(
            e,
            u(
                replace(
                    m.member("eth", seed=19),
                    meta=replace(m.member("eth", seed=19).meta, theta0_sha256="ab" * 32),
                )
            ),
        ),
        422,
        "unknown_theta0",
    ),
    "mixed theta_0 (metadata vs header)": (
        lambda e, m, u: post_ckpt(e, u(m.member("eth", seed=20), theta0_sha256="cd" * 32)),
        422,
        "metadata_mismatch",
    ),
    "init that is not its own theta_0": (
        lambda e, m, u: post_ckpt(
            e,
            u(
                replace(
                    m.member("eth", seed=21), meta=replace(m.theta0.meta, theta0_sha256="ef" * 32)
                )
            ),
        ),
        422,
        "invalid_checkpoint",
    ),
    "file over the upload limit": (
        lambda e, m, u: post_ckpt(
            e, u(m.member("eth"), data=b"\x00" * (e.settings.max_upload_bytes + 10))
        ),
        413,
        "payload_too_large",
    ),
    "body far over the limit": (
        lambda e, m, u: post_ckpt(
            e, u(m.member("eth"), data=b"\x00" * (e.settings.max_upload_bytes + 3 * 1024 * 1024))
        ),
        413,
        "payload_too_large",
    ),
    # --- checkpoint metadata
    "metadata not JSON": (
        lambda e, m, u: post_ckpt(
            e, {"files": u(m.member("eth", seed=2))["files"], "data": {"metadata": "{architecture"}}
        ),
        422,
        "invalid_metadata",
    ),
    "metadata a JSON list": (
        lambda e, m, u: post_ckpt(
            e, {"files": u(m.member("eth", seed=2))["files"], "data": {"metadata": "[1, 2]"}}
        ),
        422,
        "invalid_metadata",
    ),
    "metadata missing epoch": (
        lambda e, m, u: post_ckpt(
            e,
            {
                "files": u(m.member("eth", seed=2))["files"],
                "data": {
                    "metadata": json.dumps(
                        {
                            k: v
                            for k, v in json.loads(
                                u(m.member("eth", seed=2))["data"]["metadata"]
                            ).items()
                            if k != "epoch"
                        }
                    )
                },
            },
        ),
        422,
        "invalid_metadata",
    ),
    "metadata epoch as string": (
        lambda e, m, u: post_ckpt(e, u(m.member("eth", seed=2), epoch="5")),
        422,
        "invalid_metadata",
    ),
    "metadata NaN metric": (
        lambda e, m, u: post_ckpt(
            e,
            {
                "files": u(m.member("eth", seed=2))["files"],
                "data": {
                    "metadata": u(m.member("eth", seed=2))["data"]["metadata"].replace(
                        '"ade": 0.5', '"ade": NaN'
                    )
                },
            },
        ),
        422,
        "invalid_metadata",
    ),
    "metadata unknown selection": (
        lambda e, m, u: post_ckpt(e, u(m.member("eth", seed=2), selection="best_vibes")),
        422,
        "invalid_metadata",
    ),
    "metadata extra field": (
        lambda e, m, u: post_ckpt(e, u(m.member("eth", seed=2), owner="me")),
        422,
        "invalid_metadata",
    ),
    "metadata domain disagrees": (
        lambda e, m, u: post_ckpt(e, u(m.member("eth", seed=2), domain="hotel")),
        422,
        "metadata_mismatch",
    ),
    "metadata metrics disagree": (
        lambda e, m, u: post_ckpt(e, u(m.member("eth", seed=2), metrics={"ade": 0.1})),
        422,
        "metadata_mismatch",
    ),
    "metadata field absent": (
        lambda e, m, u: post_ckpt(e, {"files": u(m.member("eth", seed=2))["files"]}),
        422,
        "validation_error",
    ),
    "file field absent": (
        lambda e, m, u: post_ckpt(e, {"data": u(m.member("eth", seed=2))["data"]}),
        422,
        "validation_error",
    ),
    "path-like upload file name": (
        lambda e, m, u: post_ckpt(
            e, u(m.member("eth", seed=2), filename="../../blobs/x.safetensors")
        ),
        422,
        "invalid_filename",
    ),
    # --- lookups, tokens, admin queries
    "unknown checkpoint id": (
        lambda e, m, u: e.http.get("/checkpoints/ck_nope", headers=e.auth()),
        404,
        "checkpoint_not_found",
    ),
    "unknown checkpoint file": (
        lambda e, m, u: e.http.get("/checkpoints/ck_nope/file", headers=e.auth()),
        404,
        "checkpoint_not_found",
    ),
    "unknown dataset id": (
        lambda e, m, u: e.http.get("/datasets/ds_nope", headers=e.auth()),
        404,
        "dataset_not_found",
    ),
    "delete unknown checkpoint": (
        lambda e, m, u: e.http.delete("/admin/checkpoints/ck_nope", headers=e.admin),
        404,
        "checkpoint_not_found",
    ),
    "path-like checkpoint id": (
        lambda e, m, u: e.http.get("/checkpoints/..%2F..%2Fimmp.db", headers=e.auth()),
        404,
        "route_not_found",
    ),
    "dotted checkpoint id": (
        lambda e, m, u: e.http.get("/checkpoints/..immp.db/file", headers=e.auth()),
        404,
        "checkpoint_not_found",
    ),
    "delete a referenced theta_0": (
        lambda e, m, u: e.http.delete(
            f"/admin/checkpoints/{e.theta0_id}",
            headers=e.admin,
        ),
        409,
        "checkpoint_in_use",
    ),
    "upload without a token": (
        lambda e, m, u: post_ckpt(e, u(m.member("eth", seed=3)), token=None),
        401,
        "missing_token",
    ),
    "upload with a wrong token": (
        lambda e, m, u: post_ckpt(e, u(m.member("eth", seed=3)), token="immp_forged"),
        401,
        "invalid_token",
    ),
    "user token deletes": (
        lambda e, m, u: e.http.delete(f"/admin/checkpoints/{e.member_id}", headers=e.auth()),
        403,
        "forbidden",
    ),
    "pool cursor forged": (
        lambda e, m, u: e.http.get(
            "/admin/pool", headers=e.admin, params={"cursor": "bm90LWEtY3Vyc29y"}
        ),
        400,
        "invalid_cursor",
    ),
    "pool sort unknown": (
        lambda e, m, u: e.http.get(
            "/admin/pool", headers=e.admin, params={"sort": "sha256; DROP TABLE"}
        ),
        422,
        "invalid_sort",
    ),
    "pool limit 0": (
        lambda e, m, u: e.http.get("/admin/pool", headers=e.admin, params={"limit": 0}),
        422,
        "validation_error",
    ),
    "pool selection unknown": (
        lambda e, m, u: e.http.get(
            "/admin/pool", headers=e.admin, params={"selection": "best_vibes"}
        ),
        422,
        "validation_error",
    ),
    "wrong method": (
        lambda e, m, u: e.http.put("/checkpoints", headers=e.auth()),
        405,
        "method_not_allowed",
    ),
}


def swap_x(line: str, value: str) -> str:
    frame, agent, _x, y = line.split(",")
    return ",".join([frame, agent, value, y])


def in_millimetres(line: str) -> str:
    frame, agent, x, y = line.split(",")
    return ",".join([frame, agent, f"{float(x) * 1000:.1f}", f"{float(y) * 1000:.1f}"])


def with_roles(lines: list[str], bad_row: int) -> bytes:
    return table_lines(
        ["frame,agent_id,x,y,role"]
        + [f"{line},{'pilot' if i == bad_row else 'human'}" for i, line in enumerate(lines[1:])]
    )


TableCase = Callable[[Any, Callable[..., bytes]], httpx.Response]
TABLE_CASES: dict[str, tuple[TableCase, int, str]] = {
    "CSV missing column": (
        lambda e, t: post_table(
            e, table_lines(["frame,agent_id,x"] + [line.rsplit(",", 1)[0] for line in eth(t)[1:]])
        ),
        422,
        "data_format",
    ),
    "CSV NaN coordinate": (
        lambda e, t: post_table(
            e, table_lines([*eth(t)[:40], swap_x(eth(t)[40], "nan"), *eth(t)[41:]])
        ),
        422,
        "data_format",
    ),
    "CSV duplicate frame and agent": (
        lambda e, t: post_table(e, table_lines([*eth(t), eth(t)[25]])),
        422,
        "data_format",
    ),
    "CSV unknown role": (lambda e, t: post_table(e, with_roles(eth(t), 30)), 422, "data_format"),
    "CSV too few rows": (lambda e, t: post_table(e, table_lines(eth(t)[:4])), 422, "data_format"),
    "CSV not UTF-8": (
        lambda e, t: post_table(e, t(1500).replace(b"frame", b"fr\xffme", 1)),
        422,
        "data_format",
    ),
    "CSV without a header": (
        lambda e, t: post_table(e, table_lines(eth(t)[1:])),
        422,
        "data_format",
    ),
    "CSV with an empty val split": (lambda e, t: post_table(e, t(400)), 422, "empty_split"),
    "CSV in millimetres": (
        lambda e, t: post_table(e, table_lines([eth(t)[0], *map(in_millimetres, eth(t)[1:])])),
        422,
        "implausible_speed",
    ),
    "fps far too high for the clock": (
        lambda e, t: post_table(e, t(1500), fps="625"),
        422,
        "implausible_speed",
    ),
    "fps 0": (lambda e, t: post_table(e, t(1500), fps="0"), 422, "invalid_fps"),
    "fps negative": (lambda e, t: post_table(e, t(1500), fps="-25"), 422, "invalid_fps"),
    "fps NaN": (lambda e, t: post_table(e, t(1500), fps="nan"), 422, "invalid_fps"),
    "fps infinite": (lambda e, t: post_table(e, t(1500), fps="inf"), 422, "invalid_fps"),
    "fps not a number": (lambda e, t: post_table(e, t(1500), fps="fast"), 422, "validation_error"),
    "path-like dataset name": (
        lambda e, t: post_table(e, t(1500), name="../../blobs"),
        422,
        "invalid_name",
    ),
    "dataset name with a slash": (
        lambda e, t: post_table(e, t(1500), name="hotel/target"),
        422,
        "invalid_name",
    ),
    "path-like CSV file name": (
        lambda e, t: post_table(e, t(1500), filename="../../../etc/passwd"),
        422,
        "invalid_filename",
    ),
    "CSV over the upload limit": (
        lambda e, t: post_table(
            e, t(1500) + b"0,1,0.0,0.0\n" * (e.settings.max_upload_bytes // 12)
        ),
        413,
        "payload_too_large",
    ),
    "dataset upload without a token": (
        lambda e, t: post_table(e, t(1500), token=None),
        401,
        "missing_token",
    ),
}


def check_problem(env, response: httpx.Response, status: int, code: str, before: Any) -> None:
    assert response.status_code == status, response.text
    assert response.headers["content-type"] == PROBLEM
    body = response.json()
    assert body["code"] == code, body
    assert body["status"] == status and body["type"].endswith(code)
    assert body["title"] and body["detail"]
    assert "Traceback" not in response.text
    assert env.snapshot() == before


@pytest.mark.parametrize("name", list(TABLE_CASES))
def test_bad_table_is_a_problem_and_changes_nothing(name, env, eth_table) -> None:
    make, status, code = TABLE_CASES[name]
    before = env.snapshot()
    check_problem(env, make(env, eth_table), status, code, before)


@pytest.mark.parametrize("name", list(CASES))
def test_bad_input_is_a_problem_and_changes_nothing(name, env, tiny_models, upload_parts) -> None:
    make, status, code = CASES[name]
    before = env.snapshot()
    check_problem(env, make(env, tiny_models, upload_parts), status, code, before)


def test_the_suite_is_at_least_25_cases() -> None:
    assert len(CASES) + len(TABLE_CASES) >= 25
