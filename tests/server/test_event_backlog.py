"""server.event_backlog on a real migrated SQLite file whose write lock a second connection
holds: an entry the database refuses is kept, written in order once it can be, says that it
was written late, and the chain stays intact; a full backlog is counted in the chain; what
is never written reaches the server log. The busy timeouts are lowered so that a refused
write does not wait the production 10 s."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import Engine
from sqlmodel import Session, col, select
from support.db import subject_database, write_locked

from server import event_backlog
from server.db import engine as db_engine
from server.db.events import verify_chain
from server.db.models import EventLog
from server.event_backlog import EventBacklog


@pytest.fixture
def database(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[tuple[Engine, Path]]:
    monkeypatch.setattr(db_engine, "SQLITE_BUSY_TIMEOUT_MS", 200)
    monkeypatch.setattr(db_engine, "QUICK_BUSY_TIMEOUT_MS", 20)
    path = tmp_path / "events.db"
    engine, _, _ = subject_database(path)
    try:
        yield engine, path
    finally:
        engine.dispose()


def _entries(engine: Engine) -> list[EventLog]:
    with Session(db_engine.quick(engine)) as db:  # a reader, never behind the lock
        return list(db.exec(select(EventLog).order_by(col(EventLog.id))).all())


def test_an_entry_is_written_at_once_when_the_database_takes_it(database) -> None:
    engine, _ = database
    backlog = EventBacklog(engine)
    assert backlog.log("robot.stop_requested", {"user": "op"}, user_id=1) is True
    assert backlog.pending == 0
    (entry,) = _entries(engine)
    assert (entry.kind, entry.payload, entry.user_id) == (
        "robot.stop_requested",
        {"user": "op"},
        1,
    )


def test_refused_entries_are_kept_and_written_in_order_saying_they_are_late(
    database, monkeypatch: pytest.MonkeyPatch
) -> None:
    engine, path = database
    monkeypatch.setattr(event_backlog, "LATE_S", 0.05)
    backlog = EventBacklog(engine)
    with write_locked(path):
        before = time.monotonic_ns()
        assert backlog.log("robot.stop_requested", {"user": "op"}, fast=True) is False
        assert backlog.log("session.command", {"command": "Finish"}) is False
        assert backlog.pending == 2
        assert _entries(engine) == []  # a reader still reads; nothing half stored
        time.sleep(0.1)
    assert backlog.flush() is True
    assert backlog.pending == 0
    first, second = _entries(engine)
    assert [first.kind, second.kind] == ["robot.stop_requested", "session.command"]
    # the time it happened, not the time it was written
    assert before <= first.t_mono_ns <= second.t_mono_ns < before + 100_000_000
    assert first.payload["user"] == "op" and first.payload["written_late_s"] >= 0.1
    assert first.payload["happened_utc"] < first.t_utc.isoformat()
    with Session(engine) as db:
        assert verify_chain(db).ok


def test_a_fast_log_does_not_wait_for_a_write_under_way(database) -> None:
    engine, path = database
    backlog = EventBacklog(engine)
    with write_locked(path):
        slow = threading.Thread(target=backlog.log, args=("session.command", {"n": 1}))
        slow.start()
        time.sleep(0.05)  # the slow write waits for the lock (0.2 s)
        started = time.monotonic()
        assert backlog.log("robot.stop_requested", {"user": "op"}, fast=True) is False
        assert time.monotonic() - started < 0.1
        slow.join()
    assert backlog.flush() is True
    assert [e.kind for e in _entries(engine)] == ["session.command", "robot.stop_requested"]


def test_a_full_backlog_counts_what_it_could_not_keep(
    database, monkeypatch: pytest.MonkeyPatch
) -> None:
    engine, path = database
    monkeypatch.setattr(event_backlog, "MAX_BACKLOG", 2)
    backlog = EventBacklog(engine)
    with write_locked(path):
        for n in range(5):
            backlog.log("session.command", {"n": n}, fast=True)
        assert backlog.pending == 2
    assert backlog.flush() is True
    entries = _entries(engine)
    assert [(e.kind, e.payload.get("n")) for e in entries] == [
        ("session.command", 0),
        ("session.command", 1),
        ("audit.entries_lost", None),
    ]
    assert entries[-1].payload == {"count": 3}


def test_what_is_never_written_goes_to_the_server_log(
    database, caplog: pytest.LogCaptureFixture
) -> None:
    engine, path = database
    backlog = EventBacklog(engine)
    with write_locked(path), caplog.at_level(logging.ERROR, logger="uvicorn.error"):
        backlog.log("robot.stop_requested", {"user": "op"}, user_id=1, fast=True)
        backlog.close()
    assert "event-log entry never written" in caplog.text
    assert "robot.stop_requested {'user': 'op'} user 1" in caplog.text
