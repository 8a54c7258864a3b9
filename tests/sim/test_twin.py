"""The assembled twin: tracker and robot wired to the physics, and the controller loop on it.

The end-to-end run uses the true camera pose and the true landmarks (calibration and
registration are tested on their own), so what it checks is the pipeline itself: the approach
plan executed by the UR emulation, contact found by the wrist F/T, phase 4 zeroing, force
control started, and the robot left safe whatever ended the run.
"""

from __future__ import annotations

import numpy as np
import pytest

from control import controller as ctl
from control import loop
from control.robot.protocol import Robot
from control.tracker.protocol import ToolStatus, Tracker, stylus_tip_in
from sim.experiments import ground_truth_setup
from sim.twin import Twin


@pytest.fixture(scope="module")
def twin_run():
    twin = Twin()
    twin.run_periods(20)  # the tracker's first frames (60 Hz, ~14 ms latency)
    setup = ground_truth_setup(twin)
    steps = []
    in_contact = []

    def stop_when(step: ctl.Step) -> bool:
        if step.state.phase is ctl.Phase.CONTACT and step.metrics is not None:
            in_contact.append(step.metrics)
        return len(in_contact) >= 1500  # 3 s of force control

    result = loop.run(
        twin.robot,
        twin.tracker,
        setup,
        ctl.ControllerParams(),
        duration_s=40.0,
        on_step=lambda t, s: steps.append((t, s)),
        stop_when=stop_when,
    )
    return twin, result, steps, in_contact


def test_the_twin_offers_the_hardware_protocols():
    twin = Twin()
    assert isinstance(twin.robot, Robot)
    assert isinstance(twin.tracker, Tracker)
    twin.run_periods(20)
    frame = twin.tracker.latest_frame()
    assert frame is not None
    assert frame.tool("coil").status is ToolStatus.OK
    assert frame.tool("head").status is ToolStatus.OK
    assert frame.tool("stylus").status is ToolStatus.MISSING


def test_the_tracker_sees_the_coil_marker_where_the_calibration_chain_says():
    twin = Twin()
    twin.run_periods(20)
    frame = twin.tracker.latest_frame()
    predicted = twin.T_cam_base @ twin.T_base_flange() @ twin.params.T_flange_marker
    measured = frame.tool("coil").T_cam_tool
    # Tracker noise (0.12 mm RMS, worse in depth) and up to ~20 ms of latency at rest.
    assert np.linalg.norm(measured[:3, 3] - predicted[:3, 3]) < 1e-3


def test_digitizing_a_landmark_recovers_it_in_the_head_marker_frame():
    twin = Twin()
    twin.run_periods(20)
    errors = []
    for point in twin.landmarks_in_head_marker().values():
        frame = twin.digitize(point)
        tip = stylus_tip_in(frame, "stylus", "head", twin.tracker.tip_stylus)
        errors.append(np.linalg.norm(tip - point))
    # 1 mm FLE plus the tracker's noise at the tip.
    assert float(np.sqrt(np.mean(np.square(errors)))) < 3e-3


def test_the_controller_on_the_twin_approaches_finds_contact_zeroes_and_starts_force_control(
    twin_run,
):
    _, result, steps, in_contact = twin_run
    assert result.refused is None
    phases = [s.state.phase for _, s in steps]
    for phase in (ctl.Phase.APPROACH, ctl.Phase.ZEROING, ctl.Phase.CONTACT):
        assert phase in phases
    events = [e for _, s in steps for e in s.events]
    assert any(e.startswith("contact:") for e in events)
    assert "F/T sensor zeroed 5 mm off the head" in events
    assert "force control started" in events
    # No safety violation at all before force control.
    first_contact = phases.index(ctl.Phase.CONTACT)
    assert all(s.verdict.reaction == 0 for _, s in steps[:first_contact]), [
        s.verdict.cause for _, s in steps[:first_contact] if s.verdict.reaction
    ]
    assert in_contact, "force control produced no metrics"
    assert all(2.0 <= m.commanded_force <= 40.0 for m in in_contact)


def test_force_control_on_the_twin_brings_the_error_under_3_mm_without_a_safety_trip(twin_run):
    _, result, steps, in_contact = twin_run
    assert result.state.phase is ctl.Phase.CONTACT, result.state.cause
    contact_steps = [s for _, s in steps if s.state.phase is ctl.Phase.CONTACT]
    assert all(s.verdict.reaction == 0 for s in contact_steps)
    errors = [m.e for m in in_contact]
    assert errors[0] > 0.01  # the rim touches first: the coil centre starts > 10 mm off
    assert max(errors[-250:]) < 0.003  # under 3 mm by 2.5 s and staying (paper E3: < 3 mm)


def test_the_robot_is_left_safe_after_the_run(twin_run):
    twin, _, _, _ = twin_run
    assert not twin.robot.in_force_mode
    assert np.linalg.norm(twin.robot.tcp_speed()[:3]) < 1e-3


class _GoesStale:
    """The twin's robot whose TCP pose reads NaN from cycle ``after`` on (a real UR's RTDE
    data gone stale reads so through URRobot); every other call goes to the twin's robot."""

    def __init__(self, robot: Robot, after: int) -> None:
        self._robot, self._after, self.periods, self.sent_after_stale = robot, after, 0, []

    def __getattr__(self, name: str):
        attribute = getattr(self._robot, name)
        if name in ("speed_l", "force_mode", "move_l", "servo_l") and self.periods > self._after:
            self.sent_after_stale.append(name)
        return attribute

    def init_period(self) -> float:
        self.periods += 1
        return self._robot.init_period()

    def tcp_pose(self) -> np.ndarray:
        if self.periods > self._after:
            return np.full(6, np.nan)
        return self._robot.tcp_pose()


def test_readings_that_go_unusable_mid_run_end_it_named_with_no_command_and_the_robot_safe():
    twin = Twin()
    twin.run_periods(20)
    robot = _GoesStale(twin.robot, after=1500)  # 3 s into the approach, the arm moving
    speeds: list[float] = []
    result = loop.run(
        robot,
        twin.tracker,
        ground_truth_setup(twin),
        ctl.ControllerParams(),
        duration_s=10.0,
        on_step=lambda t, s: speeds.append(float(np.linalg.norm(twin.robot.tcp_speed()[:3]))),
    )
    assert result.unusable is not None and "tcp_pose must be finite" in result.unusable
    assert result.refused is None
    assert result.cycles == 1499  # the cycle whose readings were NaN stepped nothing
    assert result.state.phase is ctl.Phase.APPROACH
    assert robot.sent_after_stale == []
    assert speeds[-1] > 0.02  # moving at the last good cycle
    assert np.linalg.norm(twin.robot.tcp_speed()[:3]) < 1e-3  # the finally: stop (blocking)
