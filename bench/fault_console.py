"""Fault-table rows that need the whole console (``bench faults``; the columns are described
in :mod:`bench.faults`): ``coilpilot serve`` on the twin in its own process
(:class:`bench.console.ConsoleProcess`), driven over HTTP like a browser, with its SQLite
database read afterwards to count what was stored.

* ``server killed with SIGKILL mid-session``: in contact, the server process is killed. The
  orphaned worker must stop the robot (1 s without the server's heartbeat), end, and leave
  its ring's rows behind (control.tail); the console started again must show the session
  interrupted with its telemetry gap-free through the kill (the recorder's unwritten tail
  recovered from the orphan's file, server.tail_recovery). ``time_to_safe_s`` is the time
  until the orphaned worker has ended (it stops the robot first); ``samples_lost`` counts
  the rows missing inside the stored range plus the cycles between the last stored row and
  the kill (none when the tail was recovered).
* ``database locked by another process for 3 s``: in contact, another process holds SQLite's
  write lock (``BEGIN EXCLUSIVE``); the session must go on and, once it is finished, every row
  be stored.
* ``disk full for the database``: the data directory is a small filesystem of its own (a
  tmpfs of :data:`SMALL_FS_BYTES`, mounted for the row: needs root, else the row says "not
  injected"). In contact, SQLite's write-ahead log is checkpointed and truncated by another
  connection (so that the next writes need new space), and the filesystem is then filled to
  its last byte for :data:`FULL_S`; the session must go on, the recorder keep the rows and
  retry, and, once the filler is gone and the session finished, every row be stored (the
  event log's retry: tests/server/test_treatment_events.py). ``time_to_safe_s`` is 0
  (nothing to make safe: the robot never depends on the database).
* ``browser disconnect during the approach``: the operator's console stops its heartbeat
  right after confirming the plan; the approach must be held (heartbeat older than 1 s).
  ``time_to_safe_s`` is wall time from the last heartbeat to the stored ``hold`` state.

Wall times; ``max_fc_n`` is the highest stored contact force after the fault (n/a when none
was stored after it).
"""

from __future__ import annotations

import errno
import math
import sqlite3
import subprocess
import sys
import tempfile
import textwrap
import time
from collections.abc import Callable, Iterator
from contextlib import closing, contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bench.console import ConsoleClient, ConsoleProcess, wait_process_gone
from bench.faults import Row
from control.robot.protocol import CONTROL_PERIOD_S
from server.db.engine import make_engine

ADMIN_PASSWORD = "the fault bench's admin password"
WORKER_GONE_WITHIN_S = 20.0
"""The orphaned worker stops the robot at 1 s without a server heartbeat and ends at 10 s."""
LOCK_S = 3.0
FULL_S = 3.0
"""[s] how long the data directory's filesystem stays full."""
SMALL_FS_BYTES = 64 << 20
"""The data directory's filesystem for the disk-full row (a tmpfs): the console's database
of one short session fits with room to spare, so that the filler, not the session, fills it."""


@dataclass(frozen=True)
class ConsoleCase:
    """A fault on the whole console (module docstring)."""

    fault: str
    expected: str
    run: Callable[[Path], Row]


def _stored(data_dir: Path, session_id: int, after_mono_s: float) -> tuple[int, int, float, float]:
    """(sequence gaps, rows stored, last stored monotonic time [s], highest stored contact
    force after ``after_mono_s`` [N] or NaN)."""
    from sqlmodel import Session  # noqa: PLC0415 (the bench needs the database only here)

    from server.db.telemetry import read_rows, sequence_gaps, stored_rows  # noqa: PLC0415

    engine = make_engine(f"sqlite:///{data_dir / 'coilpilot.db'}")
    try:
        with Session(engine) as db:
            gaps = sequence_gaps(db, session_id)
            stored = stored_rows(db, session_id)
            rows = read_rows(db, session_id)
    finally:
        engine.dispose()
    missing = sum(end - start + 1 for start, end in gaps)
    last = float(rows["mono_s"][-1]) if len(rows) else math.nan
    after = rows[rows["mono_s"] >= after_mono_s] if len(rows) else rows
    force = after["force_meas_n"] if len(after) else np.zeros(0)
    max_fc = float(np.nanmax(force)) if np.any(np.isfinite(force)) else math.nan
    return missing, stored, last, max_fc


def _server_kill(data_dir: Path) -> Row:
    case = _case(_server_kill)
    console = ConsoleProcess(data_dir, admin_password=ADMIN_PASSWORD)
    console.start()
    try:
        with ConsoleClient(console.url) as operator:
            operator.login("admin", ADMIN_PASSWORD)
            session_id = operator.drive_to_contact()
            time.sleep(2.0)
            worker_pid = console.health()["worker"]["pid"]
            killed_at = console.kill()
        took = wait_process_gone(worker_pid, WORKER_GONE_WITHIN_S)
        console.start()
        with ConsoleClient(console.url) as operator:
            operator.login("admin", ADMIN_PASSWORD)
            row = operator.session(session_id)
        console.stop()
    finally:
        console.kill()
    missing, _, last, max_fc = _stored(data_dir, session_id, killed_at)
    tail = max(0, round((killed_at - last) / CONTROL_PERIOD_S) - 1) if math.isfinite(last) else 0
    interrupted = row["outcome"] == "interrupted"
    stored_to = (
        f"stored to {last - killed_at:.2f} s after the kill (the orphan's tail recovered)"
        if last >= killed_at
        else f"the last {killed_at - last:.2f} s before the kill never written"
    )
    reaction = (
        f"orphaned worker {'ended' if took is not None else 'still running'}"
        f"{f' after {took:.1f} s' if took is not None else ''}; restarted: session "
        f"{row['outcome']}; {missing} rows missing inside the stored range, {stored_to}"
    )
    return Row(
        case.fault,
        case.expected,
        reaction,
        took,
        max_fc,
        missing + tail,
        took is not None and interrupted and missing + tail == 0,
        str(row["state"]),
    )


_HOLDER = textwrap.dedent(
    """
    import sqlite3, sys, time
    db = sqlite3.connect(sys.argv[1], isolation_level=None, timeout=30)
    db.execute("BEGIN EXCLUSIVE")
    print("locked", flush=True)
    time.sleep(float(sys.argv[2]))
    db.execute("COMMIT")
    """
)


def _database_locked(data_dir: Path) -> Row:
    case = _case(_database_locked)
    console = ConsoleProcess(data_dir, admin_password=ADMIN_PASSWORD)
    with console, ConsoleClient(console.url) as operator:
        operator.login("admin", ADMIN_PASSWORD)
        session_id = operator.drive_to_contact()
        time.sleep(1.0)
        onset = time.monotonic()
        with subprocess.Popen(
            [sys.executable, "-c", _HOLDER, str(data_dir / "coilpilot.db"), str(LOCK_S)],
            stdout=subprocess.PIPE,
            text=True,
        ) as holder:
            assert holder.stdout is not None
            locked = holder.stdout.readline().strip() == "locked"
            holder.wait(LOCK_S + 30.0)
        time.sleep(1.0)
        state = operator.session(session_id)["state"]
        recorder = console.health()["recorder"]
        operator.call("finish", "POST", f"/api/v1/sessions/{session_id}/finish")
        final = operator.wait_state(session_id, {"done", "fault"}, 30.0)
        operator.wait_outcome(session_id)
    missing, stored, _, max_fc = _stored(data_dir, session_id, onset)
    reaction = (
        f"{'lock held' if locked else 'the lock was never taken'} {LOCK_S:g} s; session "
        f"{state} during it, then {final}; recorder: {recorder['write_errors']} failed "
        f"writes retried, {recorder['rows_lost']} lost; {stored} rows stored, "
        f"{missing} missing"
    )
    ok = locked and state == "in_contact" and final == "done" and missing == 0
    lost = missing + int(recorder["rows_lost"])
    return Row(case.fault, case.expected, reaction, 0.0, max_fc, lost, ok and lost == 0, final)


@contextmanager
def _small_filesystem(path: Path, size: int) -> Iterator[str | None]:
    """Mount a tmpfs of ``size`` bytes at ``path`` for the block; yields None, or why it could
    not be mounted (it needs root)."""
    path.mkdir(parents=True, exist_ok=True)
    mount = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size},mode=0700", "tmpfs", str(path)],
        capture_output=True,
        text=True,
        check=False,
    )
    if mount.returncode != 0:
        yield f"mount -t tmpfs failed ({mount.stderr.strip() or mount.returncode})"
        return
    try:
        yield None
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True, check=False)


def _fill(directory: Path) -> tuple[Path, int]:
    """Write a filler file in ``directory`` until its filesystem has no byte left; returns
    the file and the bytes written."""
    filler, written = directory / "filler", 0
    with open(filler, "wb", buffering=0) as out:
        for block in (1 << 20, 1 << 12, 1):
            chunk = bytes(block)
            try:
                while True:
                    written += out.write(chunk)
            except OSError as exc:
                if exc.errno != errno.ENOSPC:
                    raise
    return filler, written


def _truncate_wal(database: Path) -> tuple[int, int, int]:
    """Checkpoint the database and truncate its write-ahead log from another connection (it
    waits for the console's writers); SQLite's ``(busy, log pages, checkpointed)``."""
    with closing(sqlite3.connect(database, timeout=30)) as db:
        busy, log, done = db.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchone()
    return int(busy), int(log), int(done)


def _disk_full(data_dir: Path) -> Row:
    case = _case(_disk_full)
    with _small_filesystem(data_dir, SMALL_FS_BYTES) as refused:
        if refused is not None:
            reaction = f"not injected: the data directory needs a small filesystem; {refused}"
            return Row(case.fault, case.expected, reaction, None, math.nan, 0, False, "n/a",
                       injected=False)  # fmt: skip
        console = ConsoleProcess(
            data_dir, admin_password=ADMIN_PASSWORD, log_dir=data_dir.parent / "logs"
        )
        with console, ConsoleClient(console.url) as operator:
            operator.login("admin", ADMIN_PASSWORD)
            session_id = operator.drive_to_contact()
            time.sleep(1.0)
            before = console.health()["recorder"]["write_errors"]
            onset = time.monotonic()
            busy, _, _ = _truncate_wal(data_dir / "coilpilot.db")
            filler, filled = _fill(data_dir)
            time.sleep(FULL_S)
            state = operator.session(session_id)["state"]
            failed = console.health()["recorder"]["write_errors"] - before
            filler.unlink()
            time.sleep(1.5)  # the recorder's retry and its latency bound
            recorder = console.health()["recorder"]
            operator.call("finish", "POST", f"/api/v1/sessions/{session_id}/finish")
            final = operator.wait_state(session_id, {"done", "fault"}, 30.0)
            operator.wait_outcome(session_id)
        missing, stored, _, max_fc = _stored(data_dir, session_id, onset)
    injected = failed > 0
    reaction = (
        f"filesystem full {FULL_S:g} s ({filled / 2**20:.1f} MiB filler, WAL truncated"
        f"{'' if busy == 0 else ' (checkpoint busy)'}); session {state} during it, then "
        f"{final}; recorder: {failed} failed writes retried, {recorder['rows_lost']} lost; "
        f"{stored} rows stored, {missing} missing"
    )
    if not injected:
        reaction = f"not injected: no write failed while the filesystem was full; {reaction}"
    ok = injected and state == "in_contact" and final == "done" and missing == 0
    lost = missing + int(recorder["rows_lost"])
    return Row(case.fault, case.expected, reaction, 0.0, max_fc, lost, ok and lost == 0, final,
               injected=injected)  # fmt: skip


def _browser_gone(data_dir: Path) -> Row:
    case = _case(_browser_gone)
    console = ConsoleProcess(data_dir, admin_password=ADMIN_PASSWORD)
    with console, ConsoleClient(console.url) as operator:
        operator.login("admin", ADMIN_PASSWORD)
        sid = operator.start_session("FAULT-BROWSER")
        operator.stop_heartbeat()
        silent_at = time.monotonic()
        held_after: float | None = None
        state = operator.session(sid)["state"]
        while time.monotonic() < silent_at + 10.0:
            state = operator.session(sid)["state"]
            if state == "hold":
                held_after = time.monotonic() - silent_at
                break
            if state in ("fault", "done", "in_contact"):
                break
            time.sleep(0.02)
        operator.take_lock()  # back, to end the session
        operator.call("abort", "POST", f"/api/v1/sessions/{sid}/abort", json={})
        operator.wait_outcome(sid)
    missing, _, _, max_fc = _stored(data_dir, sid, silent_at)
    reaction = (
        f"held {held_after:.2f} s after the last heartbeat"
        if held_after is not None
        else f"not held: {state}"
    ) + f"; {missing} rows missing"
    return Row(
        case.fault,
        case.expected,
        reaction,
        held_after,
        max_fc,
        missing,
        held_after is not None and missing == 0,
        state,
    )


CASES: tuple[ConsoleCase, ...] = (
    ConsoleCase(
        "server killed with SIGKILL mid-session",
        "the orphaned worker stops the robot (1 s) and ends; restarted, the session is "
        "interrupted with its telemetry",
        _server_kill,
    ),
    ConsoleCase(
        f"database locked by another process for {LOCK_S:g} s",
        "the session goes on; the recorder retries; every row stored",
        _database_locked,
    ),
    ConsoleCase(
        "disk full for the database",
        "the session goes on; the recorder keeps the rows and retries; once there is space "
        "again every row is stored",
        _disk_full,
    ),
    ConsoleCase(
        "browser disconnect during the approach",
        "the approach is held (heartbeat older than 1 s); resume needs a fresh heartbeat",
        _browser_gone,
    ),
)


def _case(run: Callable[[Path], Row]) -> ConsoleCase:
    """The case whose row ``run`` measures."""
    return next(case for case in CASES if case.run is run)


def run_case(case: ConsoleCase) -> Row:
    """Run ``case`` on a console of its own in a temporary data directory."""
    with tempfile.TemporaryDirectory(prefix="coilpilot-fault-") as tmp:
        return case.run(Path(tmp) / "data")
