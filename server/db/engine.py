"""Database engines and migrations: SQLite (the embedded default) or PostgreSQL.

:func:`make_engine` is the only place an engine is built. SQLite connections get
``foreign_keys=ON``, WAL journaling, ``synchronous=FULL`` (a commit survives a power loss), a
busy timeout, and ``check_same_thread=False`` (the server's threads share the pool). Every
SQLite transaction starts with ``BEGIN IMMEDIATE``: it takes the database's single write lock
when it begins, so two writers queue on the busy timeout instead of one of them failing with
"database is locked" when it upgrades a read to a write (which is what the event log's hash
chain and the recorder need). Readers still read while the writer writes; only transactions
queue. :func:`quick` gives the exception: a deferred transaction with a short busy timeout, for
reads that must not wait behind a writer (authentication). PostgreSQL connects through psycopg 3 (``postgresql+psycopg://``).

JSON columns are written with ``allow_nan=False`` on both: SQLite would store ``NaN``, which
PostgreSQL's JSON type refuses; both refuse it alike.

:func:`migrate` applies the Alembic migrations of ``migrations/`` (the repository's top
level) up to head; :func:`downgrade` undoes them.
"""

from __future__ import annotations

import functools
import json
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

from alembic import command
from alembic.config import Config
from sqlalchemy import Connection, Engine, create_engine, event
from sqlalchemy.engine import URL, make_url
from sqlalchemy.exc import ArgumentError
from sqlalchemy.pool import StaticPool

from control.errors import CoilPilotError, InvalidInput

_log = logging.getLogger(__name__)

MIGRATIONS_DIR = Path(__file__).resolve().parents[2] / "migrations"
"""The Alembic script directory (env.py, versions/) at the repository's top level."""

SQLITE_BUSY_TIMEOUT_MS = 10_000
"""How long a SQLite transaction waits for the write lock before failing [ms]."""
QUICK_BUSY_TIMEOUT_MS = 50
"""How long a :func:`quick` transaction waits for the write lock, once it wants to write."""

SQLITE_DRIVERS = frozenset({"sqlite", "sqlite+pysqlite"})
POSTGRESQL_DRIVERS = frozenset({"postgresql+psycopg"})

_URL_FORMS = "sqlite:///<file>, sqlite:// (in memory) or postgresql+psycopg://<user>@<host>/<db>"

_json_dumps = functools.partial(json.dumps, allow_nan=False)


def parse_url(url: str) -> URL:
    """The SQLAlchemy URL of ``url``, checked to be SQLite or PostgreSQL through psycopg.

    Raises:
        InvalidInput: not a URL, or another database or driver.
    """
    if not isinstance(url, str) or not url.strip():
        raise InvalidInput(f"database URL must be a non-empty string ({_URL_FORMS}), got {url!r}")
    try:
        parsed = make_url(url.strip())
    except ArgumentError:
        raise InvalidInput(f"database URL is not a URL ({_URL_FORMS})") from None
    if parsed.drivername not in SQLITE_DRIVERS | POSTGRESQL_DRIVERS:
        raise InvalidInput(
            f"database URL {parsed.render_as_string(hide_password=True)!r} uses "
            f"{parsed.drivername!r}; allowed: {_URL_FORMS}"
        )
    return parsed


def make_engine(url: str) -> Engine:
    """An engine for ``url`` with the connection settings of the module docstring.

    A SQLite file's directory must exist. ``sqlite://`` (in memory) shares one connection
    between threads (for tests); it has no WAL.

    Raises:
        InvalidInput: ``url`` is not SQLite or ``postgresql+psycopg`` (:func:`parse_url`).
    """
    parsed = parse_url(url)
    if parsed.drivername in POSTGRESQL_DRIVERS:
        return create_engine(parsed, pool_pre_ping=True, json_serializer=_json_dumps)
    in_memory = parsed.database in (None, "", ":memory:") or parsed.query.get("mode") == "memory"
    engine = create_engine(
        parsed,
        connect_args={"check_same_thread": False},
        json_serializer=_json_dumps,
        **({"poolclass": StaticPool} if in_memory else {}),
    )
    event.listen(engine, "connect", functools.partial(_sqlite_connect, wal=not in_memory))
    event.listen(engine, "begin", _sqlite_begin)
    return engine


def _sqlite_connect(dbapi_connection: Any, _record: Any, *, wal: bool) -> None:
    # sqlite3 must not issue its own BEGIN (it would be a deferred one, and the PRAGMAs below
    # are no-ops inside a transaction): _sqlite_begin emits it.
    dbapi_connection.isolation_level = None
    cursor = dbapi_connection.cursor()
    try:
        cursor.execute(f"PRAGMA busy_timeout = {SQLITE_BUSY_TIMEOUT_MS}")
        cursor.execute("PRAGMA foreign_keys = ON")
        if wal:
            mode = cursor.execute("PRAGMA journal_mode = WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                _log.warning("SQLite refused WAL journaling (journal_mode is %s)", mode)
        cursor.execute("PRAGMA synchronous = FULL")
    finally:
        cursor.close()


def quick(engine: Engine) -> Engine:
    """``engine`` for a read that must never wait behind a writer, with at most a best-effort
    write (authentication: every request, STOP and the heartbeat too, must work while another
    program holds the database's write lock). On SQLite its transactions begin deferred (a
    WAL reader never waits) and wait :data:`QUICK_BUSY_TIMEOUT_MS` for the write lock if they
    write, then fail with "database is locked"; on PostgreSQL it changes nothing."""
    return engine.execution_options(coilpilot_quick=True)


def _sqlite_begin(connection: Connection) -> None:
    if connection.get_execution_options().get("coilpilot_quick"):
        connection.exec_driver_sql(f"PRAGMA busy_timeout = {QUICK_BUSY_TIMEOUT_MS}")
        connection.exec_driver_sql("BEGIN")
    else:
        connection.exec_driver_sql(f"PRAGMA busy_timeout = {SQLITE_BUSY_TIMEOUT_MS}")
        connection.exec_driver_sql("BEGIN IMMEDIATE")


def migrate(url: str) -> None:
    """Upgrade the database at ``url`` to the newest migration (creating it from empty).

    Raises:
        InvalidInput: a bad URL.
        CoilPilotError: the migrations directory is missing, or a migration left a foreign key
            pointing nowhere (SQLite).
    """
    _run_alembic(url, lambda config: command.upgrade(config, "head"))


def downgrade(url: str, revision: str = "base") -> None:
    """Undo migrations down to ``revision`` (``"base"``: every table removed).

    Raises:
        InvalidInput: a bad URL or an empty revision.
    """
    if not isinstance(revision, str) or not revision.strip():
        raise InvalidInput(f"revision must be a non-empty string, got {revision!r}")
    _run_alembic(url, lambda config: command.downgrade(config, revision.strip()))


def alembic_config(connection: Connection | None = None) -> Config:
    """The Alembic configuration of ``migrations/``; ``connection``: the one to migrate on
    (a connection not in a transaction; ``migrations/env.py`` begins and commits it).

    Raises:
        CoilPilotError: the migrations directory is missing (an install without the
            repository's ``migrations/``).
    """
    if not (MIGRATIONS_DIR / "env.py").is_file():
        raise CoilPilotError(f"the Alembic migrations are missing: no {MIGRATIONS_DIR / 'env.py'}")
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    if connection is not None:
        config.attributes["connection"] = connection
    return config


def _run_alembic(url: str, action: Callable[[Config], None]) -> None:
    engine = make_engine(url)
    try:
        with engine.connect() as connection:
            action(alembic_config(connection))
    finally:
        engine.dispose()
