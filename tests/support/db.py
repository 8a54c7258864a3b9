"""A migrated SQLite database with one operator and one subject, for tests that store
sessions, telemetry or events without starting a console; and another program holding a
SQLite file's write lock."""

from __future__ import annotations

import sqlite3
from collections.abc import Iterator
from contextlib import closing, contextmanager
from pathlib import Path

from sqlalchemy import Engine
from sqlmodel import Session

from server.db.engine import make_engine, migrate
from server.db.models import Subject, User


def subject_database(path: Path, code: str = "S01") -> tuple[Engine, int, int]:
    """Migrate a SQLite file at ``path`` and add the operator ``op`` and the subject ``code``;
    returns the engine and the user's and the subject's ids (the caller disposes the engine)."""
    url = f"sqlite:///{path}"
    migrate(url)
    engine = make_engine(url)
    with Session(engine) as db:
        user = User(name="op", role="operator")
        db.add(user)
        db.commit()
        assert user.id is not None
        subject = Subject(code=code, created_by=user.id)
        db.add(subject)
        db.commit()
        assert subject.id is not None
        return engine, user.id, subject.id


@contextmanager
def write_locked(path: Path) -> Iterator[None]:
    """Another connection (as another program would) holds the write lock of the SQLite file
    at ``path`` for the block."""
    with closing(sqlite3.connect(path, isolation_level=None, timeout=30)) as holder:
        holder.execute("BEGIN EXCLUSIVE")
        try:
            yield
        finally:
            holder.execute("COMMIT")
