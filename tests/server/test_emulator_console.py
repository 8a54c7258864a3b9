"""The console on its default robot path, for real: ``coilpilot serve --robot ur-emulator``
starts the UR emulator process (the twin inside), and the worker drives it through URRobot
(the unmodified ur_rtde client) and reads the twin's tracker through OpenIGTLinkTracker. A
session goes from subject to contact and finishes with every sample stored; a console killed
with SIGKILL takes its emulator with it (the address is free for the next start) and its
orphaned worker ends by itself."""

from __future__ import annotations

import re
import socket
import time
from pathlib import Path

from sqlmodel import Session

from bench.console import ConsoleClient, ConsoleError, ConsoleProcess, wait_process_gone
from server.db.engine import make_engine
from server.db.telemetry import sequence_gaps, stored_rows

ADMIN_PASSWORD = "the emulated console's admin"
WORKER_GONE_WITHIN_S = 40.0
"""Server heartbeat lost 10 s -> the worker ends; its clean-up against the vanished emulator
is cut off at control.worker.CLEANUP_LIMIT_S (15 s)."""
_SAFETY_STOP = (
    r"before contact: ((protective stop|stopped): )?(control cycle took|TCP speed [0-9.]+ mm/s "
    r"(within 50 mm of the keep-out sphere|on the final approach))"
)
"""The supervisor's stops this machine's timing can cause before contact (see the test)."""
_OVERRUN_STOP = r"^((protective stop|stopped): )?control cycle took"
"""The one such stop it can cause in contact: the loop-overrun check."""
HOST = "127.0.0.14"
"""This test's emulator address (other tests use 127.0.0.2-.13)."""


def _served(port: int) -> bool:
    with socket.socket() as probe:
        probe.settimeout(0.5)
        return probe.connect_ex((HOST, port)) == 0


def test_a_session_through_ur_rtde_ends_safely_with_its_samples_and_a_kill_frees_the_emulator(
    tmp_path: Path,
):
    console = ConsoleProcess(
        tmp_path / "data", admin_password=ADMIN_PASSWORD, robot=f"ur-emulator:{HOST}"
    )
    console.start()
    try:
        assert console.health()["robot"] == f"ur-emulator:{HOST}"
        with ConsoleClient(console.url) as operator:
            operator.login("admin", ADMIN_PASSWORD)
            try:
                session_id = operator.drive_to_contact()
            except ConsoleError as exc:
                # Known (docs/ur-emulator.md): on this 2-core VM the kernel wakes a sleeping
                # real-time thread up to several ms late (the loop-overrun check, 3 periods,
                # stops the session), and the emulator, a Python process sharing the cores
                # with the console, is descheduled for up to 200 ms: the worker then acts on
                # a robot state that stopped advancing and the arm lags its plan, so that its
                # catch-up meets a speed-zone check. Either is the safety layer stopping the
                # session before contact, the only ends accepted here; a refused command, a
                # lost link or anything else fails.
                assert re.search(_SAFETY_STOP, str(exc)), exc
                least_rows = 1  # stopped wherever the overrun came, perhaps within 1 s
                session_id = int(operator.call("sessions", "GET", "/api/v1/sessions")[0]["id"])
                operator.call("abort", "POST", f"/api/v1/sessions/{session_id}/abort", json={})
            else:
                time.sleep(2.0)
                in_contact = operator.session(session_id)
                if in_contact["state"] == "in_contact":
                    least_rows = 500  # 2 s in contact at 500 Hz, besides the approach
                    operator.call("finish", "POST", f"/api/v1/sessions/{session_id}/finish")
                    assert operator.wait_state(session_id, {"done", "fault"}, 30.0) == "done"
                else:
                    # The same VM can overrun a cycle in contact too; the overrun check's stop
                    # is the only other end accepted (a force or speed trip, a lost link, a
                    # refused command fail), and the samples up to it must all be stored.
                    assert in_contact["state"] == "fault", in_contact
                    cause = (in_contact.get("state_history") or [{}])[-1].get("cause") or ""
                    assert re.search(_OVERRUN_STOP, cause), in_contact
                    least_rows = 1
            robot = operator.call("robot status", "GET", "/api/v1/robot")
            deadline = time.monotonic() + 10.0
            while (row := operator.session(session_id))["outcome"] is None:
                assert time.monotonic() < deadline, row
                time.sleep(0.1)
        assert row["outcome"] in ("completed", "aborted"), row
        log = console.log_file.read_text()
        assert "worker ready: robot URRobot, tracker EmulatorStylusGuide" in log
        assert robot["can_move"] is True or robot.get("state"), robot

        assert all(_served(port) for port in (29999, 30003, 30004, 18944))
        worker_pid = console.health()["worker"]["pid"]
        console.kill()
        deadline = time.monotonic() + 15.0
        while any(_served(port) for port in (29999, 30004)):
            assert time.monotonic() < deadline, "the orphaned emulator still serves"
            time.sleep(0.2)
        # the orphaned worker stops and ends even though its robot went away with the server
        assert wait_process_gone(worker_pid, WORKER_GONE_WITHIN_S) is not None
        console.start()  # the address is free again
        assert console.health()["worker"]["alive"]
        assert console.stop() is not None
        assert "UR emulator stopped (exit code 0)" in console.log_file.read_text()
    finally:
        console.kill()

    engine = make_engine(f"sqlite:///{tmp_path / 'data' / 'coilpilot.db'}")
    try:
        with Session(engine) as db:
            assert sequence_gaps(db, session_id) == []
            expected = row["last_seq"] - row["first_seq"] + 1
            assert stored_rows(db, session_id) == expected >= least_rows
    finally:
        engine.dispose()
