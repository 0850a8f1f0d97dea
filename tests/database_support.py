"""Test databases on PostgreSQL: made for a test (empty, or a copy of a template) and dropped after;
and the settings tests open a database with (cheap_settings).

A unique module name: tests/ folders are not packages, so every folder's conftest.py is a module
named conftest. The fixtures built on this are in tests/conftest.py.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import psycopg

from backend.settings import Settings

PG_ADMIN_URL = os.environ.get("LADDER_TEST_PG_ADMIN", "postgresql://postgres@127.0.0.1:5432/test")
_names = itertools.count()


def cheap_settings(data_dir: Path, url: str, **overrides) -> Settings:
    """Settings for tests: a cheap password hash (tests hash many), a fixed secret."""
    values = dict(
        data_dir=data_dir,
        database_url=url,
        secret_key="test-secret-key-" + "x" * 32,
        argon2_time_cost=1,
        argon2_memory_kib=8,
        argon2_parallelism=1,
    )
    values.update(overrides)
    return Settings(**values)


def pg_url(name: str) -> str:
    """The SQLAlchemy URL of the database `name` on the test server."""
    host = PG_ADMIN_URL.split("://", 1)[1].rsplit("/", 1)[0]
    return f"postgresql+psycopg://{host}/{name}"


@contextmanager
def pg_database(prefix: str, template: str | None = None) -> Iterator[str]:
    """A new database named after `prefix` and this process, a copy of `template` if given; its
    name. It is dropped after the block, its connections closed."""
    name = f"{prefix}_{os.getpid()}_{next(_names)}"
    create = f'CREATE DATABASE "{name}"' + (f' TEMPLATE "{template}"' if template else "")
    with psycopg.connect(PG_ADMIN_URL, autocommit=True) as conn:
        conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        conn.execute(create)
    try:
        yield name
    finally:
        with psycopg.connect(PG_ADMIN_URL, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
