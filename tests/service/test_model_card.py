"""Model cards of a really merged model: JSON and Markdown agree with the model's rows."""

from __future__ import annotations

import pytest

from service.cards import UNRECORDED, merge_verdict, verdict_lines


@pytest.fixture(scope="module")
def model(module_service_env, merged_on_thor) -> dict:
    env = module_service_env
    return env.http.get(f"/models/{merged_on_thor['model_id']}", headers=env.auth()).json()


def card(env, ref: str, accept: str = "*/*", **params: str):
    headers = {**env.auth(), "Accept": accept}
    return env.http.get(f"/models/{ref}/card", headers=headers, params=params)


def test_json_card_holds_members_weights_metrics_and_provenance(
    module_service_env, merged_on_thor, model
) -> None:
    body = card(module_service_env, model["id"]).json()
    assert body["model"]["id"] == model["id"]
    assert body["model"]["job_id"] == merged_on_thor["id"]
    members = {m["checkpoint_id"]: m for m in body["members"]}
    assert list(members) == model["lineage"]["checkpoint_ids"]
    assert {m["domain"] for m in members.values()} == {"eth", "hotel", "zara1"}
    assert members[model["lineage"]["checkpoint_ids"][1]]["selection"] == "best_fde"
    labels = {m["checkpoint_id"]: m["label"] for m in body["members"]}
    assert body["weights"]["by_member"] == {
        labels[checkpoint_id]: per_group for checkpoint_id, per_group in model["weights"].items()
    }
    # GameTheoretic merges stage by stage: the planner's four groups and the forecaster's three.
    forecaster_groups = {f"forecaster/{group}" for group in ("surr", "inter", "else")}
    assert body["weights"]["groups"] == sorted({"ego", "surr", "inter", "else"} | forecaster_groups)
    test = body["evaluation"]["target_test"]
    recorded = model["metrics"].get("target_test", model["metrics"])
    assert test["planners"]["merged"] == recorded["merged"]
    assert test["samples"] == recorded["samples"] > 0
    assert body["best_member"]["checkpoint_id"] in members
    assert body["budget"]["params"]["epochs"] == 1 and body["budget"]["members"] == 3
    assert "ETH" in members[model["lineage"]["checkpoint_ids"][0]]["source"]
    assert body["target"]["name"] == "thor1" and body["target"]["licence"] == UNRECORDED


def test_markdown_by_accept_header_and_by_query(module_service_env, model) -> None:
    env = module_service_env
    by_accept = card(env, model["id"], accept="text/markdown")
    assert by_accept.headers["content-type"].startswith("text/markdown")
    by_query = card(env, model["id"], format="markdown")
    assert by_accept.text == by_query.text
    text = by_accept.text
    assert text.startswith(f"# Model card: {model['id']}")
    for heading in ("## Members", "## Learned merge weights", "## Evaluation on the target"):
        assert heading in text
    merged_ade = model["metrics"].get("target_test", model["metrics"])["merged"]["ade"]
    assert "| test | merged | " in text and f"{merged_ade:.4g}" in text
    assert "| eth | pool member | ETH (BIWI)" in text
    assert card(env, model["id"], format="json").json()["model"]["id"] == model["id"]


def test_named_card_and_bad_format(module_service_env, model) -> None:
    env = module_service_env
    env.http.put(f"/models/{model['id']}/name", headers=env.auth(), json={"name": "thor-site"})
    named = card(env, "thor-site@latest").json()
    assert named["model"]["ref"] == "thor-site@1"
    r = card(env, model["id"], format="pdf")
    assert (r.status_code, r.json()["code"]) == (422, "validation_error")


def test_admin_page_shows_the_card(module_service_env, model) -> None:
    env = module_service_env
    r = env.http.get("/admin/ui", headers=env.admin, params={"model": model["id"]})
    assert r.status_code == 200, r.text
    assert "Model card of" in r.text and "<svg" in r.text
    assert "Data: provenance and licence" in r.text and "thor1" in r.text


def test_the_card_says_whether_the_merge_helped(module_service_env, model) -> None:
    env = module_service_env
    body = card(env, model["id"]).json()
    for split in ("target_val", "target_test"):
        recorded = model["metrics"][split]
        verdict = body["verdict"][split]
        assert verdict["samples"] == recorded["samples"] > 0
        assert verdict["held_out"] == ("merged" not in recorded["in_sample"])
        change = recorded["change_vs"]["constant_velocity"]
        merged, cv = recorded["merged"]["ade"], recorded["constant_velocity"]["ade"]
        assert change == pytest.approx(merged / cv - 1)
        assert verdict["ade_change_vs"]["constant_velocity"] == change
        assert verdict["ade_change_vs"]["best_member"] == recorded["change_vs"]["best_member"]
    assert body["verdict"]["target_test"]["held_out"] is True
    text = card(env, model["id"], format="markdown").text
    test = body["verdict"]["target_test"]
    change = test["ade_change_vs"]["constant_velocity"]
    sentence = (
        f"- On target test ({test['samples']} windows), the merged planner's ADE is "
        f"{abs(change) * 100:.1f} % {'below' if change < 0 else 'above'} constant velocity, "
    )
    assert "## Did the merge help?" in text and sentence in text


def test_a_verdict_on_a_split_the_refit_trained_on_says_so() -> None:
    metrics = {
        "target_val": {
            "samples": 40,
            "in_sample": ["merged"],
            "change_vs": {"constant_velocity": -0.2, "best_member": 0.05, "unknown": 1.0},
        },
        "target_test": {
            "samples": 30,
            "in_sample": [],
            "change_vs": {"constant_velocity": 0.031, "best_member": None},
        },
    }
    verdict = merge_verdict(metrics)
    assert verdict["target_val"]["held_out"] is False
    assert verdict["target_val"]["ade_change_vs"] == {
        "constant_velocity": -0.2,
        "best_member": 0.05,
    }
    assert verdict["target_test"] == {
        "samples": 30,
        "held_out": True,
        "ade_change_vs": {"constant_velocity": 0.031},
    }
    assert verdict_lines({"verdict": verdict}) == [
        "- On target val (40 windows; not held out: the merged planner trained on it), the "
        "merged planner's ADE is 20.0 % below constant velocity, 5.0 % above the pool's best "
        "member (chosen on val).",
        "- On target test (30 windows), the merged planner's ADE is 3.1 % above constant velocity.",
    ]
