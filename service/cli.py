"""Service verbs of the `immp` command: `serve`, `db upgrade`, `token create/list/revoke`."""

from __future__ import annotations

import argparse
import os
import sys
from datetime import timedelta
from pathlib import Path
from typing import Any

from service import client_cli, schema
from service.auth import create_token, is_expired
from service.errors import NotFoundError
from service.settings import Settings
from service.stores.metadata import metadata_store_for_url
from service.stores.records import Role
from service.stores.sql import create_sql_engine


def _settings(args: argparse.Namespace) -> Settings:
    # Only an explicit --state-dir overrides IMMP_STATE_DIR; the default comes from Settings.
    overrides: dict[str, Any] = {} if args.state_dir is None else {"state_dir": args.state_dir}
    return Settings(**overrides)


def _state_dir_option(parser: argparse.ArgumentParser) -> None:
    # --data-dir is the name scripts written against the first release use.
    parser.add_argument(
        "--state-dir",
        "--data-dir",
        dest="state_dir",
        type=Path,
        default=None,
        help="folder of the SQLite file and blobs (default ./.immp, or IMMP_STATE_DIR)",
    )


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected 1 or more, got {value}")
    return value


def serve(args: argparse.Namespace) -> int:
    import uvicorn

    from service.app import create_app

    settings = _settings(args)
    settings.check_production()
    # Checked here too so the refusal is one line naming the fix, not a startup traceback.
    metadata_store_for_url(settings.db_url).verify_schema(settings.upgrade_command)
    where: dict[str, Any] = (
        {"uds": str(args.uds)} if args.uds is not None else {"host": args.host, "port": args.port}
    )
    if args.workers == 1:
        uvicorn.run(create_app(settings), log_level="info", **where)
        return 0
    # Each worker process builds its own app, so it reads the settings from the environment
    # (IMMP_*): the state directory given here goes there too. Workers are replicas of one
    # service: they share the database and blobs, each has its own model cache and forward
    # thread, and each answers /metrics for itself.
    os.environ["IMMP_STATE_DIR"] = str(settings.state_dir)
    uvicorn.run(
        "service.app:create_app", factory=True, workers=args.workers, log_level="info", **where
    )
    return 0


def db_upgrade(args: argparse.Namespace) -> int:
    settings = _settings(args)
    engine = create_sql_engine(settings.db_url)
    try:
        schema.upgrade(engine)
        revision = schema.current_revision(engine)
    finally:
        engine.dispose()
    print(f"database {engine.url.render_as_string(hide_password=True)} at revision {revision}")
    return 0


def token_create(args: argparse.Namespace) -> int:
    settings = _settings(args)
    store = metadata_store_for_url(settings.db_url)
    store.verify_schema(settings.upgrade_command)
    role = Role.ADMIN if args.admin else Role(args.role)
    lifetime = None if args.expires_in_days is None else timedelta(days=args.expires_in_days)
    secret, _record = create_token(store, args.name or role.value, role, lifetime=lifetime)
    # Scripts capture this line: the token and nothing else.
    print(secret)
    return 0


def token_list(args: argparse.Namespace) -> int:
    settings = _settings(args)
    store = metadata_store_for_url(settings.db_url)
    store.verify_schema(settings.upgrade_command)
    print(f"{'id':<30} {'role':<12} {'state':<8} {'expires':<26} name")
    for token in store.list_tokens():
        state = "revoked" if token.revoked else "expired" if is_expired(token) else "live"
        expires = "never" if token.expires_at is None else token.expires_at.isoformat()
        print(f"{token.id:<30} {token.role.value:<12} {state:<8} {expires:<26} {token.name}")
    return 0


def token_revoke(args: argparse.Namespace) -> int:
    settings = _settings(args)
    store = metadata_store_for_url(settings.db_url)
    store.verify_schema(settings.upgrade_command)
    try:
        token = store.revoke_token(args.token_id)
    except NotFoundError as error:
        print(f"immp token revoke: {error.message}", file=sys.stderr)
        return 2
    print(f"revoked {token.id} ({token.name})")
    return 0


def register(subparsers: Any) -> None:
    """Add `serve`, `db`, `token`, `quickstart`, `demo` to `immp` (entry points `immp.cli`)."""
    serve_parser = subparsers.add_parser("serve", help="run the model-zoo HTTP service")
    serve_parser.add_argument("--host", default="127.0.0.1")
    serve_parser.add_argument("--port", type=int, default=8000)
    serve_parser.add_argument(
        "--uds", type=Path, default=None, help="listen on this Unix socket instead of host:port"
    )
    serve_parser.add_argument(
        "--workers",
        type=_positive_int,
        default=1,
        help="server processes on the one socket (default 1; each plans on its own core)",
    )
    _state_dir_option(serve_parser)
    serve_parser.set_defaults(handler=serve)

    db_parser = subparsers.add_parser("db", help="database schema")
    db_verbs = db_parser.add_subparsers(dest="db_verb", required=True)
    upgrade_parser = db_verbs.add_parser("upgrade", help="migrate the schema to the latest version")
    _state_dir_option(upgrade_parser)
    upgrade_parser.set_defaults(handler=db_upgrade)

    token_parser = subparsers.add_parser("token", help="API tokens")
    token_verbs = token_parser.add_subparsers(dest="token_verb", required=True)
    create_parser = token_verbs.add_parser("create", help="print a new bearer token")
    create_parser.add_argument("--admin", action="store_true", help="an admin token")
    create_parser.add_argument(
        "--role",
        choices=[role.value for role in Role],
        default=Role.USER.value,
        help="user: datasets, merges, plans; contributor: also registers checkpoints",
    )
    create_parser.add_argument("--name", default=None, help="a label for the token")
    create_parser.add_argument(
        "--expires-in-days", type=float, default=None, help="default: never expires"
    )
    _state_dir_option(create_parser)
    create_parser.set_defaults(handler=token_create)
    list_parser = token_verbs.add_parser("list", help="every token: id, role, state, expiry")
    _state_dir_option(list_parser)
    list_parser.set_defaults(handler=token_list)
    revoke_parser = token_verbs.add_parser("revoke", help="revoke a token by its id")
    revoke_parser.add_argument("token_id", help="the id `immp token list` shows (tok_...)")
    _state_dir_option(revoke_parser)
    revoke_parser.set_defaults(handler=token_revoke)

    # The main job and its walk-through (service/bootstrap.py, service/demo.py).
    quick_parser = subparsers.add_parser(
        "quickstart", help="build the default pool on first start, register it, serve (`make run`)"
    )
    quick_parser.add_argument("--host", default="127.0.0.1")
    quick_parser.add_argument("--port", type=int, default=8000)
    _state_dir_option(quick_parser)
    quick_parser.set_defaults(handler=_quickstart)

    demo_parser = subparsers.add_parser(
        "demo", help="walk through upload -> merge job -> /plan against a running service"
    )
    demo_parser.add_argument("--url", default="http://127.0.0.1:8000")
    demo_parser.add_argument("--token", default=None, help="default: DATA_DIR/admin-token")
    demo_parser.add_argument(
        "--state-dir", "--data-dir", dest="state_dir", type=Path, default=Path(".immp")
    )
    demo_parser.add_argument(
        "--epochs", type=int, default=None, help="merge-weight epochs (default: the API's)"
    )
    demo_parser.set_defaults(handler=_demo)

    client_cli.register(subparsers)


def _quickstart(args: argparse.Namespace) -> int:
    # Imported on use: the pre-merging stack is heavy and other verbs do not need it.
    from service.bootstrap import quickstart

    return quickstart(args)


def _demo(args: argparse.Namespace) -> int:
    from service.demo import demo

    return demo(args)
