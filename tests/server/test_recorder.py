"""The recorder against a real worker (twin, paced) and a real SQLite database: every row of a
treatment session is stored, sequence numbers prove it, and rows outside a session are not."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
from sqlalchemy import Engine, event
from sqlmodel import Session
from support.db import subject_database

from control.link import WorkerLink
from server import backends
from server.db.models import TreatmentSession
from server.db.telemetry import read_rows, sequence_gaps, stored_rows
from server.recorder import Recorder


def _one_session(tmp_path: Path) -> tuple[Engine, int, WorkerLink]:
    """A fresh SQLite database with one treatment session, and a started worker (twin)."""
    engine, user_id, subject_id = subject_database(tmp_path / "rec.db")
    with Session(engine) as db:
        treatment = TreatmentSession(subject_id=subject_id, operator_id=user_id)
        db.add(treatment)
        db.commit()
        assert treatment.id is not None
        treatment_id = treatment.id
    link = WorkerLink(backends.factory(backends.BackendSpec(paced=True)))
    link.start()
    return engine, treatment_id, link


def _all_rows_stored(
    recorder: Recorder, engine: Engine, treatment_id: int, first: int, end: int
) -> None:
    """Nothing lost: every row of ``[first, end)`` (over 2 s of 500 Hz) stored, no gap."""
    assert recorder.stats.lost == 0
    with Session(engine) as db:
        assert stored_rows(db, treatment_id) == end - first > 1000
        assert sequence_gaps(db, treatment_id) == []
    engine.dispose()


def test_every_row_of_a_session_is_stored_and_none_outside_it(tmp_path: Path):
    engine, treatment_id, link = _one_session(tmp_path)
    recorder = Recorder(engine, link, interval_s=0.05, chunk_rows=100)
    try:
        recorder.start()
        time.sleep(0.3)  # rows before the session: read, not stored
        first = recorder.begin(treatment_id)
        time.sleep(1.5)
        end = recorder.end()
        time.sleep(0.3)
    finally:
        recorder.stop()
        link.close()
    stats = recorder.stats
    assert stats.lost == 0 and stats.errors == 0
    assert stats.rows_written == end - first > 600  # ~500 Hz for 1.5 s
    with Session(engine) as db:
        assert stored_rows(db, treatment_id) == end - first
        assert sequence_gaps(db, treatment_id) == []
        rows = read_rows(db, treatment_id)
    np.testing.assert_array_equal(rows["seq"], np.arange(first, end))
    assert np.all(np.diff(rows["t_s"]) > 0)
    engine.dispose()


def test_rows_whose_write_failed_at_the_end_of_a_session_are_written_later_to_it(
    tmp_path: Path, monkeypatch
):
    """A database error while a session ends keeps its rows, tagged with that session, and
    the next flush writes them there (nothing dropped, nothing written to another session)."""
    engine, treatment_id, link = _one_session(tmp_path)
    recorder = Recorder(engine, link, interval_s=0.05, chunk_rows=100, max_latency_s=60.0)
    import server.recorder as recorder_module

    real_write = recorder_module.write_chunk
    failures = {"left": 1}

    def flaky(db, tid, rows):
        if failures["left"]:
            failures["left"] -= 1
            raise OSError("disk I/O error (injected)")
        return real_write(db, tid, rows)

    try:
        recorder.start()
        first = recorder.begin(treatment_id)
        time.sleep(0.5)
        monkeypatch.setattr(recorder_module, "write_chunk", flaky)
        end = recorder.end()  # this flush fails
        assert recorder.stats.errors == 1
        time.sleep(0.3)
    finally:
        recorder.stop()  # the final flush writes the kept rows
        link.close()
    with Session(engine) as db:
        assert stored_rows(db, treatment_id) == end - first
        assert sequence_gaps(db, treatment_id) == []
    engine.dispose()


def test_a_database_locked_by_another_process_delays_rows_but_loses_none(tmp_path: Path):
    """Another process holds SQLite's write lock (BEGIN EXCLUSIVE) for seconds: the
    recorder's writes wait or fail and are retried; every row of the session is stored."""
    engine, treatment_id, link = _one_session(tmp_path)
    recorder = Recorder(engine, link, interval_s=0.05, chunk_rows=100)
    holder = textwrap.dedent(
        f"""
        import sqlite3, sys, time
        db = sqlite3.connect({str(tmp_path / "rec.db")!r}, isolation_level=None)
        db.execute("BEGIN EXCLUSIVE")
        print("locked", flush=True)
        sys.stdin.readline()  # until the test says so
        db.execute("COMMIT")
        """
    )
    try:
        recorder.start()
        first = recorder.begin(treatment_id)
        time.sleep(0.5)
        with subprocess.Popen(
            [sys.executable, "-c", holder],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        ) as locker:
            assert locker.stdin is not None and locker.stdout is not None
            assert locker.stdout.readline().strip() == "locked"
            time.sleep(0.5)  # a write that committed just before the lock is counted
            written_before = recorder.stats.rows_written
            time.sleep(1.5)  # inside the lock: nothing can be written
            assert recorder.stats.rows_written == written_before
            locker.stdin.write("release\n")
            locker.stdin.flush()
            assert locker.wait(10) == 0
        time.sleep(1.0)
        end = recorder.end()
        time.sleep(0.3)
    finally:
        recorder.stop()
        link.close()
    _all_rows_stored(recorder, engine, treatment_id, first, end)


def test_a_full_disk_fails_the_writes_until_space_returns_and_loses_no_row(tmp_path: Path):
    """SQLite's ``max_page_count`` pinned to the file's size makes every write that needs a
    new page fail with SQLITE_FULL ("database or disk is full"), as a full filesystem does;
    the recorder keeps the rows and writes them once the limit is lifted."""
    engine, treatment_id, link = _one_session(tmp_path)
    full = {"on": False}

    @event.listens_for(engine, "checkout")
    def _limit(dbapi_connection, _record, _proxy):  # type: ignore[no-untyped-def]
        cursor = dbapi_connection.cursor()
        pages = cursor.execute("PRAGMA page_count").fetchone()[0]
        cursor.execute(f"PRAGMA max_page_count = {pages if full['on'] else 1_073_741_823}")
        cursor.close()

    recorder = Recorder(engine, link, interval_s=0.05, chunk_rows=100)
    try:
        recorder.start()
        first = recorder.begin(treatment_id)
        time.sleep(0.5)
        engine.dispose()  # pooled connections pick up the limit at their next checkout
        full["on"] = True
        time.sleep(1.5)
        assert recorder.stats.errors > 0
        full["on"] = False
        time.sleep(1.0)
        end = recorder.end()
        time.sleep(0.3)
    finally:
        recorder.stop()
        link.close()
    _all_rows_stored(recorder, engine, treatment_id, first, end)
