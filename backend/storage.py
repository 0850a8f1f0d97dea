"""The data folder's health: writable at start, and a full disk recognised as such.

A full disk shows up in three guises: OSError ENOSPC/EDQUOT from a file write (frames,
policies), SQLite's SQLITE_FULL ("database or disk is full") and PostgreSQL's SQLSTATE 53100
(disk_full), the last two wrapped in SQLAlchemy's OperationalError. `is_storage_full` knows
them all, so the API answers "storage full" instead of "database busy; retry shortly".
"""

from __future__ import annotations

import errno
import os
import shutil
import tempfile
from pathlib import Path

from backend.settings import Settings

_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})
_SQLITE_FULL = 13
_PG_DISK_FULL = "53100"


class DataDirNotWritable(ValueError):
    """The data folder (or a file in it) cannot be written; the message names it.

    A ValueError, so the command line prints it as one line and exits with status 2."""


def is_storage_full(exc: BaseException) -> bool:
    """True if `exc` (or what it wraps) says the disk or the database is out of space."""
    seen: set[int] = set()
    current: BaseException | None = exc
    while current is not None and id(current) not in seen:
        seen.add(id(current))
        if isinstance(current, OSError) and current.errno in _FULL_ERRNOS:
            return True
        if getattr(current, "sqlite_errorcode", None) == _SQLITE_FULL:
            return True
        if getattr(current, "sqlstate", None) == _PG_DISK_FULL:
            return True
        text = str(current)
        if "database or disk is full" in text or "No space left on device" in text:
            return True
        # SQLAlchemy keeps the driver's exception in .orig
        current = getattr(current, "orig", None) or current.__cause__
    return False


def free_bytes(path: Path) -> int | None:
    """Free bytes on the file system holding `path` (None if it cannot be asked)."""
    try:
        return shutil.disk_usage(path).free
    except OSError:
        return None


def check_data_dir_writable(settings: Settings) -> None:
    """Create the data folder if needed and prove it (and the SQLite file in it) writable.

    Raises DataDirNotWritable naming the folder, instead of the driver's traceback later.
    """
    folder = settings.data_dir
    try:
        folder.mkdir(parents=True, exist_ok=True)
        for sub in (folder, settings.frames_dir, settings.policies_dir):
            if sub.is_dir():
                with tempfile.TemporaryFile(dir=sub, prefix=".ladder-write-check-"):
                    pass
    except OSError as exc:
        raise DataDirNotWritable(
            f"the data folder {folder} is not writable ({exc.strerror or exc}); "
            "make it writable or point LADDER_DATA_DIR elsewhere"
        ) from None
    if settings.database_url is None:
        db_file = folder / "ladder.db"
        try:
            if db_file.exists():
                fd = os.open(db_file, os.O_WRONLY | os.O_APPEND)
                os.close(fd)
        except OSError as exc:
            raise DataDirNotWritable(
                f"the database file {db_file} in the data folder {folder} is not writable "
                f"({exc.strerror or exc})"
            ) from None
