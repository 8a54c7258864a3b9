"""Our URRobot (control.robot.ur, real ur_rtde 1.6.5) against an emulator process with faults.

One emulator process on 127.0.0.6 (sim.ur_emulator.process.EmulatorProcess) serves the
module; faults are injected with sim.ur_emulator.guide.EmulatorFaults. Each test opens its
own URRobot (fresh script upload) and leaves the emulator recovered. Deadlines are generous;
nothing is timed.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from control.robot.protocol import SafetyMode
from control.robot.ur import RobotEventKind, RobotUnavailable, URConfig, URRobot
from sim.ur_emulator.guide import EmulatorFaults
from sim.ur_emulator.process import EmulatorProcess
from sim.ur_emulator.server import EmulatorConfig

HOST = "127.0.0.6"
ZERO = np.zeros(6)


def wait_for(condition: Callable[[], bool], what: str, timeout_s: float = 20.0) -> None:
    """Poll ``condition`` until it holds; fail naming ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(0.01)


def dashboard(*commands: str) -> list[str]:
    """UR dashboard commands; the reply line of each."""
    with socket.create_connection((HOST, 29999), timeout=5.0) as sock:
        stream = sock.makefile("rw", encoding="utf-8", newline="\n")
        stream.readline()
        replies = []
        for command in commands:
            stream.write(command + "\n")
            stream.flush()
            replies.append(stream.readline().strip())
        return replies


@pytest.fixture(scope="module")
def emulator() -> Iterator[EmulatorProcess]:
    with EmulatorProcess(EmulatorConfig(host=HOST, igtl_port=None)) as emu:
        yield emu


@pytest.fixture
def faults(emulator: EmulatorProcess) -> EmulatorFaults:
    return EmulatorFaults(HOST)


@pytest.fixture
def robot(emulator: EmulatorProcess) -> Iterator[URRobot]:
    """A URRobot with the default 50 Hz watchdog, kept alive by its keeper while the test
    only reads (status, events)."""
    ur = URRobot.open(URConfig(host=HOST))
    yield ur
    ur.close()


def events(robot: URRobot, kind: RobotEventKind, seen: list[RobotEventKind]) -> bool:
    seen.extend(event.kind for event in robot.poll_events())
    return kind in seen


# ---------------------------------------------------------------------- the watchdog keeper


def test_the_default_watchdog_survives_the_gap_between_connect_and_the_first_command(emulator):
    with URRobot.open(URConfig(host=HOST)) as robot:
        assert robot.config.watchdog_min_frequency_hz == 50.0
        assert robot.keeping_watchdog
        time.sleep(0.5)  # the worker builds its tracker: 25 watchdog periods without a call
        assert robot.status().can_move
        assert robot.speed_l(ZERO, 1.0, 0.0)
        assert not robot.keeping_watchdog


def test_after_the_first_command_the_watchdog_stops_a_silent_owner(emulator):
    with URRobot.open(URConfig(host=HOST)) as robot:
        assert robot.kick_watchdog()
        wait_for(lambda: not robot.status().program_running, "the watchdog stopping the program")
        assert robot.reupload_script()
        assert robot.keeping_watchdog
        assert robot.status().can_move


def test_the_keeper_restarts_after_a_reupload(emulator):
    with URRobot.open(URConfig(host=HOST)) as robot:
        assert robot.speed_l(ZERO, 1.0, 0.0)
        assert robot.reupload_script()
        time.sleep(0.3)
        assert robot.status().can_move
        assert robot.init_period() > 0.0
        assert not robot.keeping_watchdog


def test_a_recording_fake_gets_no_keeper_unless_asked():
    class Control:
        def __getattr__(self, name: str) -> Callable[..., bool]:
            return lambda *args: True

    kicked = threading.Event()

    class Kicking(Control):
        def kickWatchdog(self) -> bool:  # noqa: N802 (ur_rtde's name)
            kicked.set()
            return True

    def factory(config: URConfig, flags: int) -> tuple[Kicking, Control]:
        return Kicking(), Control()

    quiet = URRobot.open(URConfig(host=HOST), interfaces=factory)  # type: ignore[arg-type]
    assert not quiet.keeping_watchdog
    quiet.close()
    kept = URRobot.open(URConfig(host=HOST), interfaces=factory, watchdog_keeper=True)  # type: ignore[arg-type]
    assert kept.keeping_watchdog
    assert kicked.wait(10.0)
    kept.close()
    assert not kept.keeping_watchdog


# ---------------------------------------------------------------------- faults


def test_a_protective_stop_is_seen_and_recovers_after_the_unlock(robot, faults):
    assert "protective stop triggered" in faults.protective_stop()
    seen: list[RobotEventKind] = []
    wait_for(lambda: events(robot, RobotEventKind.PROTECTIVE_STOP, seen), "the event")
    status = robot.status()
    assert status.protective_stopped and not status.can_move
    assert not robot.speed_l(ZERO, 1.0, 0.0)
    wait_for(
        lambda: dashboard("unlock protective stop")[0] == "Protective stop releasing",
        "the unlock to be allowed (5 s after the stop)",
    )
    wait_for(lambda: robot.status().safety_mode is SafetyMode.NORMAL, "safety mode NORMAL")
    assert robot.reupload_script()
    assert robot.status().can_move


def test_an_emergency_stop_is_seen_and_recovers_after_release_power_on_and_reupload(robot, faults):
    faults.emergency_stop()
    seen: list[RobotEventKind] = []
    wait_for(lambda: events(robot, RobotEventKind.EMERGENCY_STOP, seen), "the event")
    status = robot.status()
    assert status.safety_mode is SafetyMode.ROBOT_EMERGENCY_STOP
    assert status.emergency_stopped and not status.program_running
    assert dashboard("power on")[0].startswith("Failed to execute: power on")
    with pytest.raises(RobotUnavailable, match=r"forceModeSetDamping\(0\.1\) was refused"):
        robot.reupload_script()  # the program cannot start while powered off
    faults.release_emergency_stop()
    wait_for(lambda: robot.status().safety_mode is SafetyMode.NORMAL, "the release")
    assert dashboard("robotmode")[0] == "Robotmode: POWER_OFF"
    assert dashboard("power on", "brake release") == ["Powering on", "Brake releasing"]
    wait_for(lambda: dashboard("robotmode")[0] == "Robotmode: RUNNING", "robot mode RUNNING")
    wait_for(lambda: _reuploaded(robot), "a re-upload that runs")  # an operator may retry
    assert robot.status().can_move


def _reuploaded(robot: URRobot) -> bool:
    """One re-upload attempt: True when the program runs with its settings applied."""
    try:
        return robot.reupload_script()
    except RobotUnavailable:
        return False


DROP_SCENARIO = """
import os, sys, time
from control.robot.ur import RobotEventKind, URConfig, URRobot
from sim.ur_emulator.guide import EmulatorFaults
import numpy as np

def wait_for(condition, what, timeout_s=20.0):
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            print("TIMEOUT", what, flush=True)
            os._exit(3)
        time.sleep(0.01)

host = sys.argv[1]
robot = URRobot.open(URConfig(host=host))
seen = []
def saw(kind):
    seen.extend(event.kind for event in robot.poll_events())
    return kind in seen
print(EmulatorFaults(host).drop_rtde(), flush=True)
wait_for(lambda: saw(RobotEventKind.CONNECTION_LOST), "connection lost")
if robot.status().connected:
    print("STILL CONNECTED", flush=True); os._exit(4)
if robot.speed_l(np.zeros(6), 1.0, 0.0):
    print("MOTION ACCEPTED ON A LOST LINK", flush=True); os._exit(5)
print("LOST AND REFUSED", flush=True)
# ur_rtde 1.6.5 can abort the process (an uncaught boost 'write: Broken pipe' in a
# background thread) when the interfaces of a dropped connection are destroyed, and its
# reconnect races its own background reconnect: the scenario ends here, destructors skipped.
os._exit(0)
"""


DROP_HOST = "127.0.0.18"
"""The drop gets an emulator of its own: the dropped client's leftovers stay out of the
module's emulator."""


def test_a_dropped_rtde_connection_is_a_lost_link_that_refuses_motion_and_a_new_one_works() -> None:
    """The drop runs in its own process: after a dropped connection ur_rtde 1.6.5 may abort
    the process that holds the interfaces (an uncaught exception in its background thread)
    or hang in reconnect(), which would end or stall the whole test run. A fresh connection
    afterwards (what a restarted worker makes) works."""
    with EmulatorProcess(EmulatorConfig(host=DROP_HOST, igtl_port=None)):
        done = subprocess.run(
            [sys.executable, "-c", DROP_SCENARIO, DROP_HOST],
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
        )
        output = done.stdout + done.stderr
        assert "RTDE connections dropped" in done.stdout, output
        assert done.returncode == 0 and "LOST AND REFUSED" in done.stdout, output
        fresh = URRobot.open(URConfig(host=DROP_HOST))
        try:
            wait_for(lambda: fresh.status().can_move, "a fresh connection that can move")
        finally:
            fresh.close()


def test_a_stalled_control_loop_reads_as_no_data_then_needs_a_reupload(robot, faults):
    stall = threading.Thread(target=faults.stall, args=(1.0,))
    stall.start()
    try:
        wait_for(lambda: not robot.status().connected, "stale RTDE data during the stall")
        assert np.all(np.isnan(robot.tcp_pose()))
    finally:
        stall.join()
    wait_for(lambda: robot.status().connected, "live data after the stall")
    assert not robot.settings_confirmed
    assert not robot.speed_l(ZERO, 1.0, 0.0)  # refused: the script may have restarted
    assert robot.reupload_script()
    assert robot.status().can_move
