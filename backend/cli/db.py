"""Operator commands: `ladder migrate`, `ladder users create|list|disable|enable|passwd`,
`ladder serve`.

All read the settings from the environment (LADDER_DATA_DIR, DATABASE_URL, ...).
"""

from __future__ import annotations

import argparse
import gc
import logging

from backend.cli._database import open_database
from backend.db.models import Role
from backend.settings import get_settings


def register(subparsers: argparse._SubParsersAction) -> None:
    migrate = subparsers.add_parser("migrate", help="upgrade the database schema to the newest")
    migrate.add_argument("--revision", default="head", help="target revision (default: head)")
    migrate.set_defaults(func=cmd_migrate)

    users = subparsers.add_parser("users", help="manage accounts")
    users_sub = users.add_subparsers(dest="users_command", required=True, metavar="ACTION")
    create = users_sub.add_parser("create", help="create an account")
    create.add_argument("--username", required=True)
    create.add_argument("--password", required=True)
    create.add_argument("--role", required=True, choices=tuple(Role))
    create.set_defaults(func=cmd_users_create)
    listing = users_sub.add_parser("list", help="list the accounts")
    listing.set_defaults(func=cmd_users_list)
    for action, help_text in (
        ("disable", "disable an account: its tokens are refused at once, it cannot sign in"),
        ("enable", "enable a disabled account again (it signs in anew)"),
    ):
        parser = users_sub.add_parser(action, help=help_text)
        parser.add_argument("username", help="the account's name, in any case")
        parser.set_defaults(func=cmd_users_set_disabled, disabled=action == "disable")
    passwd = users_sub.add_parser(
        "passwd", help="set an account's password; its existing tokens stop working"
    )
    passwd.add_argument("username", help="the account's name, in any case")
    passwd.add_argument(
        "--password", help="the new password (default: asked for, or read from a pipe)"
    )
    passwd.set_defaults(func=cmd_users_passwd)

    serve = subparsers.add_parser("serve", help="run the web server (API and pages)")
    serve.add_argument("--host", default="127.0.0.1")
    serve.add_argument("--port", type=int, default=8000)
    serve.add_argument(
        "--log-level", default="info", choices=("critical", "error", "warning", "info", "debug")
    )
    serve.set_defaults(func=cmd_serve)


def cmd_migrate(args: argparse.Namespace) -> int:
    from backend.db.migrate import current_revisions, upgrade
    from backend.db.session import make_engine, shown_url

    settings = get_settings()
    settings.ensure_data_dir()
    url = settings.sqlalchemy_url
    upgrade(url, args.revision)
    engine = make_engine(url)
    try:
        revisions = ", ".join(sorted(current_revisions(engine))) or "empty"
    finally:
        engine.dispose()
    print(f"database {shown_url(url)} is at {revisions}")
    return 0


def cmd_users_create(args: argparse.Namespace) -> int:
    from backend.db.errors import Conflict
    from backend.db.people import create_person

    settings, db = open_database()
    try:
        with db.session() as session:
            person = create_person(session, args.username, args.password, args.role, settings)
            print(f"created {person.role} {person.username!r}")
    except Conflict as exc:
        raise ValueError(str(exc)) from None
    finally:
        db.dispose()
    return 0


def cmd_users_list(args: argparse.Namespace) -> int:
    from backend.db.people import list_people

    _, db = open_database()
    try:
        with db.session(write=False) as session:
            for person in list_people(session):
                state = "disabled" if person.disabled else "enabled"
                print(
                    f"{person.username}\t{person.role}\t{state}\t{person.created_at:%Y-%m-%d %H:%M}"
                )
    finally:
        db.dispose()
    return 0


def _change_person(username: str, change) -> str:
    """Apply `change(session, person, settings)` to one account; one line saying what happened.
    ValueError (one line, status 2) for an unknown name or a refused change."""
    from backend.db.errors import Conflict, NotFound
    from backend.db.people import require_person

    settings, db = open_database()
    try:
        with db.session() as session:
            person = require_person(session, username)
            change(session, person, settings)
            return person.username
    except (Conflict, NotFound) as exc:
        raise ValueError(str(exc)) from None
    finally:
        db.dispose()


def cmd_users_set_disabled(args: argparse.Namespace) -> int:
    from backend.db.people import set_disabled

    name = _change_person(
        args.username, lambda session, person, _s: set_disabled(session, person, args.disabled)
    )
    print(f"{'disabled' if args.disabled else 'enabled'} {name!r}")
    return 0


def cmd_users_passwd(args: argparse.Namespace) -> int:
    import getpass
    import sys

    from backend.db.people import set_password

    password = args.password
    if password is None:
        if sys.stdin.isatty():
            password = getpass.getpass(f"new password for {args.username}: ")
            if getpass.getpass("again: ") != password:
                raise ValueError("the two passwords differ")
        else:
            password = sys.stdin.readline().rstrip("\n")
    name = _change_person(
        args.username,
        lambda session, person, settings: set_password(session, person, password, settings),
    )
    print(f"password of {name!r} set; its existing tokens are refused")
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from backend import metrics
    from backend.api.app import create_app
    from backend.db.migrate import SchemaOutOfDate
    from backend.logs import configure_logging, uvicorn_log_config

    if not 0 < args.port < 65536:
        raise ValueError(f"--port must be 1-65535, got {args.port}")
    settings = get_settings()
    configure_logging(args.log_level, settings.log_format, "server")
    try:
        app = create_app(settings)
    except SchemaOutOfDate as exc:
        raise ValueError(str(exc)) from None
    # Before anything counts: the workers write into the same folder, /metrics adds them up.
    metrics.compact_dead_processes(settings.metrics_folder)
    metrics.enable(settings.metrics_folder)
    where = f"Ladder at http://{args.host}:{args.port}/ (API docs at /docs)"
    if settings.log_format == "json":  # every line of the output is then one JSON object
        logging.getLogger("ladder.serve").info(where)
    else:
        print(where, flush=True)
    # Everything loaded so far lives as long as the process; out of the collector's sight, a
    # full collection scans only what requests leave behind (it scanned ~130,000 objects for
    # 60-150 ms, every second or so under load, with the event loop stopped).
    gc.freeze()
    # X-Forwarded-For is believed only from the proxies the settings name (uvicorn itself
    # trusts 127.0.0.1 by default, which would let any local client pick its throttled IP).
    proxies = settings.trusted_proxies.strip()
    uvicorn.run(
        app,
        host=args.host,
        port=args.port,
        log_level=args.log_level,
        log_config=uvicorn_log_config(args.log_level, settings.log_format),
        proxy_headers=bool(proxies),
        forwarded_allow_ips=proxies or "",
    )
    return 0
