"""The database schema is whatever the Alembic migrations in `migrations/` say it is."""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Engine

from service.errors import SchemaOutOfDateError


def _migrations_dir() -> Path:
    # The `migrations` package (the repository's top-level folder, a package in the wheel).
    location = files("migrations")
    if not isinstance(location, Path):
        raise RuntimeError(f"migrations must be installed as files, not inside {location}")
    return location


MIGRATIONS_DIR = _migrations_dir()
UPGRADE_COMMAND = "immp db upgrade"


def alembic_config(engine: Engine) -> Config:
    """A config that migrates through `engine` (so SQLite gets the service's pragmas)."""
    config = Config(str(MIGRATIONS_DIR / "alembic.ini"))
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    config.attributes["configure_logging"] = False
    return config


def head_revision() -> str:
    heads = ScriptDirectory(str(MIGRATIONS_DIR)).get_heads()
    # One linear history; a second head would be a merge to resolve, not a state to run on.
    assert len(heads) == 1, f"migrations have several heads: {heads}"
    return heads[0]


def current_revision(engine: Engine) -> str | None:
    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


def upgrade(engine: Engine, revision: str = "head") -> None:
    _run(engine, command.upgrade, revision)


def downgrade(engine: Engine, revision: str) -> None:
    _run(engine, command.downgrade, revision)


def _run(engine: Engine, step: object, revision: str) -> None:
    config = alembic_config(engine)
    with engine.begin() as conn:
        config.attributes["connection"] = conn
        step(config, revision)  # type: ignore[operator]


def verify_schema(engine: Engine, upgrade_command: str = UPGRADE_COMMAND) -> None:
    """Raise SchemaOutOfDateError, naming the command that fixes it, unless at head."""
    current = current_revision(engine)
    head = head_revision()
    if current != head:
        found = "an empty database" if current is None else f"schema revision {current}"
        raise SchemaOutOfDateError(
            f"{engine.url.render_as_string(hide_password=True)} has {found}, the service needs "
            f"revision {head}; run `{upgrade_command}` first"
        )
