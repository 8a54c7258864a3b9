"""The recorder: every telemetry row of a treatment session, from the worker's ring into the
database, in batches, with proof that none was lost.

A thread drains the ring (control.telemetry via control.link) every ``interval_s`` and keeps
up with it whether or not a session is being recorded, so that the ring never laps it. While
a treatment session is active (:meth:`Recorder.begin` .. :meth:`Recorder.end`) the rows are
written as whole chunks of ``chunk_rows`` (500, 1 s at 500 Hz) consecutive rows as soon as
they have gathered, and whatever is left once its oldest row has waited ``max_latency_s``
(and at the end of a session): fuller chunks compress better (server.db.telemetry,
docs/storage.md). The chunks' sequence numbers let
:func:`server.db.telemetry.sequence_gaps` prove afterwards that every row is there. Rows the
ring overwrote before they were read are counted in :attr:`RecorderStats.lost` and reported
through ``on_loss`` (the server logs them as an event): never silently.

What a crash costs: rows are written at most ``max_latency_s`` (+ ``interval_s``) after they
were produced, so a killed server loses at most that much of the tail; everything before is
in the database, and the next start marks the session interrupted (server.app
``mark_interrupted``).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from sqlalchemy import Engine
from sqlmodel import Session

from control.link import WorkerLink
from server.db.telemetry import write_chunk

_log = logging.getLogger("uvicorn.error")


@dataclass(frozen=True)
class RecorderStats:
    """What the recorder did so far.

    Attributes:
        rows_read: rows taken from the ring.
        rows_written: rows written to the database (of the recorded sessions).
        lost: rows overwritten in the ring before the recorder read them.
        next_seq: the next sequence number it will read.
        treatment_id: the session being recorded, or None.
        errors: database writes that failed (each logged; the rows are kept and retried).
    """

    rows_read: int
    rows_written: int
    lost: int
    next_seq: int
    treatment_id: int | None
    errors: int


class Recorder:
    """Drains the worker's telemetry into the database (module docstring)."""

    def __init__(
        self,
        engine: Engine,
        link: WorkerLink,
        *,
        interval_s: float = 0.2,
        chunk_rows: int = 500,
        max_latency_s: float = 1.0,
        on_loss: Callable[[int, int], None] | None = None,
    ) -> None:
        self._engine, self._link = engine, link
        self._interval_s, self._chunk_rows = interval_s, chunk_rows
        self._max_latency_s = max_latency_s
        self._on_loss = on_loss
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._next_seq = 0
        self._treatment: int | None = None
        # (treatment id, rows, monotonic time they were read): kept until written
        self._pending: list[tuple[int, np.ndarray, float]] = []
        self._rows_read = self._rows_written = self._lost = self._errors = 0

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Start draining from the ring's present end (older rows belong to no session)."""
        ring = self._link.ring
        self._next_seq = 0 if ring is None else ring.published
        self._thread = threading.Thread(target=self._run, name="coilpilot-recorder", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Drain and write what is left, then stop the thread. Safe to call twice."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(10.0)
            self._thread = None
        self._drain()
        self._flush()

    # ------------------------------------------------------------------ sessions

    def begin(self, treatment_id: int) -> int:
        """Record every row from now on as ``treatment_id``'s; returns the first seq."""
        with self._lock:
            self._drain_locked()
            self._flush_locked()
            self._treatment = treatment_id
            return self._next_seq

    def end(self) -> int:
        """Stop recording after writing everything read so far; returns the last seq + 1."""
        with self._lock:
            self._drain_locked()
            self._flush_locked()
            self._treatment = None
            return self._next_seq

    @property
    def stats(self) -> RecorderStats:
        """The counters (a consistent snapshot)."""
        with self._lock:
            return RecorderStats(
                self._rows_read,
                self._rows_written,
                self._lost,
                self._next_seq,
                self._treatment,
                self._errors,
            )

    # ------------------------------------------------------------------ the thread

    def _run(self) -> None:
        while not self._stop.wait(self._interval_s):
            try:
                self._drain()
                with self._lock:
                    if not self._pending:
                        continue
                    oldest = min(read_at for _, _, read_at in self._pending)
                    if time.monotonic() - oldest >= self._max_latency_s:
                        self._flush_locked()  # everything: the latency bound
                    elif sum(len(part) for _, part, _ in self._pending) >= self._chunk_rows:
                        self._flush_locked(full_chunks_only=True)
            except Exception:  # a recorder that dies silently would lose a session
                _log.exception("recorder cycle failed; retrying")

    def _drain(self) -> None:
        with self._lock:
            self._drain_locked()

    def _flush(self) -> None:
        with self._lock:
            self._flush_locked()

    def _drain_locked(self) -> None:
        ring = self._link.ring
        if ring is None:
            return
        read = ring.read_since(self._next_seq)
        if read.lost:
            self._lost += read.lost
            _log.error(
                "recorder: %d telemetry rows overwritten before they were read (from seq %d)",
                read.lost,
                self._next_seq,
            )
            if self._on_loss is not None:
                self._on_loss(self._next_seq, read.lost)
        self._next_seq = read.next_seq
        self._rows_read += len(read.rows)
        if self._treatment is not None and len(read.rows):
            self._pending.append((self._treatment, read.rows, time.monotonic()))

    def _flush_locked(self, *, full_chunks_only: bool = False) -> None:
        """Write the pending rows, each to the session it was read for; rows whose write
        failed stay pending (with their session) and are retried, even after :meth:`end`.

        ``full_chunks_only``: write whole chunks of ``chunk_rows`` and keep the rest for the
        next flush (fuller chunks compress better, docs/storage.md); the latency bound
        forces the rest out ``max_latency_s`` after it was read.
        """
        kept: list[tuple[int, np.ndarray, float]] = []
        for treatment_id in dict.fromkeys(t for t, _, _ in self._pending):
            parts = [(rows, at) for t, rows, at in self._pending if t == treatment_id]
            rows = np.concatenate([part for part, _ in parts])
            count = len(rows)
            if full_chunks_only:
                count -= count % self._chunk_rows
            if count and not self._write(treatment_id, rows[:count]):
                count = 0
            if count < len(rows):  # the rest keeps the read time of the oldest part in it
                offset, oldest = 0, parts[-1][1]
                for part, at in parts:
                    if offset + len(part) > count:
                        oldest = at
                        break
                    offset += len(part)
                kept.append((treatment_id, rows[count:], oldest))
        self._pending = kept

    def _write(self, treatment_id: int, rows: np.ndarray) -> bool:
        # A gap (rows lost in the ring) splits chunks: each chunk is consecutive.
        breaks = np.flatnonzero(np.diff(rows["seq"]) != 1) + 1
        try:
            with Session(self._engine) as db:
                for part in np.split(rows, breaks):
                    for start in range(0, len(part), self._chunk_rows):
                        write_chunk(db, treatment_id, part[start : start + self._chunk_rows])
                db.commit()
        except Exception:
            self._errors += 1
            _log.exception("recorder: writing %d rows failed; kept for the next try", len(rows))
            return False
        self._rows_written += len(rows)
        return True
