"""The real ur_rtde 1.6.5 client against the UR emulator subprocess (sim/ur_emulator).

One emulator process on 127.0.0.2 serves the module (a second one on 127.0.0.3 for the
side-by-side test). Each test builds its own ur_rtde interfaces, which upload a fresh control
script, and works relative to where the arm is. Deadlines are generous; nothing is timed.
"""

from __future__ import annotations

import contextlib
import math
import re
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rtde_control
import rtde_receive

from control import frames
from control.robot.protocol import RuntimeState, SafetyMode
from control.robot.ur import RobotUnavailable, URConfig, URRobot, dashboard_stop
from sim.ur_emulator import script

HOST, OTHER_HOST = "127.0.0.2", "127.0.0.3"
ROOT = Path(__file__).resolve().parents[2]
VERTEX = np.array([0.5, 0.0, 0.385])
"""The head vertex of the default twin scene [m], base frame (sim.twin.TwinParams)."""
TOOL_DOWN_ROTVEC = [math.pi, 0.0, 0.0]
"""The start orientation of the twin's TCP: tool +z along base −z."""


def wait_for(
    condition: Callable[[], bool], what: str, timeout_s: float = 15.0, poll_s: float = 0.01
) -> None:
    """Poll ``condition`` every ``poll_s`` until it holds; fail naming ``what`` after
    ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(poll_s)


def dashboard(host: str, *commands: str) -> list[str]:
    """Send dashboard command lines; return the greeting and one reply line per command."""
    with socket.create_connection((host, 29999), timeout=5.0) as sock:
        stream = sock.makefile("rw", encoding="utf-8", newline="\n")
        lines = [stream.readline().strip()]
        for command in commands:
            stream.write(command + "\n")
            stream.flush()
            lines.append(stream.readline().strip())
        return lines


def _reachable(host: str) -> bool:
    try:
        return dashboard(host)[0].startswith("Connected")
    except OSError:
        return False


@contextlib.contextmanager
def emulator(
    host: str, log: Path, capture: Path | None = None
) -> Iterator[subprocess.Popen[bytes]]:
    """An emulator subprocess on ``host`` logging to ``log``, ready to serve; terminated
    afterwards."""
    args = [sys.executable, "-m", "sim.ur_emulator", "--host", host, "--log-level", "INFO"]
    if capture is not None:
        args += ["--capture-dir", str(capture)]
    with log.open("wb") as sink:
        process = subprocess.Popen(args, cwd=ROOT, stderr=sink)
    try:
        deadline = time.monotonic() + 60.0
        while not _reachable(host):
            if process.poll() is not None:
                pytest.fail(f"the emulator on {host} exited: {log.read_text()}")
            if time.monotonic() > deadline:
                pytest.fail(f"the emulator on {host} did not start within 60 s")
            time.sleep(0.1)
        yield process
    finally:
        process.terminate()
        try:
            process.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("ur_emulator")


@pytest.fixture(scope="module")
def server(workdir: Path) -> Iterator[subprocess.Popen[bytes]]:
    with emulator(HOST, workdir / "emulator.log", workdir) as process:
        yield process


@pytest.fixture
def receive(server: subprocess.Popen[bytes]) -> Iterator[Any]:
    interface = rtde_receive.RTDEReceiveInterface(HOST, 500.0, [])
    yield interface
    interface.disconnect()


@pytest.fixture
def control(server: subprocess.Popen[bytes]) -> Iterator[Any]:
    interface = rtde_control.RTDEControlInterface(HOST, 500.0)
    yield interface
    with contextlib.suppress(RuntimeError):
        if interface.isProgramRunning():
            interface.speedStop(10.0)
            interface.stopScript()
    interface.disconnect()


def pose_above_vertex(gap_m: float) -> list[float]:
    return [float(VERTEX[0]), float(VERTEX[1]), float(VERTEX[2]) + gap_m, *TOOL_DOWN_ROTVEC]


# ---------------------------------------------------------------------------------------------


def test_receive_interface_reads_the_twins_tcp_pose_and_force(receive: Any) -> None:
    wait_for(lambda: receive.getTimestamp() > 0.0, "RTDE data")
    pose = np.array(receive.getActualTCPPose())
    force = np.array(receive.getActualTCPForce())
    assert pose.shape == (6,) and np.all(np.isfinite(pose))
    assert 0.2 < pose[2] < 1.0  # the TCP above the table, in metres
    assert np.all(np.isfinite(force)) and np.linalg.norm(force[:3]) < 20.0
    assert len(receive.getActualQ()) == 6
    assert receive.getSafetyMode() == SafetyMode.NORMAL


def test_control_interface_uploads_its_script_and_the_program_runs(
    control: Any, receive: Any
) -> None:
    assert control.isConnected()
    assert control.isProgramRunning()
    wait_for(lambda: receive.getRuntimeState() == RuntimeState.PLAYING, "runtime PLAYING")


def test_move_l_reaches_its_target(control: Any, receive: Any) -> None:
    target = pose_above_vertex(0.05)
    assert control.moveL(target, 0.25, 1.2)
    reached = np.array(receive.getActualTCPPose())
    assert np.linalg.norm(reached[:3] - target[:3]) < 2e-3
    R_error = frames.rotvec_to_matrix(reached[3:]) @ frames.rotvec_to_matrix(target[3:]).T
    assert frames.rotation_angle(R_error) < 0.01


def test_speed_l_moves_the_tcp_and_speed_stop_stops_it(control: Any, receive: Any) -> None:
    assert control.moveL(pose_above_vertex(0.10), 0.25, 1.2)
    start = np.array(receive.getActualTCPPose())
    assert control.speedL([0.0, 0.03, 0.0, 0.0, 0.0, 0.0], 0.5, 0.0)
    wait_for(lambda: receive.getActualTCPSpeed()[1] > 0.02, "the TCP moving along +y")
    wait_for(lambda: receive.getActualTCPPose()[1] > start[1] + 0.01, "1 cm of travel")
    assert control.speedStop(1.0)
    wait_for(lambda: np.linalg.norm(receive.getActualTCPSpeed()[:3]) < 1e-3, "the TCP at rest")
    moved = np.array(receive.getActualTCPPose())[:3] - start[:3]
    assert moved[1] > 0.01 and abs(moved[0]) < 2e-3 and abs(moved[2]) < 2e-3


def test_force_mode_settles_against_the_head_at_the_commanded_force(
    control: Any, receive: Any
) -> None:
    """1 cm above the vertex, zeroed, then 10 N along tool +z (the twin's sign: the wrench the
    tool applies) with the paper's damping 0.1 and gain 1.0, at 500 Hz for 3 s: the tool-z
    reading over the last 0.5 s averages 10 N within 1.5 N (F/T noise and rocking)."""
    assert control.moveL(pose_above_vertex(0.01), 0.25, 1.2)
    assert control.forceModeSetDamping(0.1)
    assert control.forceModeSetGainScaling(1.0)
    time.sleep(0.1)
    assert control.zeroFtSensor()
    selection = [0, 0, 1, 0, 0, 0]
    wrench = [0.0, 0.0, 10.0, 0.0, 0.0, 0.0]
    limits = [0.05, 0.05, 0.05, 0.5, 0.5, 0.5]
    readings = []
    for _ in range(1500):
        t0 = control.initPeriod()
        pose = receive.getActualTCPPose()
        assert control.forceMode(pose, selection, wrench, 2, limits)
        R = frames.rotvec_to_matrix(np.array(pose[3:]))
        readings.append((R.T @ np.array(receive.getActualTCPForce()[:3]))[2])
        control.waitPeriod(t0)
    assert control.forceModeStop()
    assert control.isProgramRunning()
    assert np.mean(readings[-250:]) == pytest.approx(10.0, abs=1.5)


def test_servo_l_streamed_at_500_hz_tracks_a_moving_target(control: Any, receive: Any) -> None:
    assert control.moveL(pose_above_vertex(0.10), 0.25, 1.2)
    wait_for(control.isSteady, "isSteady after the move")
    start = np.array(receive.getActualTCPPose())
    for k in range(500):
        t0 = control.initPeriod()
        target = start.copy()
        target[0] += 0.02 * min(1.0, k / 250)
        assert control.servoL(target.tolist(), 0.0, 0.0, 0.002, 0.1, 300.0)
        control.waitPeriod(t0)
    assert control.servoStop(5.0)
    reached = np.array(receive.getActualTCPPose())
    assert abs(reached[0] - (start[0] + 0.02)) < 2e-3
    assert np.linalg.norm(reached[1:3] - start[1:3]) < 2e-3


def test_protective_stop_stops_the_program_and_unlock_then_reupload_recovers(
    control: Any, receive: Any
) -> None:
    control.triggerProtectiveStop()
    wait_for(lambda: receive.getSafetyMode() == SafetyMode.PROTECTIVE_STOP, "the protective stop")
    assert not control.isProgramRunning()
    assert receive.getSafetyStatusBits() & 0b100
    assert dashboard(HOST, "safetystatus")[1] == "Safetystatus: PROTECTIVE_STOP"
    assert not control.zeroFtSensor()
    early = dashboard(HOST, "unlock protective stop")[1]
    assert early.startswith("Cannot unlock protective stop until 5s after occurrence")
    recover_from_protective_stop(control, receive)


def test_pressing_beyond_the_force_limit_is_a_protective_stop(control: Any, receive: Any) -> None:
    """200 N commanded into the head: the twin's protective force limit (150 N) stops it."""
    assert control.moveL(pose_above_vertex(0.005), 0.25, 1.2)
    assert control.forceModeSetDamping(0.1) and control.forceModeSetGainScaling(1.0)
    assert control.zeroFtSensor()
    wrench = [0.0, 0.0, 200.0, 0.0, 0.0, 0.0]
    limits = [0.05, 0.05, 0.05, 0.5, 0.5, 0.5]
    deadline = time.monotonic() + 15.0
    while receive.getSafetyMode() != SafetyMode.PROTECTIVE_STOP:
        assert time.monotonic() < deadline, "no protective stop within 15 s"
        t0 = control.initPeriod()
        control.forceMode(receive.getActualTCPPose(), [0, 0, 1, 0, 0, 0], wrench, 2, limits)
        control.waitPeriod(t0)
    wait_for(lambda: not control.isProgramRunning(), "the program stopped")
    recover_from_protective_stop(control, receive)
    assert control.moveL(pose_above_vertex(0.10), 0.25, 1.2)


def recover_from_protective_stop(control: Any, receive: Any) -> None:
    """Unlock on the dashboard (allowed 5 s after the stop), then re-upload the script."""

    def unlocked() -> bool:
        dashboard(HOST, "unlock protective stop")
        return bool(receive.getSafetyMode() == SafetyMode.NORMAL)

    wait_for(unlocked, "the protective stop released (UR: 5 s after it)", poll_s=0.25)
    assert control.reuploadScript()
    wait_for(control.isProgramRunning, "the re-uploaded program")
    assert control.zeroFtSensor()


def test_upper_range_registers_are_detected_and_served(server: Any) -> None:
    receive = rtde_receive.RTDEReceiveInterface(HOST, 500.0, [], False, True)
    control = rtde_control.RTDEControlInterface(HOST, 500.0, 1 | 8)
    try:
        assert control.isProgramRunning()
        assert control.zeroFtSensor()
        pose = receive.getActualTCPPose()
        pose[2] += 0.01
        assert control.moveL(pose, 0.25, 1.2)
        assert abs(receive.getActualTCPPose()[2] - pose[2]) < 2e-3
        control.stopScript()
    finally:
        control.disconnect()
        receive.disconnect()


def test_zero_ft_sensor_zeroes_the_reading_out_of_contact(control: Any, receive: Any) -> None:
    assert control.moveL(pose_above_vertex(0.10), 0.25, 1.2)
    time.sleep(0.1)
    assert control.zeroFtSensor()
    time.sleep(0.05)
    assert np.linalg.norm(receive.getActualTCPForce()[:3]) < 3.0


def test_watchdog_expiry_stops_the_program_and_reupload_recovers(
    control: Any, receive: Any
) -> None:
    assert control.setWatchdog(20.0)
    wait_for(lambda: not control.isProgramRunning(), "the watchdog to stop the program")
    assert receive.getRuntimeState() == RuntimeState.STOPPED
    assert not control.speedL([0.0, 0.0, 0.01, 0.0, 0.0, 0.0], 0.5, 0.0)
    assert control.reuploadScript()
    wait_for(control.isProgramRunning, "the re-uploaded program")
    assert control.zeroFtSensor()


def test_stop_script_ends_the_program(control: Any, receive: Any) -> None:
    control.stopScript()
    wait_for(lambda: receive.getRuntimeState() == RuntimeState.STOPPED, "runtime STOPPED")
    assert not control.isProgramRunning()


def test_a_dashboard_stop_ends_the_program_without_ur_rtde(control: Any, receive: Any) -> None:
    """What the server does when the worker died (server.backends.worker_death_guard): the
    UR's dashboard, its own connection, stops the program that ur_rtde started."""
    assert control.isProgramRunning()
    assert dashboard_stop(HOST) == "Stopped"
    wait_for(lambda: receive.getRuntimeState() == RuntimeState.STOPPED, "runtime STOPPED")
    assert not control.isProgramRunning()
    with pytest.raises(RobotUnavailable, match=r"dashboard stop at 127\.0\.0\.9:29999 failed"):
        dashboard_stop("127.0.0.9", timeout_s=0.5)  # nothing serves there


def test_set_tcp_accepts_the_twins_tcp_and_set_payload_is_acknowledged(control: Any) -> None:
    assert control.setPayload(1.0, [0.0, 0.0, 0.05])
    assert control.isProgramRunning()


def test_set_tcp_refuses_another_tcp_loudly_by_stopping_the_program(control: Any) -> None:
    control.setTcp([0.0, 0.0, 0.5, 0.0, 0.0, 0.0])
    wait_for(lambda: not control.isProgramRunning(), "the program stopped by the refusal")


def test_inverse_and_forward_kinematics_round_trip(control: Any) -> None:
    pose = pose_above_vertex(0.10)
    q = control.getInverseKinematics(pose)
    tcp = [0.0, 0.0, 0.11, 0.0, 0.0, 0.0]  # the twin's TCP in the flange frame
    back = np.array(control.getForwardKinematics(q, tcp))
    assert np.linalg.norm(back[:3] - pose[:3]) < 1e-6
    assert control.isProgramRunning()


def test_move_j_is_refused_by_stopping_the_program(control: Any) -> None:
    q = control.getInverseKinematics(pose_above_vertex(0.10))
    control.moveJ(q, 0.5, 1.0)
    wait_for(lambda: not control.isProgramRunning(), "the program stopped by the refusal")


def test_dashboard_answers_what_ur_rtde_and_an_operator_ask(server: Any) -> None:
    greeting, version, serial, remote, mode, safety, unknown = dashboard(
        HOST,
        "PolyscopeVersion",
        "get serial number",
        "is in remote control",
        "robotmode",
        "safetystatus",
        "make coffee",
    )
    assert greeting.startswith("Connected: Universal Robots Dashboard Server")
    assert version.startswith("URSoftware 5.11.1")
    assert serial.isdigit()
    assert remote == "true"
    assert mode == "Robotmode: RUNNING"
    assert safety == "Safetystatus: NORMAL"
    assert unknown == "could not understand: 'make coffee'"


def test_dashboard_stop_and_power_cycle_stop_the_program_until_a_new_upload(
    control: Any, receive: Any
) -> None:
    assert dashboard(HOST, "stop")[1] == "Stopped"
    wait_for(lambda: not control.isProgramRunning(), "the program stopped by the dashboard")
    replies = dashboard(HOST, "power off", "robotmode")[1:]
    assert replies[0] == "Powering off"
    wait_for(lambda: dashboard(HOST, "robotmode")[1] == "Robotmode: POWER_OFF", "power off")
    assert dashboard(HOST, "power on")[1] == "Powering on"
    wait_for(lambda: dashboard(HOST, "robotmode")[1] == "Robotmode: IDLE", "power on")
    assert dashboard(HOST, "brake release")[1] == "Brake releasing"
    wait_for(lambda: dashboard(HOST, "robotmode")[1] == "Robotmode: RUNNING", "brakes released")
    assert control.reuploadScript()
    wait_for(control.isProgramRunning, "the re-uploaded program")
    assert dashboard(HOST, "running")[1] == "Program running: true"


def test_our_ur_backend_opens_against_the_emulator_and_passes_its_status_checks(
    server: Any,
) -> None:
    # The slowest watchdog URConfig allows (10 Hz): the test kicks it from Python on a
    # shared machine, and the emulator stops the program after 100 ms without a kick.
    with URRobot.open(URConfig(host=HOST, watchdog_min_frequency_hz=10.0)) as robot:
        assert robot.kick_watchdog()
        assert robot.settings_confirmed
        status = robot.status()
        assert status.can_move, status
        assert robot.kick_watchdog()
        assert np.all(np.isfinite(robot.tcp_pose()))
        assert np.all(np.isfinite(robot.tcp_force()))
        assert robot.kick_watchdog()
    assert not robot.status().connected


def test_two_emulators_run_side_by_side(control: Any, receive: Any, workdir: Path) -> None:
    with emulator(OTHER_HOST, workdir / "other.log"):
        other = rtde_receive.RTDEReceiveInterface(OTHER_HOST, 500.0, [])
        try:
            start_other = np.array(other.getActualTCPPose())
            assert control.moveL(pose_above_vertex(0.12), 0.25, 1.2)
            assert control.moveL(pose_above_vertex(0.08), 0.25, 1.2)
            assert abs(receive.getActualTCPPose()[2] - (VERTEX[2] + 0.08)) < 2e-3
            assert np.allclose(other.getActualTCPPose(), start_other, atol=1e-3)
            wait_for(lambda: other.getTimestamp() > 0.5, "the second emulator streaming")
        finally:
            other.disconnect()


def test_uploaded_script_matches_the_emulators_command_table(control: Any, workdir: Path) -> None:
    """Conformance: the program ur_rtde uploaded has the emulator's command ids, register
    layouts and realtime set; a new ur_rtde fails here loudly."""
    text = (workdir / "program.script").read_text(encoding="utf-8")
    assert script.parse_program(text) == script.Program("rtde_control", 0)
    branches = command_branches(text)
    for cmd, spec in script.COMMANDS.items():
        assert cmd in branches, f"command {cmd} ({spec.name}) is missing from ur_rtde's script"
        assert register_reads(branches[cmd]) == spec.reads, (
            f"command {cmd} ({spec.name}) reads other registers in ur_rtde's script"
        )
    loop = text[text.index("while keep_running:") :].split("\n")[2]
    realtime = {int(n) for n in re.findall(r"cmd == (\d+)", loop)}
    assert realtime == script.REALTIME
    assert "force_mode_set_gain_scaling(0.5)" in text and "force_mode_set_damping(0.025)" in text


def test_control_interface_recipes_carry_the_registers_the_emulator_reads(
    control: Any, workdir: Path
) -> None:
    """Conformance: ur_rtde's control recipes write the command and argument registers the
    command table reads and read back the script's output registers and state fields."""
    inputs: set[str] = set()
    outputs: set[str] = set()
    for line in (workdir / "recipes.txt").read_text().splitlines():
        direction, names = line.split(" ", 1)
        (inputs if direction == "inputs" else outputs).update(names.split(","))
    read = {"input_int_register_0"}
    for spec in script.COMMANDS.values():
        for item in spec.reads:
            kind, index = item.split()
            first = int(index)
            if kind == "int":
                read.add(f"input_int_register_{first}")
            else:
                count = 1 if kind == "float" else 6
                read.update(f"input_double_register_{first + k}" for k in range(count))
    assert read <= inputs, f"ur_rtde's input recipes lack {sorted(read - inputs)}"
    written = set(script.ScriptMachine.output_names(0))
    needed = written | {"runtime_state", "robot_status_bits", "safety_status_bits"}
    assert needed <= outputs, f"ur_rtde's output recipes lack {sorted(needed - outputs)}"


def command_branches(text: str) -> dict[int, str]:
    """The body of each ``cmd == N:`` branch of process_cmd (the stop helper inlined)."""
    helper = text[text.index("def exec_stopl_stopj(") : text.index("thread force_thread():")]
    body = text[text.index("def process_cmd(cmd):") : text.index("# HEADER_END")]
    parts = re.split(r"\n\s*(?:el)?if cmd == (\d+):[^\n]*", body)
    branches = {int(parts[i]): parts[i + 1] for i in range(1, len(parts) - 1, 2)}
    return {
        cmd: (helper + branch if "exec_stopl_stopj(" in branch else branch)
        for cmd, branch in branches.items()
    }


def register_reads(branch: str) -> tuple[str, ...]:
    """The register reads of a branch as :attr:`script.CommandSpec.reads` spells them."""
    pattern = (
        r"read_input_(integer|float)_reg\((\d+)\)"
        r"|(pose|q)_from_input_float_registers\((\d+)\)"
    )
    return tuple(
        (f"{'int' if kind == 'integer' else 'float'} {index}" if kind else f"{vector} {start}")
        for kind, index, vector, start in re.findall(pattern, branch)
    )
