"""The database a command works on: from the settings, refused unless its schema is current."""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from backend.db.session import Database
    from backend.settings import Settings

log = logging.getLogger("ladder.database")


def missing_sqlite_file(url: str) -> Path | None:
    """The absolute path of an SQLite URL's file when it does not exist (None otherwise, and for
    other databases and in-memory SQLite)."""
    from sqlalchemy.engine import make_url

    parsed = make_url(url)
    if not parsed.drivername.startswith("sqlite") or parsed.database in (None, "", ":memory:"):
        return None
    path = Path(parsed.database).resolve()
    return None if path.exists() else path


def open_database(wait_seconds: float = 0.0) -> tuple[Settings, Database]:
    """Settings and an open Database; a ValueError naming `ladder migrate` on an old schema.

    wait_seconds > 0: while the database refuses connections (a server restarting, or not up
    yet), try again with a growing pause for up to that long before giving up.
    """
    # Imported here so that `ladder --help` and the simulator's commands stay quick to start.
    from sqlalchemy.exc import OperationalError

    from backend.db.migrate import SchemaOutOfDate, check_schema_current
    from backend.db.session import Database
    from backend.settings import get_settings
    from backend.storage import check_data_dir_writable

    settings = get_settings()
    missing = missing_sqlite_file(settings.sqlalchemy_url)
    if missing is not None:
        # Opening it would create an empty database here, and `ladder migrate` a second one
        # beside the real one: name the folder looked in and the setting that picks it.
        if settings.database_url:
            where = "from DATABASE_URL"
        elif os.environ.get("LADDER_DATA_DIR"):
            where = "in the data folder LADDER_DATA_DIR names"
        else:
            where = "LADDER_DATA_DIR is not set, so the data folder is ./data here"
        raise ValueError(
            f"no Ladder database at {missing} ({where}). Set LADDER_DATA_DIR to the data folder "
            "of the Ladder you mean (the one `ladder up` or `ladder serve` uses), or DATABASE_URL; "
            "run `ladder migrate` only to set up a new, empty database there"
        )
    check_data_dir_writable(settings)  # one line naming a read-only folder, not a traceback
    db = Database(settings.sqlalchemy_url, sqlite_busy_timeout_ms=settings.sqlite_busy_timeout_ms)
    deadline, pause = time.monotonic() + wait_seconds, 0.5
    while True:
        try:
            check_schema_current(db.engine)
            return settings, db
        except SchemaOutOfDate as exc:
            db.dispose()
            raise ValueError(str(exc)) from None
        except OperationalError as exc:
            if time.monotonic() + pause > deadline:
                db.dispose()
                raise
            log.warning(
                "database unreachable (%s); trying again in %.1f s", _first_line(exc), pause
            )
            time.sleep(pause)
            pause = min(pause * 2, 5.0)


def _first_line(exc: Exception) -> str:
    return str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
