"""Admin pool listing (filters, sorts, keyset pages) and deletion with its theta_0 guard."""

from __future__ import annotations

import pytest

MEMBERS = [
    ("eth", "best_ade", 3),
    ("eth", "best_fde", 9),
    ("eth", "epoch", 5),
    ("hotel", "best_ade", 4),
    ("hotel", "epoch", 10),
    ("zara1", "best_cr", 1),
]


@pytest.fixture
def pool(service_env, tiny_models, upload_parts) -> dict[str, dict]:
    rows = {}
    r = service_env.http.post(
        "/checkpoints", headers=service_env.auth(), **upload_parts(tiny_models.theta0)
    )
    rows["init"] = r.json()
    for domain, selection, epoch in MEMBERS:
        member = tiny_models.member(domain, selection, epoch)
        r = service_env.http.post(
            "/checkpoints", headers=service_env.auth(), **upload_parts(member)
        )
        assert r.status_code == 201, r.text
        rows[f"{domain}/{selection}"] = r.json()
    return rows


def all_pages(service_env, **params) -> tuple[list[dict], int]:
    items, cursor, pages = [], None, 0
    while True:
        query = {**params, **({"cursor": cursor} if cursor else {})}
        r = service_env.http.get("/admin/pool", headers=service_env.admin, params=query)
        assert r.status_code == 200, r.text
        body = r.json()
        items += body["items"]
        pages += 1
        cursor = body["next_cursor"]
        if cursor is None:
            return items, pages


def test_filters_select_exactly_the_matching_rows(service_env, pool) -> None:
    eth, _ = all_pages(service_env, domain="eth")
    assert sorted(i["selection"] for i in eth) == ["best_ade", "best_fde", "epoch"]
    ade, _ = all_pages(service_env, selection="best_ade")
    assert sorted(i["domain"] for i in ade) == ["eth", "hotel"]
    both, _ = all_pages(
        service_env, domain="hotel", selection="epoch", architecture="gametheoretic"
    )
    assert [i["id"] for i in both] == [pool["hotel/epoch"]["id"]]
    assert all_pages(service_env, architecture="dipp")[0] == []


@pytest.mark.parametrize(
    "sort", ["epoch", "-epoch", "created_at", "-created_at", "domain", "-size"]
)
def test_pages_of_two_walk_every_row_once_in_sort_order(service_env, pool, sort) -> None:
    paged, pages = all_pages(service_env, sort=sort, limit=2)
    whole, _ = all_pages(service_env, sort=sort, limit=200)
    assert pages == 4  # 7 rows, 2 per page
    assert [i["id"] for i in paged] == [i["id"] for i in whole]
    assert sorted(i["id"] for i in paged) == sorted(row["id"] for row in pool.values())
    key = sort.removeprefix("-")
    values = [-1 if i[key] is None else i[key] for i in paged]
    assert values == sorted(values, reverse=sort.startswith("-"))


def test_cursor_of_another_sort_is_refused(service_env, pool) -> None:
    first = service_env.http.get(
        "/admin/pool", headers=service_env.admin, params={"sort": "epoch", "limit": 2}
    ).json()
    r = service_env.http.get(
        "/admin/pool",
        headers=service_env.admin,
        params={"sort": "domain", "cursor": first["next_cursor"]},
    )
    assert r.status_code == 400 and r.json()["code"] == "invalid_cursor"


def test_delete_member_removes_row_and_blob_but_theta0_stays_while_referenced(
    service_env, pool
) -> None:
    http, admin = service_env.http, service_env.admin
    blobs = service_env.settings.state_dir / "blobs"
    member = pool["eth/best_ade"]
    assert (blobs / member["sha256"][:2] / member["sha256"]).is_file()
    assert http.delete(f"/admin/checkpoints/{member['id']}", headers=admin).status_code == 204
    assert http.get(f"/checkpoints/{member['id']}", headers=admin).status_code == 404
    assert not (blobs / member["sha256"][:2] / member["sha256"]).exists()

    theta0 = pool["init"]
    r = http.delete(f"/admin/checkpoints/{theta0['id']}", headers=admin)
    assert r.status_code == 409 and r.json()["code"] == "checkpoint_in_use"
    for name, row in pool.items():
        if name not in ("init", "eth/best_ade"):
            assert http.delete(f"/admin/checkpoints/{row['id']}", headers=admin).status_code == 204
    assert http.delete(f"/admin/checkpoints/{theta0['id']}", headers=admin).status_code == 204
    assert service_env.snapshot()["blobs"] == []
