"""Alembic is the schema: empty -> head -> base on SQLite and PostgreSQL, matching the ORM."""

from __future__ import annotations

from pathlib import Path

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from conftest import BACKENDS, fresh_database
from sqlalchemy import inspect

from service import schema
from service.errors import SchemaOutOfDateError
from service.stores.orm import Base
from service.stores.sql import SqlMetadataStore, create_sql_engine

TABLES = {
    "checkpoints",
    "datasets",
    "merge_jobs",
    "models",
    "model_versions",
    "model_aliases",
    "tokens",
}


@pytest.mark.parametrize("backend", BACKENDS)
def test_upgrade_to_head_then_downgrade_to_base(tmp_path: Path, backend: str) -> None:
    with fresh_database(backend) as database_url:
        engine = create_sql_engine(database_url or f"sqlite:///{tmp_path / 'immp.db'}")
        assert schema.current_revision(engine) is None
        with pytest.raises(SchemaOutOfDateError, match="immp db upgrade"):
            schema.verify_schema(engine)

        schema.upgrade(engine)
        assert schema.current_revision(engine) == schema.head_revision()
        assert set(inspect(engine).get_table_names()) - {"alembic_version"} == TABLES
        schema.verify_schema(engine)
        with engine.connect() as conn:
            # The ORM classes and the migrations describe the same schema, column for column.
            assert compare_metadata(MigrationContext.configure(conn), Base.metadata) == []

        schema.downgrade(engine, "base")
        assert schema.current_revision(engine) is None
        assert set(inspect(engine).get_table_names()) - {"alembic_version"} == set()
        engine.dispose()


def test_sqlite_connections_get_wal_busy_timeout_and_foreign_keys(tmp_path: Path) -> None:
    engine = create_sql_engine(f"sqlite:///{tmp_path / 'sub' / 'immp.db'}")
    with engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
        assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar() >= 1000
    engine.dispose()


def test_foreign_keys_are_enforced(tmp_path: Path) -> None:
    engine = create_sql_engine(f"sqlite:///{tmp_path / 'immp.db'}")
    schema.upgrade(engine)
    with pytest.raises(Exception, match="FOREIGN KEY"), engine.begin() as conn:
        conn.exec_driver_sql(
            "INSERT INTO models (id, checkpoint_id, lineage, metrics, created_at) "
            "VALUES ('m', 'no-such-checkpoint', '{}', '{}', '2026-01-01 00:00:00')"
        )
    engine.dispose()


def test_upgrade_keeps_checkpoints_registered_before_configs_were_stored(tmp_path: Path) -> None:
    engine = create_sql_engine(f"sqlite:///{tmp_path / 'immp.db'}")
    schema.upgrade(engine, "0001")
    with engine.begin() as conn:
        conn.exec_driver_sql(
            "INSERT INTO checkpoints (id, sha256, architecture, component, domain, selection, "
            "epoch, metrics, theta0_sha256, size, blob_key, created_at) VALUES ('ck_old', "
            "'aa', 'dipp', 'planner', 'eth', 'best_ade', NULL, '{\"ade\": 0.5}', 'bb', 10, "
            "'aa', '2026-01-01 00:00:00')"
        )
    schema.upgrade(engine)
    record = SqlMetadataStore(engine).get_checkpoint("ck_old")
    assert (record.config, record.metrics, record.domain) == (None, {"ade": 0.5}, "eth")
    schema.downgrade(engine, "0001")
    with engine.connect() as conn:
        assert conn.exec_driver_sql("SELECT domain FROM checkpoints").scalar() == "eth"
    engine.dispose()
