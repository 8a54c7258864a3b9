"""A console killed mid-session (SIGKILL, the worker orphaned) and started again on the same
data directory: the worker stops the robot and ends by itself, the session comes back marked
interrupted, its telemetry is stored without a gap up to about a second before the kill, and
the event log's hash chain still verifies."""

from __future__ import annotations

import time
from pathlib import Path

from sqlmodel import Session, select

from bench.console import ConsoleClient, ConsoleProcess, wait_process_gone
from server.db.engine import make_engine
from server.db.events import verify_chain
from server.db.models import EventLog, TreatmentSession
from server.db.telemetry import read_rows, sequence_gaps, stored_rows

ADMIN_PASSWORD = "the admin's long password"
OPERATOR_PASSWORD = "the operator's password"
WORKER_GONE_WITHIN_S = 15.0
"""The orphaned worker stops the robot at 1 s without a server heartbeat and ends at 10 s."""
STORED_UP_TO_S = 1.5
"""The recorder writes at most ~1.2 s behind: what a kill may cost of the tail [s]."""


def test_a_killed_console_restarts_with_the_session_interrupted_and_its_telemetry_intact(
    tmp_path: Path,
):
    console = ConsoleProcess(tmp_path / "data", admin_password=ADMIN_PASSWORD)
    console.start()
    try:
        with ConsoleClient(console.url) as admin:
            admin.login("admin", ADMIN_PASSWORD)
            admin.create_user("op", "operator", OPERATOR_PASSWORD)
        with ConsoleClient(console.url) as operator:  # its heartbeat thread ends with it
            operator.login("op", OPERATOR_PASSWORD)
            session_id = operator.drive_to_contact()
            time.sleep(2.0)  # in force control for a while: the recorder has written chunks
            worker_pid = console.health()["worker"]["pid"]
            assert operator.session(session_id)["state"] == "in_contact"
            killed_at = console.kill()
        took = wait_process_gone(worker_pid, WORKER_GONE_WITHIN_S)
        assert took is not None, f"the orphaned worker {worker_pid} still runs"

        console.start()
        with ConsoleClient(console.url) as operator:
            operator.login("op", OPERATOR_PASSWORD)
            row = operator.session(session_id)
        assert row["interrupted"] is True and row["outcome"] == "interrupted", row
        assert row["first_seq"] is not None and not row["active"]
        assert row["state"] == "in_contact"  # what it was doing when the server died
        assert console.stop() is not None
        assert "controller worker stopped" in console.log_file.read_text()
    finally:
        console.kill()

    engine = make_engine(f"sqlite:///{tmp_path / 'data' / 'coilpilot.db'}")
    try:
        with Session(engine) as db:
            treatment = db.get(TreatmentSession, session_id)
            assert treatment is not None and treatment.last_seq is None
            assert sequence_gaps(db, session_id) == []  # first_seq .. the last stored row
            rows = read_rows(db, session_id)
            assert rows["seq"][0] == treatment.first_seq
            assert stored_rows(db, session_id) == rows["seq"][-1] - rows["seq"][0] + 1
            last_mono_s = float(rows["mono_s"][-1])
            assert 0.0 < killed_at - last_mono_s <= STORED_UP_TO_S, killed_at - last_mono_s
            interrupted = db.exec(
                select(EventLog).where(EventLog.kind == "session.interrupted")
            ).all()
            assert [e.treatment_id for e in interrupted] == [session_id]
            verdict = verify_chain(db)
            assert verdict.ok, verdict.reason
    finally:
        engine.dispose()
