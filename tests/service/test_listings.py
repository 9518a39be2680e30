"""User listings: `/checkpoints`, `/datasets`, `/models`, `/merge-jobs`, filtered and paged."""

from __future__ import annotations

import pytest

from service.errors import InvalidInputError
from service.stores.metadata import DatasetQuery, JobQuery, ModelQuery, metadata_store_for_url
from service.stores.records import JobStatus, NewCheckpoint, NewModel


def walk(list_page, query_class, **fields) -> tuple[list[str], int]:
    """Every id of a store listing, page by page."""
    ids, cursor, pages = [], None, 0
    while True:
        page = list_page(query_class(**fields, cursor=cursor))
        ids += [item.id for item in page.items]
        pages += 1
        if (cursor := page.next_cursor) is None:
            return ids, pages


def http_walk(env, path: str, **params) -> list[dict]:
    items, cursor = [], None
    while True:
        query = {**params, **({"cursor": cursor} if cursor else {})}
        r = env.http.get(path, headers=env.auth(), params=query)  # a user token, not admin
        assert r.status_code == 200, r.text
        items += r.json()["items"]
        if (cursor := r.json()["next_cursor"]) is None:
            return items


def test_jobs_page_newest_first_and_filter_by_status(migrated) -> None:
    store = metadata_store_for_url(migrated.db_url)
    jobs = [store.add_job({"n": i}) for i in range(5)]
    store.update_job(jobs[2].id, status=JobStatus.FAILED)
    newest, pages = walk(store.query_jobs, JobQuery, sort="-created_at", limit=2)
    assert (newest, pages) == ([j.id for j in reversed(jobs)], 3)
    queued, _ = walk(
        store.query_jobs, JobQuery, statuses=[JobStatus.QUEUED], sort="-created_at", limit=2
    )
    assert queued == [j.id for j in reversed(jobs) if j.id != jobs[2].id]
    oldest, _ = walk(store.query_jobs, JobQuery, limit=3)
    assert oldest == [j.id for j in jobs]


def test_models_and_datasets_page_in_both_orders(migrated) -> None:
    store = metadata_store_for_url(migrated.db_url)
    models = []
    for i in range(3):
        sha = f"{i}" * 64
        merged, _ = store.add_checkpoint(
            NewCheckpoint(
                sha256=sha,
                architecture="gametheoretic",
                component="planner",
                domain="thor",
                selection="merged",
                epoch=None,
                metrics={},
                theta0_sha256="0" * 64,
                size=1,
                blob_key=sha,
            )
        )
        models.append(
            store.add_model(
                NewModel(checkpoint_id=merged.id, job_id=None, lineage={}, weights=None, metrics={})
            )
        )
    ids = [m.id for m in models]
    assert walk(store.list_models, ModelQuery, limit=1) == (ids, 3)
    assert walk(store.list_models, ModelQuery, sort="-created_at", limit=2)[0] == ids[::-1]
    assert walk(store.list_datasets, DatasetQuery, sort="-name")[0] == []


def test_a_user_lists_datasets_and_checkpoints_with_filters(
    service_env, tiny_models, upload_parts, eth_table
) -> None:
    names = ["lobby", "atrium", "lobby"]
    uploaded = []
    for name in names:
        r = service_env.http.post(
            "/datasets",
            headers=service_env.auth(),
            files={"file": ("t.csv", eth_table(2000))},
            data={"name": name, "fps": "25"},
        )
        assert r.status_code == 201, r.text
        uploaded.append(r.json()["id"])
    newest = http_walk(service_env, "/datasets", sort="-created_at", limit=2)
    assert [d["id"] for d in newest] == uploaded[::-1]
    lobby = http_walk(service_env, "/datasets", name="lobby")
    assert [d["id"] for d in lobby] == [uploaded[0], uploaded[2]]
    by_name = http_walk(service_env, "/datasets", sort="name", limit=1)
    assert [d["name"] for d in by_name] == sorted(names)

    for ckpt in (tiny_models.theta0, tiny_models.member("eth"), tiny_models.member("hotel")):
        r = service_env.http.post("/checkpoints", headers=service_env.auth(), **upload_parts(ckpt))
        assert r.status_code == 201, r.text
    members = http_walk(service_env, "/checkpoints", selection="best_ade", sort="-domain", limit=1)
    assert [c["domain"] for c in members] == ["hotel", "eth"]
    assert http_walk(service_env, "/models") == []
    assert http_walk(service_env, "/merge-jobs", sort="-created_at") == []


@pytest.mark.parametrize(
    ("path", "params", "status", "code"),
    [
        ("/datasets", {"sort": "fps"}, 422, "invalid_sort"),
        ("/models", {"sort": "-size"}, 422, "invalid_sort"),
        ("/merge-jobs", {"sort": "progress"}, 422, "invalid_sort"),
        ("/checkpoints", {"cursor": "not-a-cursor"}, 400, "invalid_cursor"),
        ("/models", {"limit": "0"}, 422, "validation_error"),
    ],
)
def test_bad_listing_parameters_are_problems(service_env, path, params, status, code) -> None:
    r = service_env.http.get(path, headers=service_env.auth(), params=params)
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    assert r.json()["code"] == code


def test_a_cursor_of_one_order_is_refused_in_the_other(migrated) -> None:
    store = metadata_store_for_url(migrated.db_url)
    for i in range(3):
        store.add_job({"n": i})
    cursor = store.query_jobs(JobQuery(limit=1)).next_cursor
    with pytest.raises(InvalidInputError, match="belongs to sort"):
        store.query_jobs(JobQuery(sort="-created_at", limit=1, cursor=cursor))
