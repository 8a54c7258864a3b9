"""Alembic environment of CoilPilot: runs the migrations of versions/ on one connection.

Used by :func:`server.db.engine.migrate` / :func:`~server.db.engine.downgrade` (they pass a
connection in ``config.attributes["connection"]``) and by the ``alembic`` command line for
writing new revisions::

    .venv/bin/alembic -c migrations/alembic.ini -x url=sqlite:////tmp/dev.db upgrade head
    .venv/bin/alembic -c migrations/alembic.ini -x url=sqlite:////tmp/dev.db \
        revision --autogenerate -m "what changed"

All migrations of one run are one transaction (SQLite and PostgreSQL both have
transactional DDL). On SQLite, foreign keys are switched off for the run (the batch
operations of ``render_as_batch`` recreate tables, which a foreign key would cascade into or
refuse) and checked with ``PRAGMA foreign_key_check`` before the commit.
"""

from __future__ import annotations

from logging.config import fileConfig

from alembic import context
from sqlalchemy import Connection
from sqlmodel import SQLModel

import server.db.models  # noqa: F401  (registers the tables on SQLModel.metadata)
from control.errors import CoilPilotError
from server.db.engine import make_engine

config = context.config


def _sqlite_foreign_keys(connection: Connection, enabled: bool) -> None:
    # A PRAGMA inside a transaction is ignored: issued on the driver connection before
    # SQLAlchemy begins one.
    if connection.in_transaction():
        raise CoilPilotError("migrations need a connection that is not in a transaction")
    driver = connection.connection.driver_connection
    if driver is None:
        raise CoilPilotError("the migration's connection is closed")
    driver.execute(f"PRAGMA foreign_keys = {'ON' if enabled else 'OFF'}")


def run_on(connection: Connection) -> None:
    """Run the requested migrations (or autogenerate's comparison) on ``connection``."""
    sqlite = connection.dialect.name == "sqlite"
    if sqlite:
        _sqlite_foreign_keys(connection, enabled=False)
    try:
        with connection.begin():
            context.configure(
                connection=connection,
                target_metadata=SQLModel.metadata,
                render_as_batch=True,
                compare_type=True,
            )
            context.run_migrations()
            if sqlite:
                broken = connection.exec_driver_sql("PRAGMA foreign_key_check").fetchall()
                if broken:
                    raise CoilPilotError(
                        f"the migration left {len(broken)} foreign keys pointing nowhere "
                        f"(table, rowid, parent, key): {broken[:5]}"
                    )
    finally:
        if sqlite:
            _sqlite_foreign_keys(connection, enabled=True)


def main() -> None:
    """Entry point: the caller's connection, or one to ``-x url=...`` (command line)."""
    if context.is_offline_mode():
        raise CoilPilotError("offline (--sql) migrations are not supported: give -x url=...")
    connection = config.attributes.get("connection")
    if connection is not None:
        run_on(connection)
        return
    if config.config_file_name is not None:
        fileConfig(config.config_file_name)
    url = context.get_x_argument(as_dictionary=True).get("url")
    if not url:
        raise CoilPilotError(
            "give the database URL: alembic -c migrations/alembic.ini -x url=<URL> <command>"
        )
    engine = make_engine(url)
    try:
        with engine.connect() as own:
            run_on(own)
    finally:
        engine.dispose()


main()
