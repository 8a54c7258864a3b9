"""The Alembic migrations and the engine settings, on SQLite and on a real PostgreSQL."""

from __future__ import annotations

from pathlib import Path

import pytest
import sqlalchemy as sa
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlmodel import SQLModel
from support.postgres import database_fixture, postgres_fixture

from control.errors import InvalidInput
from server.db import engine as db_engine
from server.db import models

postgres_cluster = postgres_fixture()
empty_db_url = database_fixture()

TABLES = {
    "users",
    "api_tokens",
    "subjects",
    "registrations",
    "calibrations",
    "targets",
    "treatment_sessions",
    "event_log",
    "event_chain_head",
    "telemetry_chunks",
}


def _tables(url: str) -> set[str]:
    engine = db_engine.make_engine(url)
    try:
        return set(sa.inspect(engine).get_table_names())
    finally:
        engine.dispose()


def _revision(url: str) -> str | None:
    engine = db_engine.make_engine(url)
    try:
        with engine.connect() as connection:
            return MigrationContext.configure(connection).get_current_revision()
    finally:
        engine.dispose()


def _head() -> str | None:
    return ScriptDirectory.from_config(db_engine.alembic_config()).get_current_head()


def test_the_migrations_directory_is_the_repositorys() -> None:
    repository = Path(__file__).resolve().parents[2]
    assert repository / "migrations" == db_engine.MIGRATIONS_DIR
    assert (db_engine.MIGRATIONS_DIR / "env.py").is_file()


def test_upgrade_from_empty_reaches_head_with_every_table(empty_db_url: str) -> None:
    assert _tables(empty_db_url) == set()
    db_engine.migrate(empty_db_url)
    assert _tables(empty_db_url) == TABLES | {"alembic_version"}
    assert _revision(empty_db_url) == _head() is not None


def test_models_match_the_migrations(empty_db_url: str) -> None:
    db_engine.migrate(empty_db_url)
    engine = db_engine.make_engine(empty_db_url)
    try:
        with engine.connect() as connection:
            context = MigrationContext.configure(connection, opts={"compare_type": True})
            assert compare_metadata(context, SQLModel.metadata) == []
    finally:
        engine.dispose()
    assert {table.name for table in SQLModel.metadata.sorted_tables} >= TABLES


def test_migrating_again_changes_nothing(empty_db_url: str) -> None:
    db_engine.migrate(empty_db_url)
    db_engine.migrate(empty_db_url)  # every server start migrates
    assert _tables(empty_db_url) == TABLES | {"alembic_version"}
    assert _revision(empty_db_url) == _head()


def test_downgrade_to_base_leaves_no_tables_and_upgrades_again(empty_db_url: str) -> None:
    db_engine.migrate(empty_db_url)
    db_engine.downgrade(empty_db_url)
    assert _tables(empty_db_url) == {"alembic_version"}  # Alembic keeps its own, emptied
    assert _revision(empty_db_url) is None
    if empty_db_url.startswith("postgresql"):
        engine = db_engine.make_engine(empty_db_url)
        try:
            with engine.connect() as connection:
                functions = connection.exec_driver_sql(
                    "SELECT count(*) FROM pg_proc WHERE proname = 'event_log_append_only'"
                ).scalar_one()
        finally:
            engine.dispose()
        assert functions == 0
    db_engine.migrate(empty_db_url)
    assert _tables(empty_db_url) == TABLES | {"alembic_version"}


def test_the_migration_creates_the_event_chain_genesis(empty_db_url: str) -> None:
    db_engine.migrate(empty_db_url)
    engine = db_engine.make_engine(empty_db_url)
    try:
        with engine.connect() as connection:
            head = connection.execute(sa.select(models.EventChainHead.__table__)).all()
    finally:
        engine.dispose()
    assert [tuple(row) for row in head] == [(1, 0, "0" * 64)]


def test_sqlite_connections_have_wal_foreign_keys_and_a_busy_timeout(tmp_path: Path) -> None:
    engine = db_engine.make_engine(f"sqlite:///{tmp_path / 'settings.db'}")
    try:
        with engine.connect() as connection:

            def pragma(name: str) -> object:
                return connection.exec_driver_sql(f"PRAGMA {name}").scalar_one()

            assert pragma("journal_mode") == "wal"
            assert pragma("foreign_keys") == 1
            assert pragma("busy_timeout") == db_engine.SQLITE_BUSY_TIMEOUT_MS
            assert pragma("synchronous") == 2  # FULL
    finally:
        engine.dispose()


def test_in_memory_sqlite_is_one_shared_database() -> None:
    engine = db_engine.make_engine("sqlite://")
    try:
        SQLModel.metadata.create_all(engine)
        with engine.begin() as connection:
            connection.execute(sa.insert(models.User.__table__).values(name="a", role="admin"))
        with engine.connect() as connection:
            names = connection.execute(sa.select(models.User.__table__.c.name)).scalars().all()
        assert names == ["a"]
    finally:
        engine.dispose()


@pytest.mark.parametrize(
    "url",
    [
        "mysql://user@host/db",
        "postgresql://user@host/db",
        "postgresql+psycopg2://user@host/db",
        "not a url",
        "",
    ],
)
def test_make_engine_refuses_other_databases_and_drivers(url: str) -> None:
    with pytest.raises(InvalidInput, match="database URL"):
        db_engine.make_engine(url)


def test_a_refused_url_does_not_show_its_password() -> None:
    with pytest.raises(InvalidInput) as refused:
        db_engine.make_engine("mysql://user:secret@host/db")
    assert "secret" not in str(refused.value)
    assert "postgresql+psycopg://" in str(refused.value)


def test_downgrade_refuses_an_empty_revision(tmp_path: Path) -> None:
    with pytest.raises(InvalidInput, match="revision"):
        db_engine.downgrade(f"sqlite:///{tmp_path / 'x.db'}", revision=" ")
