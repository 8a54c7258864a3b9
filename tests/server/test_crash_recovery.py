"""A console killed mid-session (SIGKILL, the worker orphaned) and started again on the same
data directory: the worker stops the robot, ends by itself and leaves its ring's rows behind;
the session comes back marked interrupted, its telemetry is stored without a gap through the
kill to the orphaned worker's end (the recorder's unwritten tail recovered from the worker's
file, server.tail_recovery), and the event log's hash chain still verifies."""

from __future__ import annotations

import time
from pathlib import Path

from sqlmodel import Session, select

from bench.console import ConsoleClient, ConsoleProcess, wait_process_gone
from control.telemetry import Flag
from server.db.engine import make_engine
from server.db.events import verify_chain
from server.db.models import EventLog, TreatmentSession
from server.db.telemetry import read_rows, sequence_gaps, stored_rows

ADMIN_PASSWORD = "the admin's long password"
OPERATOR_PASSWORD = "the operator's password"
ORPHAN_AFTER_S = 10.0
"""[s] the orphaned worker ends this long after the server's last heartbeat."""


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
        # Started again at once: the new server waits for the orphan before its own worker
        # (never two workers on one robot), then takes the rows the orphan left.
        console.start()
        assert wait_process_gone(worker_pid, 0.1) is not None, "the orphan outlived the start"
        log = console.log_file.read_text()
        assert f"the orphaned worker {worker_pid} ended" in log, log[-3000:]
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
            assert treatment is not None and treatment.last_seq is not None
            assert sequence_gaps(db, session_id) == []  # first_seq .. last_seq, all stored
            rows = read_rows(db, session_id)
            assert rows["seq"][0] == treatment.first_seq
            assert rows["seq"][-1] == treatment.last_seq
            assert stored_rows(db, session_id) == rows["seq"][-1] - rows["seq"][0] + 1
            # Stored past the kill, to the orphan's end ~10 s after the last heartbeat.
            past_kill_s = float(rows["mono_s"][-1]) - killed_at
            assert ORPHAN_AFTER_S - 1.0 < past_kill_s < ORPHAN_AFTER_S + 2.0, past_kill_s
            alive = rows["flags"] & Flag.SERVER_ALIVE.value != 0
            assert alive[rows["mono_s"] < killed_at - 0.2].all() and not alive[-1]
            kinds = [
                (e.kind, e.treatment_id)
                for e in db.exec(select(EventLog).order_by(EventLog.id))
                if e.kind in ("session.interrupted", "session.tail_recovered")
            ]
            assert kinds == [
                ("session.interrupted", session_id),
                ("session.tail_recovered", session_id),
            ]
            verdict = verify_chain(db)
            assert verdict.ok, verdict.reason
    finally:
        engine.dispose()
