"""The server's own audit-log entries, kept until the database takes them.

The session runner logs what operators do (a plan asked for, a command, STOP) and what it
does by itself (an unwatched approach held) into the hash-chained event log
(:mod:`server.db.events`). Each of those has already happened on the robot when it is logged,
so a database that refuses the write (locked by another program past its busy timeout, its
disk full) must neither turn the action into an error for the operator nor lose the entry.

:class:`EventBacklog` appends each entry to an in-memory backlog and writes the whole backlog,
oldest first, in one transaction: at once, and again from the session event pump until it
succeeds. An entry keeps the monotonic time at which it happened (review places it on the
session's timeline by that time); one written a second or more late also carries
``written_late_s`` and ``happened_utc``, so the chain says that it was written late. The
backlog holds at most :data:`MAX_BACKLOG` entries (it grows only while the database refuses
every write); past that the newest are counted, and the count is logged as
``audit.entries_lost`` with the backlog once the database takes writes again. What is still
unwritten when the server stops is written to the server log, entry by entry.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import Engine
from sqlalchemy.exc import SQLAlchemyError
from sqlmodel import Session

from server.db.engine import quick
from server.db.events import append_event
from server.db.models import utc_now

_log = logging.getLogger("uvicorn.error")

MAX_BACKLOG = 10_000
"""Entries kept while the database refuses writes (a STOP a second for almost three hours)."""
LATE_S = 1.0
"""An entry written this much after it happened [s] says so (``written_late_s``)."""


@dataclass(frozen=True)
class _Entry:
    kind: str
    payload: dict[str, Any]
    user_id: int | None
    treatment_id: int | None
    t_mono_ns: int
    t_utc: datetime


class EventBacklog:
    """Audit-log entries written now or, if the database refuses, later (module docstring).

    Thread-safe: the request threads and the session event pump share one backlog; entries
    reach the chain in the order they were logged.
    """

    def __init__(self, engine: Engine) -> None:
        self._engine = engine
        self._entries: deque[_Entry] = deque()
        self._lost = 0
        self._lock = threading.Lock()  # the backlog itself, held briefly
        self._writing = threading.Lock()  # one write at a time, held while the database waits

    @property
    def pending(self) -> int:
        """Entries not yet written."""
        with self._lock:
            return len(self._entries)

    def log(
        self,
        kind: str,
        payload: dict[str, Any],
        *,
        user_id: int | None = None,
        treatment_id: int | None = None,
        fast: bool = False,
    ) -> bool:
        """Add one entry and write the backlog; True when everything is written now.

        Args:
            kind, payload, user_id, treatment_id: as :func:`server.db.events.append_event`.
            fast: wait only briefly for the database's write lock (``server.db.engine.quick``):
                for STOP, whose reply must not wait behind another program's lock; the pump
                writes the entry later if that was not enough.

        Never raises for a database failure (it is logged, and the entry kept).
        """
        entry = _Entry(kind, payload, user_id, treatment_id, time.monotonic_ns(), utc_now())
        with self._lock:
            if len(self._entries) >= MAX_BACKLOG:
                self._lost += 1
                _log.error("event log backlog full: %s not kept (%s)", kind, payload)
                return False
            self._entries.append(entry)
        return self.flush(fast=fast)

    def flush(self, *, fast: bool = False) -> bool:
        """Write the backlog in one transaction; True when nothing is left unwritten.

        ``fast``: do not wait for a write already under way in another thread (it may wait
        for the database's lock for seconds), and wait only briefly for the database.
        """
        if not self._writing.acquire(blocking=not fast):
            return False
        try:
            with self._lock:
                pending, lost = list(self._entries), self._lost
            if not pending and not lost:
                return True
            try:
                with Session(quick(self._engine) if fast else self._engine) as db:
                    for entry in pending:
                        append_event(
                            db,
                            kind=entry.kind,
                            payload=_as_written(entry),
                            user_id=entry.user_id,
                            treatment_id=entry.treatment_id,
                            t_mono_ns=entry.t_mono_ns,
                        )
                    if lost:
                        append_event(db, kind="audit.entries_lost", payload={"count": lost})
                    db.commit()
            except SQLAlchemyError as exc:
                _log.error(
                    "%d event-log entries not written yet (kept, written when the database "
                    "takes writes again): %s",
                    len(pending),
                    exc,
                )
                return False
            with self._lock:
                for _ in pending:
                    self._entries.popleft()
                self._lost -= lost
                return not self._entries and not self._lost
        finally:
            self._writing.release()

    def close(self) -> None:
        """Write what is left; what still cannot be written goes to the server log."""
        if self.flush():
            return
        with self._lock:
            for entry in self._entries:
                _log.error(
                    "event-log entry never written (the database refused it): %s %s user %s "
                    "session %s at %s",
                    entry.kind,
                    entry.payload,
                    entry.user_id,
                    entry.treatment_id,
                    entry.t_utc.isoformat(),
                )
            if self._lost:
                _log.error("%d more event-log entries were not kept", self._lost)


def _as_written(entry: _Entry) -> dict[str, Any]:
    late_s = (time.monotonic_ns() - entry.t_mono_ns) / 1e9
    if late_s < LATE_S:
        return entry.payload
    return {
        **entry.payload,
        "written_late_s": round(late_s, 3),
        "happened_utc": entry.t_utc.isoformat(timespec="microseconds"),
    }
