"""Engines and sessions: one `Database` per process, the same code on SQLite and PostgreSQL.

SQLite: every connection gets WAL, synchronous=NORMAL, a busy timeout and foreign keys. Write
sessions start with `BEGIN IMMEDIATE` (the write lock is taken up front, so a transaction never
fails half-way on a lock upgrade) and are serialised in-process by a lock, so threads queue in
Python instead of spinning in SQLite's busy handler. Read sessions use a plain deferred BEGIN.
`try_write_now()` runs a write transaction only if both locks are free at once (no waiting at
all), for callers that must not block: the server's event loop. The server also moves WAL
checkpoints off the committing request (`background_checkpoints=True`): SQLite's automatic
checkpoint runs inside whichever commit crosses 1000 WAL pages and took 20-120 ms there.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager, nullcontext
from typing import Any, TypeVar

from sqlalchemy import (
    Connection,
    Engine,
    TextClause,
    bindparam,
    column,
    create_engine,
    event,
    text,
)
from sqlalchemy.dialects import registry
from sqlalchemy.dialects.sqlite.pysqlite import SQLiteDialect_pysqlite
from sqlalchemy.engine import make_url
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

log = logging.getLogger("ladder.db")

T = TypeVar("T")


class WriteLockBusy(Exception):
    """The write lock was taken (try_write_now): nothing was run."""


class _SQLiteDeferred(SQLiteDialect_pysqlite):
    """Python's sqlite3 with the transaction begun by the dialect: `BEGIN DEFERRED` (or
    IMMEDIATE, below) on the driver's connection, which SQLAlchemy wraps in its own errors like
    any statement's (a locked database: OperationalError). Not an engine "begin" event: any
    engine event puts every execution on SQLAlchemy's event-checking path, ~50 us a
    transaction more (benchmarks/labelling_db.py)."""

    supports_statement_cache = True
    begin = "BEGIN DEFERRED"

    def do_begin(self, dbapi_connection: Any) -> None:
        dbapi_connection.execute(self.begin)


class _SQLiteImmediate(_SQLiteDeferred):
    """For writers: the write lock taken up front, so a transaction never fails half-way on a
    lock upgrade."""

    supports_statement_cache = True  # asked of each class itself
    begin = "BEGIN IMMEDIATE"


registry.register("sqlite.ladder_deferred", __name__, "_SQLiteDeferred")
registry.register("sqlite.ladder_immediate", __name__, "_SQLiteImmediate")


def shown_url(url: str | Engine) -> str:
    """The database's URL as its user wrote it, password hidden (for logs and messages)."""
    parsed = url.url if isinstance(url, Engine) else make_url(url)
    if parsed.drivername.startswith("sqlite+ladder_"):
        parsed = parsed.set(drivername="sqlite")
    return parsed.render_as_string(hide_password=True)


def make_engine(
    url: str,
    *,
    sqlite_busy_timeout_ms: int = 5000,
    sqlite_autocheckpoint: bool = True,
    sqlite_immediate: bool = False,
    **kwargs: Any,
) -> Engine:
    """An engine for `url` with Ladder's per-connection settings; on SQLite its transactions
    begin DEFERRED, or IMMEDIATE if `sqlite_immediate`."""
    parsed = make_url(url)
    if "poolclass" not in kwargs:
        # Enough for a few threads at once; the server asks for one per request thread.
        kwargs.setdefault("pool_size", 16)
        kwargs.setdefault("max_overflow", 32)
    if parsed.get_backend_name() == "sqlite":
        if parsed.get_driver_name() != "pysqlite":
            raise ValueError(f"SQLite runs through Python's sqlite3 (sqlite:///path), not {url}")
        driver = "ladder_immediate" if sqlite_immediate else "ladder_deferred"
        engine = create_engine(parsed.set(drivername=f"sqlite+{driver}"), **kwargs)
        _configure_sqlite(engine, sqlite_busy_timeout_ms, sqlite_autocheckpoint)
        return engine
    kwargs.setdefault("pool_pre_ping", True)
    return create_engine(url, **kwargs)


def _configure_sqlite(engine: Engine, busy_timeout_ms: int, autocheckpoint: bool) -> None:
    @event.listens_for(engine, "connect")  # a pool event: not on the execution path
    def _on_connect(dbapi_connection: Any, _record: Any) -> None:
        # Hand transaction control to the dialect's do_begin.
        dbapi_connection.isolation_level = None
        cursor = dbapi_connection.cursor()
        cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute("PRAGMA synchronous=NORMAL")
        cursor.execute(f"PRAGMA busy_timeout={int(busy_timeout_ms)}")
        cursor.execute("PRAGMA foreign_keys=ON")
        if not autocheckpoint:
            cursor.execute("PRAGMA wal_autocheckpoint=0")
        cursor.close()


class Database:
    """The engine plus session factories. `session()` is a unit of work: commit or roll back."""

    def __init__(
        self,
        url: str,
        *,
        sqlite_busy_timeout_ms: int = 5000,
        background_checkpoints: bool = False,
        **engine_kwargs: Any,
    ):
        """background_checkpoints (SQLite): this process's commits never checkpoint the WAL;
        a daemon thread does, every CHECKPOINT_INTERVAL_S, until dispose()."""
        self.url = url
        self.engine = make_engine(
            url,
            sqlite_busy_timeout_ms=sqlite_busy_timeout_ms,
            sqlite_autocheckpoint=not background_checkpoints,
            **engine_kwargs,
        )
        self.is_sqlite = self.engine.dialect.name == "sqlite"
        self.is_postgres = self.engine.dialect.name == "postgresql"
        # SQLite: writers on their own engine, whose transactions begin IMMEDIATE.
        self._write_engine = (
            make_engine(
                url,
                sqlite_busy_timeout_ms=sqlite_busy_timeout_ms,
                sqlite_autocheckpoint=not background_checkpoints,
                sqlite_immediate=True,
                **engine_kwargs,
            )
            if self.is_sqlite
            else self.engine
        )
        # try_write_now's own connection, which never waits in SQLite's busy handler (once its
        # BEGIN IMMEDIATE succeeds, no later statement of the transaction waits either). Only
        # the holder of _write_lock uses it, so one connection is all it needs.
        self._nowait_engine = (
            make_engine(
                url,
                sqlite_busy_timeout_ms=0,
                sqlite_autocheckpoint=not background_checkpoints,
                sqlite_immediate=True,
                pool_size=1,
                max_overflow=0,
            )
            if self.is_sqlite
            else None
        )
        self._write = sessionmaker(bind=self._write_engine, expire_on_commit=False)
        self._read = sessionmaker(bind=self.engine, expire_on_commit=False)
        self._write_lock = threading.Lock() if self.is_sqlite else None
        self._stop_checkpoints = threading.Event()
        self._checkpointer = None
        if background_checkpoints and self.is_sqlite:
            self._checkpointer = threading.Thread(
                target=self._checkpoint_loop, name="ladder-wal-checkpoint", daemon=True
            )
            self._checkpointer.start()

    CHECKPOINT_INTERVAL_S = 0.5

    def checkpoint(self) -> None:
        """Copy committed WAL pages into the database file (SQLite), without blocking writers
        or readers: a PASSIVE checkpoint does what it can now and the rest next time."""
        connection = self.engine.raw_connection()  # autocommit: no BEGIN around the pragma
        try:
            connection.cursor().execute("PRAGMA wal_checkpoint(PASSIVE)").fetchall()
        finally:
            connection.close()

    def _checkpoint_loop(self) -> None:
        while not self._stop_checkpoints.wait(self.CHECKPOINT_INTERVAL_S):
            try:
                self.checkpoint()
            except Exception:  # a locked or vanished file: the next round tries again
                log.warning("WAL checkpoint failed", exc_info=True)

    @contextmanager
    def session(self, *, write: bool = True) -> Iterator[Session]:
        """A transaction: committed when the block ends, rolled back if it raises.

        write=True (the default) is for anything that may change rows; write=False for reads
        only (on SQLite it does not take the write lock).
        """
        lock = self._write_lock if write and self._write_lock is not None else nullcontext()
        factory = self._write if write else self._read
        with lock, factory() as session:
            try:
                yield session
                session.commit()
            except BaseException:
                session.rollback()
                raise

    @contextmanager
    def connection(self, *, write: bool = True) -> Iterator[Connection]:
        """The same unit of work as session(), as a bare Core connection: for the hot paths
        that run Core statements only (no ORM Session to build, flush and close: about
        150 us less per transaction)."""
        lock = self._write_lock if write and self._write_lock is not None else nullcontext()
        bind = self._write_engine if write else self.engine
        with lock, bind.connect() as connection, connection.begin():
            yield connection

    def try_write_now(self, work: Callable[[Connection], T]) -> T:
        """SQLite: `work(connection)` in a write transaction (as connection() gives) if the
        write lock is free this instant, in this process and in the database file; otherwise
        WriteLockBusy, having run nothing. Never waits, so it may run on an event loop."""
        if self._nowait_engine is None:
            raise WriteLockBusy("only SQLite connections can be tried without waiting")
        if not self._write_lock.acquire(blocking=False):
            raise WriteLockBusy("another thread of this process is writing")
        try:
            with self._nowait_engine.connect() as connection:
                try:
                    transaction = connection.begin()
                except OperationalError as exc:
                    if "locked" in str(exc.orig) or "busy" in str(exc.orig):
                        raise WriteLockBusy("another process is writing") from exc
                    raise
                with transaction:
                    return work(connection)
        finally:
            self._write_lock.release()

    def dispose(self) -> None:
        if self._checkpointer is not None:
            self._stop_checkpoints.set()
            self._checkpointer.join()
            self._checkpointer = None
            try:
                self.checkpoint()
            except Exception:  # whatever is left is checkpointed when the file is next opened
                log.warning("WAL checkpoint at shutdown failed", exc_info=True)
        for engine in self.engines:
            engine.dispose()

    @property
    def engines(self) -> list[Engine]:
        """Every engine of this Database (on SQLite: reads, writes, try_write_now's)."""
        if not self.is_sqlite:
            return [self.engine]
        return [self.engine, self._write_engine, self._nowait_engine]


# ---- SQL statements for the hot paths -------------------------------------------------------
# The labelling endpoints run a dozen statements per request, written as SQLAlchemy text()
# with named bound parameters (portable: SQLAlchemy renders each driver's placeholders) and
# types where a value needs converting (UTCDateTime, JSON). Executing one costs tens of us of
# SQLAlchemy (1-2 us on the DBAPI cursor), the ORM (building, flushing and expiring objects)
# far more; so the hot paths run these on a Connection, no ORM, and as few as they can.


def statement(
    sql: str,
    *,
    columns: str = "",
    types: Mapping[str, Any] | None = None,
    expanding: str = "",
    **params: Any,
) -> TextClause:
    """text(sql) with the bound parameters named in `params` typed (name=UTCDateTime(), ...)
    and those named in `expanding` (space-separated) taking a list (`x IN :name`).

    A SELECT names its result columns in `columns` (all of them, in order, space-separated; any
    of them typed in `types`, e.g. {"tiers": JSON}): SQLAlchemy then keeps the result's
    metadata with the compiled statement instead of rebuilding it from the cursor on every
    execution (20 us a query).
    """
    clause = text(sql)
    binds = [bindparam(name, type_=t) for name, t in params.items()]
    binds += [bindparam(name, expanding=True) for name in expanding.split()]
    if binds:
        clause = clause.bindparams(*binds)
    if columns:
        types = types or {}
        named = [column(name, types.get(name)) for name in columns.split()]
        return clause.columns(*named)  # type: ignore[return-value]
    return clause


def connection_of(unit: Session | Connection) -> Connection:
    """The Connection of a unit of work: a Session's (its transaction begins) or itself."""
    return unit if isinstance(unit, Connection) else unit.connection()
