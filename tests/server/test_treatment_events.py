"""server/treatments.py's event pump on a real SQLite database: a worker event whose write
fails (the database locked past its busy timeout, a full disk) is written on the next pump
cycle, never skipped, and never twice."""

from __future__ import annotations

import sqlite3
from pathlib import Path
from typing import Any, cast

import numpy as np
import pytest
from sqlmodel import Session, select

from control.ipc import EventKind, WorkerEvent
from control.link import WorkerLink
from server.control_lock import ControlLock
from server.db import engine as db_engine
from server.db.engine import make_engine, migrate
from server.db.events import verify_chain
from server.db.models import EventLog
from server.installation import Installation
from server.recorder import Recorder
from server.treatments import TreatmentRunner


class _Events:
    """The one part of WorkerLink the pump reads: its numbered event history."""

    def __init__(self) -> None:
        self.history: list[WorkerEvent] = []

    def events_since(self, seq: int) -> tuple[list[tuple[int, WorkerEvent]], int]:
        return [(n, e) for n, e in enumerate(self.history) if n >= seq], len(self.history)


def _robot_event(n: int) -> WorkerEvent:
    return WorkerEvent(EventKind.ROBOT, float(n), n, f"robot: event {n}", {"n": n})


@pytest.fixture
def runner(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setattr(db_engine, "SQLITE_BUSY_TIMEOUT_MS", 200)  # a lock fails in 0.2 s
    url = f"sqlite:///{tmp_path / 'events.db'}"
    migrate(url)
    engine = make_engine(url)
    events = _Events()
    link = cast(WorkerLink, events)
    installation = Installation(np.eye(4), np.eye(4), np.zeros(3))
    recorder = cast(Recorder, None)  # the pump never records telemetry
    yield TreatmentRunner(engine, link, recorder, ControlLock(), installation), events, engine
    engine.dispose()


def _logged(engine: Any) -> list[str]:
    with Session(engine) as db:
        rows = db.exec(select(EventLog).where(EventLog.kind == "robot.state").order_by(EventLog.id))
        return [row.payload["message"] for row in rows]


def test_events_whose_write_failed_are_written_on_the_next_cycle_once(runner, tmp_path):
    pump, events, engine = runner
    events.history.append(_robot_event(1))
    pump._follow()
    # Another process holds SQLite's write lock past the engine's busy timeout.
    holder = sqlite3.connect(tmp_path / "events.db", isolation_level=None, timeout=30)
    holder.execute("BEGIN EXCLUSIVE")
    events.history.extend([_robot_event(2), _robot_event(3)])
    with pytest.raises(Exception, match="locked"):
        pump._follow()
    holder.execute("COMMIT")
    holder.close()
    pump._follow()
    pump._follow()  # nothing new: nothing written again
    assert _logged(engine) == ["robot: event 1", "robot: event 2", "robot: event 3"]
    with Session(engine) as db:
        assert verify_chain(db).ok


def test_events_the_links_history_dropped_before_logging_are_counted_in_the_log(runner):
    pump, events, engine = runner
    events.history.extend(_robot_event(n) for n in range(5))
    pump._follow()
    events.history.extend(_robot_event(n) for n in range(5, 10))
    dropped = events.events_since
    events.events_since = lambda seq: ([e for e in dropped(seq)[0] if e[0] >= 8], 10)
    pump._follow()  # events 5, 6 and 7 fell out of the history
    assert _logged(engine)[-2:] == ["robot: event 8", "robot: event 9"]
    with Session(engine) as db:
        (lost,) = db.exec(select(EventLog).where(EventLog.kind == "worker.events_lost"))
        assert lost.payload == {"count": 3, "from_seq": 5}
        assert verify_chain(db).ok
