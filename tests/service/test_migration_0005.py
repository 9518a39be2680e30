"""Revision 0005 carries rows over: existing datasets and jobs become the admins' (owner
NULL), existing tokens keep their role and never expire; the downgrade keeps the rows."""

from __future__ import annotations

from datetime import UTC, datetime
from pathlib import Path

from sqlalchemy import text

from service import schema
from service.auth import may_access
from service.stores.records import Role, TokenRecord
from service.stores.sql import SqlMetadataStore, create_sql_engine

NOW = datetime(2026, 12, 1, tzinfo=UTC).replace(tzinfo=None)


def test_rows_from_0004_survive_the_upgrade_and_the_downgrade(tmp_path: Path) -> None:
    engine = create_sql_engine(f"sqlite:///{tmp_path / 'immp.db'}")
    schema.upgrade(engine, "0004")
    with engine.begin() as conn:
        conn.execute(
            text(
                "INSERT INTO tokens (id, name, role, secret_sha256, created_at, revoked) "
                "VALUES ('tok_old', 'old-admin', 'admin', :hash, :now, 0)"
            ),
            {"hash": "a" * 64, "now": NOW},
        )
        conn.execute(
            text(
                "INSERT INTO datasets (id, name, fps, sha256, splits, created_at) "
                "VALUES ('ds_old', 'old', 2.5, :sha, '{\"train\": 1}', :now)"
            ),
            {"sha": "b" * 64, "now": NOW},
        )
    schema.upgrade(engine)
    store = SqlMetadataStore(engine)
    dataset = store.get_dataset("ds_old")
    assert (dataset.name, dataset.owner_id) == ("old", None)
    (token,) = store.list_tokens()
    assert (token.role, token.expires_at, token.revoked) == (Role.ADMIN, None, False)
    user = TokenRecord(id="tok_u", name="u", role=Role.USER, created_at=NOW, revoked=False)
    assert may_access(token, dataset.owner_id) and not may_access(user, dataset.owner_id)

    schema.downgrade(engine, "0004")
    with engine.connect() as conn:
        assert conn.execute(text("SELECT name FROM datasets")).scalars().all() == ["old"]
        assert conn.execute(text("SELECT role FROM tokens")).scalars().all() == ["admin"]
    engine.dispose()
