"""The database a command works on: from the settings, refused unless its schema is current."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from backend.db.session import Database
    from backend.settings import Settings


def open_database() -> tuple[Settings, Database]:
    """Settings and an open Database; a ValueError naming `ladder migrate` on an old schema."""
    # Imported here so that `ladder --help` and the simulator's commands stay quick to start.
    from backend.db.migrate import SchemaOutOfDate, check_schema_current
    from backend.db.session import Database
    from backend.settings import get_settings
    from backend.storage import check_data_dir_writable

    settings = get_settings()
    check_data_dir_writable(settings)  # one line naming a read-only folder, not a traceback
    db = Database(settings.sqlalchemy_url, sqlite_busy_timeout_ms=settings.sqlite_busy_timeout_ms)
    try:
        check_schema_current(db.engine)
    except SchemaOutOfDate as exc:
        db.dispose()
        raise ValueError(str(exc)) from None
    return settings, db
