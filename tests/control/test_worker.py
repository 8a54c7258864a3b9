"""The controller worker as the server will run it: a spawned process driving the twin (paced
to the wall clock) through WorkerLink, with faults injected into the twin on a schedule.

Every test starts with the coil resting on the head (phase 4 then force control within ~2 s
of robot time) so that the faults hit a session in contact. Each fault must end in its
defined safe state with an event that explains it, and the telemetry up to that moment must
be intact (contiguous sequence numbers, nothing lost).
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from bench.session import prepare_and_plan, twin_setup
from control import controller as ctl
from control import ipc, session, tail
from control.link import CommandRefused, LinkConfig, WorkerBusy, WorkerLink, WorkerUnavailable
from control.telemetry import Flag
from control.worker import PHASE_CODES, SESSION_STATE_CODES
from server import backends
from sim.experiments import ExperimentConfig, InContactStart, in_contact_pose
from sim.faults import MarkerShift, StageShift, TwinFaults
from sim.twin import TwinParams

CONTACT_BY_S = 2.5
"""Robot time [s] by which force control has started after the plan is confirmed."""


def _contact_params() -> TwinParams:
    config = ExperimentConfig(pipeline="ground_truth")
    pose = in_contact_pose(config, InContactStart(offset_m=0.005))
    return replace(config.twin, start_tool_pose=pose)


PARAMS = _contact_params()


SETUP = twin_setup(PARAMS)


def _link(
    faults: TwinFaults | None = None,
    on_worker_died: Callable[[str], None] | None = None,
    **config: object,
) -> WorkerLink:
    spec = backends.BackendSpec(twin=PARAMS, faults=faults)
    return WorkerLink(
        backends.factory(spec),
        LinkConfig(**config),  # type: ignore[arg-type]
        on_worker_died=on_worker_died,
    )


def _in_contact(link: WorkerLink) -> None:
    """Prepare, plan from the resting coil, confirm, and wait for force control."""
    prepare_and_plan(link, SETUP, plan_id=7, start_in_contact=True)
    link.request(session.Confirm("tester", 7))
    started = link.wait_for(ipc.EventKind.CONTROLLER, 10.0, text="force control started")
    assert started is not None, _events_text(link)


def _events_text(link: WorkerLink) -> str:
    return "\n".join(
        f"{e.t_s:8.3f} {e.kind.value}: {e.message}" for _, e in link.events_since(0)[0]
    )


def _wait_state(link: WorkerLink, state: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while link.session.get("state") != state:
        assert time.monotonic() < deadline, f"never {state}:\n{_events_text(link)}"
        time.sleep(0.02)


def _rows(link: WorkerLink) -> np.ndarray:
    read = link.telemetry_since(0)
    assert read.lost == 0
    assert np.array_equal(read.rows["seq"], np.arange(len(read.rows)))
    return read.rows


def _states(rows: np.ndarray) -> set[str]:
    return {SESSION_STATE_CODES[code].value for code in rows["session_state"]}


# ----------------------------------------------------------------------------- the session


def test_a_session_runs_into_contact_and_finishes_with_intact_telemetry():
    with _link() as link:
        assert link.health().alive
        _in_contact(link)
        time.sleep(1.0)
        rows = _rows(link)
        # The first CONTACT cycle is the switch from zeroing (compliance set, no law yet).
        contact = rows[rows["phase"] == PHASE_CODES.index(ctl.Phase.CONTACT)][1:]
        assert len(contact) > 300
        assert np.all(contact["flags"] & Flag.IN_CONTACT)
        assert np.all(contact["flags"] & Flag.COMPENSATION_ON)
        assert np.all(np.isfinite(contact["e_m"])) and np.all(contact["e_m"] < 0.02)
        assert np.all(np.isfinite(contact["wrench_cmd"][-10:]))
        assert np.all(contact["flags"][-10:] & Flag.FORCE_MODE)
        link.request(session.Finish())
        _wait_state(link, "done", 5.0)
        summary = link.session
        assert summary["cause"] is None  # a finished treatment, not a fault
        assert "Reset" in summary["allowed"]
    assert link.health().reason == "not started"


def test_commands_illegal_in_the_state_are_refused_with_what_is_allowed():
    with _link() as link:
        with pytest.raises(CommandRefused, match=r"not allowed in IDLE.*allowed there"):
            link.request(session.Confirm("tester", 1))
        with pytest.raises(CommandRefused, match="send Prepare"):
            link.request(ipc.RequestPlan(1))
        link.request(ipc.Prepare(SETUP, ctl.ControllerParams(), 1, 1, 1))
        assert link.session["state"] == "target_set"


def test_operator_hold_freezes_the_target_and_resume_restores_compensation():
    with _link() as link:
        _in_contact(link)
        link.request(session.Hold())
        time.sleep(0.3)
        link.request(session.Resume())
        time.sleep(0.3)
        rows = _rows(link)
        held = rows[(rows["flags"] & Flag.HOLD) != 0]
        assert len(held) > 50
        assert not np.any(held["flags"] & Flag.COMPENSATION_ON)
        assert rows["flags"][-1] & Flag.COMPENSATION_ON
        assert link.session["state"] == "in_contact"


def test_a_full_command_queue_is_refused_without_losing_the_worker():
    with _link(command_queue_size=2) as link:
        with pytest.raises(WorkerBusy, match="queue is full"):
            for _ in range(10_000):
                link.send(session.Hold())  # illegal in IDLE: refused when it arrives
        assert link.health().alive
        time.sleep(0.2)  # the worker drains 8 commands per cycle
        link.request(ipc.Prepare(SETUP, ctl.ControllerParams(), 1, 1, 1), timeout_s=5.0)


# ----------------------------------------------------------------------------- faults


def test_head_marker_occluded_briefly_holds_then_goes_on_in_contact():
    faults = TwinFaults(occlusions={"head": ((3.5, 3.7),)})
    with _link(faults) as link:
        _in_contact(link)
        time.sleep(max(0.0, 4.5 - _now(link)))
        assert link.session["state"] == "in_contact", _events_text(link)
        assert link.wait_for(ipc.EventKind.SAFETY, 1.0, text="headband") is not None
        rows = _rows(link)
        during = rows[(rows["t_s"] > 3.65) & (rows["t_s"] < 3.7)]
        assert np.all(during["flags"] & Flag.HOLD)
        assert not np.any(during["flags"] & Flag.HEAD_VISIBLE)


def test_head_marker_occluded_3_s_in_contact_retracts_and_faults():
    faults = TwinFaults(occlusions={"head": ((3.5, 6.5),)})
    with _link(faults) as link:
        _in_contact(link)
        _wait_state(link, "fault", 8.0)
        assert "not restored" in (link.session["cause"] or ""), _events_text(link)
        rows = _rows(link)
        assert "retracting" in _states(rows)
        assert not np.any(rows["flags"][-5:] & Flag.FORCE_MODE)


def test_frozen_tracker_frames_hold_the_coil():
    faults = TwinFaults(frozen=((3.5, 3.9),))
    with _link(faults) as link:
        _in_contact(link)
        assert link.wait_for(ipc.EventKind.SAFETY, 3.0, text="frame") is not None
        time.sleep(max(0.0, 4.5 - _now(link)))
        assert link.session["state"] == "in_contact", _events_text(link)


def test_a_15_mm_head_jump_seen_by_the_tracker_retracts():
    faults = TwinFaults(marker_shift=MarkerShift(at_s=3.5, tool="head", offset=(0.015, 0.0, 0.0)))
    with _link(faults) as link:
        _in_contact(link)
        _wait_state(link, "fault", 6.0)
        text = _events_text(link)
        assert "jump" in text or "head speed" in text, text
        assert "retracting" in _states(_rows(link))


def test_a_push_into_the_coil_above_the_force_abort_stops():
    T_base_tool = PARAMS.start_tool_pose
    assert T_base_tool is not None
    x, y, z = (float(v) for v in -T_base_tool[:3, 2] * 0.01)  # 10 mm into the coil in 0.1 s
    faults = TwinFaults(stage=StageShift(at_s=3.5, offset=(x, y, z), duration_s=0.1))
    with _link(faults) as link:
        _in_contact(link)
        _wait_state(link, "fault", 6.0)
        trip = link.wait_for(ipc.EventKind.SAFETY, 1.0)
        assert trip is not None and trip.data["violation"] == "force_abort", _events_text(link)
        assert trip.data["threshold"] == 45.0
        assert "robot reports" not in (link.session["cause"] or "")  # the controller was first
        rows = _rows(link)
        assert np.nanmax(np.linalg.norm(rows["wrench_meas"][:, :3], axis=1)) > 45.0


def test_a_protective_stop_of_the_robot_faults_the_session():
    with _link(TwinFaults(protective_stop_at_s=3.5)) as link:
        _in_contact(link)
        _wait_state(link, "fault", 6.0)
        assert "protective stop" in (link.session["cause"] or ""), _events_text(link)
        assert link.wait_for(ipc.EventKind.ROBOT, 1.0, text="PROTECTIVE_STOP") is not None


def test_a_silent_server_stops_the_robot():
    with _link() as link:
        _in_contact(link)
        link.pause_heartbeat(True)
        lost = link.wait_for(ipc.EventKind.SERVER_LOST, 5.0)
        assert lost is not None and lost.data["threshold_s"] == 1.0
        _wait_state(link, "fault", 2.0)
        link.pause_heartbeat(False)


def test_a_killed_worker_is_reported_lost_and_refuses_motion():
    deaths: list[str] = []
    with _link(on_worker_died=deaths.append) as link:
        _in_contact(link)
        link.kill()
        deadline = time.monotonic() + 5.0
        while link.health().alive or not deaths:
            assert time.monotonic() < deadline
            time.sleep(0.02)
        with pytest.raises(WorkerUnavailable, match="ended"):
            link.send(session.Stop())
        rows = _rows(link)  # the ring belongs to the server: readable after the crash
        assert len(rows) > 500
    # the server's guard (a UR's dashboard stop) was called once, naming the exit code -9
    assert deaths == ["the controller worker ended unexpectedly (exit code -9)"]


def test_a_worker_the_server_stops_is_not_a_death():
    deaths: list[str] = []
    with _link(on_worker_died=deaths.append) as link:
        assert link.health().pid is not None
    assert deaths == []


def test_the_worker_stops_the_robot_and_exits_when_the_server_process_dies(tmp_path: Path):
    """A server SIGKILLed mid-session: its orphaned worker stops the robot (heartbeat), ends
    by itself, and leaves its ring's rows in the tail directory (control.tail)."""
    script = tmp_path / "dying_console.py"
    script.write_text(
        textwrap.dedent(
            f"""
            import sys, time
            from pathlib import Path
            sys.path.insert(0, {str(Path(__file__).parent)!r})
            import test_worker as t
            if __name__ == "__main__":
                link = t._link(tail_dir=Path({str(tmp_path / "tails")!r}), ring_capacity=20000)
                link.start()
                t._in_contact(link)
                print(link.health().pid, link.ring.name, flush=True)
                time.sleep(60)
            """
        )
    )
    server = subprocess.Popen(
        [sys.executable, str(script)], stdout=subprocess.PIPE, text=True, cwd=os.getcwd()
    )
    try:
        assert server.stdout is not None
        pid, ring = server.stdout.readline().split()
        worker_pid = int(pid)
        (record,) = tail.worker_records(tmp_path / "tails")
        assert (record.pid, record.ring) == (worker_pid, ring) and record.running()
        server.kill()
        server.wait(5)
        deadline = time.monotonic() + 30.0
        while _alive(worker_pid):
            assert time.monotonic() < deadline, "the orphaned worker did not exit"
            time.sleep(0.1)
        rows = tail.read_tail(tail.tail_path(tmp_path / "tails", ring))
        # What the ring held (at most its 20 000 rows): force control, the server's heartbeat
        # lost, the robot stopped, and the 10 s until the worker ended; in order, no gap.
        assert np.all(np.diff(rows["seq"]) == 1)
        assert len(rows) == min(20000, int(rows["seq"][-1]) + 1)
        flags = rows["flags"]
        alive, force = flags & Flag.SERVER_ALIVE.value != 0, flags & Flag.FORCE_MODE.value != 0
        assert (alive & force).any() and not alive[-1] and not force[-1]
        lost_at = float(rows["mono_s"][np.flatnonzero(alive)[-1]])
        assert rows["mono_s"][-1] - lost_at > 9.0  # it ran on, robot stopped, until it ended
    finally:
        server.kill()
        server.wait(5)
        if server.stdout is not None:
            server.stdout.close()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as stat:  # a zombie has exited
        return stat.read().split()[2] != "Z"


def _now(link: WorkerLink) -> float:
    row = link.latest_telemetry()
    return 0.0 if row is None else float(row["t_s"][0])


@pytest.mark.parametrize("seconds", [0.2, 3.0])
def test_coil_marker_occlusion_pauses_only_the_consistency_check(seconds):
    """The coil's pose comes from the robot; its marker only serves the calibration check,
    which waits for the marker to come back: force control goes on."""
    faults = TwinFaults(occlusions={"coil": ((3.0, 3.0 + seconds),)})
    with _link(faults) as link:
        _in_contact(link)
        time.sleep(max(0.0, 3.5 + seconds - _now(link)))
        assert link.session["state"] == "in_contact", _events_text(link)
        rows = _rows(link)
        during = rows[(rows["t_s"] > 3.05) & (rows["t_s"] < 2.95 + seconds)]
        assert len(during) > 0 and not np.any(during["flags"] & Flag.COIL_VISIBLE)
        assert np.all(during["flags"] & Flag.COMPENSATION_ON)


def test_a_coil_marker_that_slipped_holds_the_coil_with_a_calibration_alarm():
    faults = TwinFaults(marker_shift=MarkerShift(at_s=3.5, tool="coil", offset=(0.0, 0.003, 0.0)))
    with _link(faults) as link:
        _in_contact(link)
        trip = link.wait_for(ipc.EventKind.SAFETY, 3.0, text="calibration")
        assert trip is not None, _events_text(link)
        assert trip.data["violation"] == "calibration_inconsistent"
        time.sleep(0.2)
        rows = _rows(link)
        assert rows["flags"][-1] & Flag.HOLD
        assert not rows["flags"][-1] & Flag.COMPENSATION_ON  # the head is not followed
        assert link.session["state"] == "in_contact"  # held on the head, not pulled off
