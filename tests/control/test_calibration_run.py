"""The calibration run: a per-cycle stepper that drives the robot through calibration poses.

The robot here is an ideal kinematic one (the commanded ``speedL`` twist integrated over each
2 ms period; ``stopL`` stops it) and the tracker a 60 Hz one on the cycle clock that reports
the coil marker through a known ``T_cam_base`` and ``T_flange_marker`` with small Gaussian
noise, so a whole run can be checked end to end and against the multi-pose solver without
the MuJoCo twin.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field, replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from control import calibration_run as run
from control.calibration import calibrate_robot_world_hand_eye
from control.commands import SpeedL, StopL
from control.controller import Measurement, measure
from control.errors import InvalidInput, InvalidTransform
from control.frames import (
    invert,
    make_transform,
    matrix_to_ur_pose,
    rotation_angle_between,
    rotation_with_z_axis,
    rotvec_to_matrix,
)
from control.safety import Workspace
from control.tracker.protocol import MISSING_TOOL, ToolPose, ToolStatus, TrackerFrame

PERIOD = 0.002
T_FLANGE_TOOL = make_transform(np.eye(3), np.array([0.0, 0.0, 0.11]))  # coil floor 11 cm out
T_TOOL_FLANGE = invert(T_FLANGE_TOOL)
T_FLANGE_MARKER = make_transform(
    rotvec_to_matrix(np.array([0.3, -0.2, 0.5])), np.array([0.06, 0.09, 0.05])
)
# The tracker 2 m in front of the robot, looking back at it (camera +z toward the base).
T_BASE_CAM = make_transform(
    rotation_with_z_axis(np.array([-1.0, 0.0, -0.2]), np.array([0.0, 1.0, 0.0])),
    np.array([2.2, 0.1, 0.9]),
)
T_CAM_BASE = invert(T_BASE_CAM)
# The coil in front of the tracker, pointing at where the head will be (+x, slightly down).
START = make_transform(
    rotation_with_z_axis(np.array([1.0, 0.0, -0.3]), np.array([0.0, 0.0, -1.0])),
    np.array([0.25, 0.05, 0.55]),
)
FAST = run.CalibrationRunParams(speed_mps=0.1, angular_speed_rps=0.5)


def shell(count: int = 8, seed: int = 3) -> np.ndarray:
    return run.calibration_poses_ahead(
        START, count, np.random.default_rng(seed), 0.3, T_tool_flange=T_TOOL_FLANGE
    )


@dataclass
class Rig:
    """Kinematic robot + 60 Hz tracker of the coil marker on the cycle clock."""

    T: np.ndarray = field(default_factory=START.copy)
    t: float = 0.0
    twist: np.ndarray = field(default_factory=lambda: np.zeros(6))
    force: np.ndarray = field(default_factory=lambda: np.zeros(3))
    hidden: bool = False
    frozen: bool = False  # the robot ignores every command
    noise_m: float = 0.07e-3  # per axis: 0.12 mm 3-D RMS (Polaris Vega datasheet)
    noise_rad: float = math.radians(0.06)  # per axis: about 0.1° RMS
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(7))
    _frame: TrackerFrame | None = None

    def frame(self) -> TrackerFrame:
        number = int(self.t * 60.0 + 1e-9)
        if self._frame is None or self._frame.frame_number != number:
            self._frame = self.make_frame(number)
        return self._frame

    def make_frame(self, number: int) -> TrackerFrame:
        if self.hidden:
            coil = MISSING_TOOL
        else:
            T = T_CAM_BASE @ self.T @ T_TOOL_FLANGE @ T_FLANGE_MARKER
            R = T[:3, :3] @ rotvec_to_matrix(self.rng.normal(0.0, self.noise_rad, 3))
            p = T[:3, 3] + self.rng.normal(0.0, self.noise_m, 3)
            coil = ToolPose(make_transform(R, p), 0.1e-3, ToolStatus.OK)
        return TrackerFrame(number, number / 60.0, int(self.t * 1e9), {"coil": coil})

    def measurement(self) -> Measurement:
        wrench = np.concatenate((self.force, np.zeros(3)))
        return measure(self.t, matrix_to_ur_pose(self.T), wrench, self.twist, self.frame())

    def execute(self, commands) -> None:
        for command in commands:
            if self.frozen:
                continue
            if isinstance(command, SpeedL):
                self.twist = np.array(command.twist_base)
            elif isinstance(command, StopL):
                self.twist = np.zeros(6)
        self.T = self.T.copy()
        self.T[:3, 3] += self.twist[:3] * PERIOD
        self.T[:3, :3] = rotvec_to_matrix(self.twist[3:] * PERIOD) @ self.T[:3, :3]
        self.t += PERIOD


def drive(rig: Rig, state, params, *, until=None, limit_s: float = 300.0, before=None):
    """Step until a final stage (or ``until(step)``); returns the last step and all steps."""
    log = []
    for _ in range(int(limit_s / PERIOD)):
        if before is not None:
            before(rig, state)
        step = run.calibration_step(state, rig.measurement(), params)
        rig.execute(step.commands)
        log.append(step)
        state = step.state
        if (until is None and state.stage in run.FINAL_STAGES) or (until and until(step)):
            return step, log
    raise AssertionError(f"not finished in {limit_s} s; stage {state.stage}")


def started(rig: Rig, poses=None, params=FAST):
    poses = shell() if poses is None else poses
    return run.start_calibration_run(poses, T_TOOL_FLANGE, params, rig.measurement())


def events(log) -> list[str]:
    return [event for step in log for event in step.events]


# --------------------------------------------------------------------------- the whole run


def test_closed_loop_run_reaches_done_and_the_solver_recovers_the_camera_below_1_mm():
    rig = Rig()
    poses = shell(10)
    last, log = drive(rig, started(rig, poses), FAST)
    assert last.progress.stage is run.CalibrationStage.DONE
    assert last.commands == (StopL(FAST.stop_deceleration_mps2),)
    assert last.progress.samples_taken == 10 and last.progress.skipped == 0
    assert "pose 3/10 reached" in events(log)
    result = calibrate_robot_world_hand_eye(run.samples(last.state))
    error_m = np.linalg.norm(result.T_base_cam[:3, 3] - T_BASE_CAM[:3, 3])
    assert error_m < 1e-3
    assert math.degrees(rotation_angle_between(result.T_base_cam[:3, :3], T_BASE_CAM[:3, :3])) < 0.1
    flange_error = np.linalg.norm(result.T_flange_marker[:3, 3] - T_FLANGE_MARKER[:3, 3])
    assert flange_error < 1e-3


def test_each_pose_is_sampled_at_its_target_from_frames_after_the_settle_time():
    rig = Rig()
    poses = shell(6)
    state = started(rig, poses)
    reached_s = {}
    while state.stage not in run.FINAL_STAGES:
        t_s = rig.t
        step = run.calibration_step(state, rig.measurement(), FAST)
        rig.execute(step.commands)
        if any(event.endswith("reached") for event in step.events):
            reached_s[state.pose_index] = t_s
        state = step.state
    assert state.stage is run.CalibrationStage.DONE
    for result in state.results:
        T_base_tool = result.sample.T_base_flange @ T_FLANGE_TOOL
        target = poses[result.pose_index]
        assert np.linalg.norm(T_base_tool[:3, 3] - target[:3, 3]) <= FAST.position_tolerance_m
        angle = rotation_angle_between(T_base_tool[:3, :3], target[:3, :3])
        assert angle <= FAST.angle_tolerance_rad
        assert len(result.frame_numbers) == FAST.frames_per_pose
        # The rig's frame n is measured at n / 60 s: every frame after the settle time.
        assert result.frame_numbers[0] / 60.0 >= reached_s[result.pose_index] + FAST.settle_s


def test_progress_reports_the_spread_of_the_last_sampled_pose():
    rig = Rig()
    state = started(rig)
    assert run.calibration_progress(state).spread_mm is None
    step, _ = drive(rig, state, FAST, until=lambda s: s.progress.samples_taken == 1)
    assert 0.0 < step.progress.spread_mm < 0.3
    assert 0.0 < step.progress.spread_deg < 0.2
    assert step.progress.message == "moving to pose 2/8"
    assert any(e.startswith("pose 1/8 sampled: 10 frames, spread") for e in step.events)


# --------------------------------------------------------------------------- skips and faults


def test_a_pose_where_the_marker_is_hidden_is_skipped_and_the_run_still_ends_done():
    rig = Rig()

    def hide_pose_3(rig: Rig, state) -> None:
        rig.hidden = state.pose_index == 2

    last, log = drive(rig, started(rig), FAST, before=hide_pose_3)
    assert last.progress.stage is run.CalibrationStage.DONE
    assert last.state.skipped == (run.SkippedPose(2, "coil marker not visible for 2.0 s"),)
    assert "pose 3/8 skipped: coil marker not visible for 2.0 s" in events(log)
    assert [r.pose_index for r in last.state.results] == [0, 1, 3, 4, 5, 6, 7]
    assert len(run.samples(last.state)) == 7


def test_too_many_skipped_poses_fail_as_soon_as_min_samples_is_out_of_reach():
    rig = Rig()
    poses = shell(7)

    def hide_first_two(rig: Rig, state) -> None:
        rig.hidden = state.pose_index < 2

    last, _ = drive(rig, started(rig, poses), FAST, before=hide_first_two)
    assert last.progress.stage is run.CalibrationStage.FAILED
    assert last.progress.pose_index == 2  # right after the second skip, not at the end
    assert last.commands == (StopL(FAST.stop_deceleration_mps2),)
    assert "0 usable pose(s) of 7 (2 skipped) and 5 left, at least 6" in last.state.cause
    with pytest.raises(InvalidInput, match="run is failed"):
        run.samples(last.state)


def test_a_collision_force_fails_the_run_with_a_stop_relative_to_the_start_force():
    rig = Rig(force=np.array([0.0, 0.0, -15.0]))  # payload and bias at the start: not contact
    state = started(rig)

    def bump_at_pose_2(rig: Rig, state) -> None:
        if state.pose_index == 1 and state.stage is run.CalibrationStage.MOVING:
            rig.force = np.array([0.0, 0.0, -15.0]) + np.array([21.0, 0.0, 0.0])

    last, log = drive(rig, state, FAST, before=bump_at_pose_2)
    assert last.progress.stage is run.CalibrationStage.FAILED
    assert last.commands == (StopL(FAST.stop_deceleration_mps2),)
    assert last.state.cause.startswith("calibration failed at pose 2/8: contact force 21.0 N")
    assert last.state.cause in last.events
    assert all(step.progress.stage is not run.CalibrationStage.FAILED for step in log[:-1])


def test_a_pose_not_reached_in_time_fails_naming_the_pose():
    rig = Rig(frozen=True)  # the robot never moves
    params = replace(FAST, pose_timeout_s=3.0)
    state = started(rig, params=params)
    last, _ = drive(rig, state, params)
    assert last.progress.stage is run.CalibrationStage.FAILED
    assert last.state.cause.startswith("calibration failed at pose 1/8: timed out")
    assert "stage moving" in last.state.cause
    t_limit = state.plan.duration + 3.0
    assert rig.t == pytest.approx(t_limit + PERIOD, abs=2 * PERIOD)


def test_the_tcp_leaving_the_workspace_fails_the_run():
    workspace = Workspace(np.array([-1.0, -1.0, 0.0]), np.array([1.0, 1.0, 1.2]), 1.5)
    params = replace(FAST, workspace=workspace)
    rig = Rig()
    state = started(rig, params=params)

    def kick(rig: Rig, state) -> None:
        if state.pose_index == 1:
            rig.T = rig.T.copy()
            rig.T[2, 3] = 1.3

    last, _ = drive(rig, state, params, before=kick)
    assert last.progress.stage is run.CalibrationStage.FAILED
    assert "outside the workspace box" in last.state.cause


def test_a_measured_speed_above_the_calibration_limit_fails_the_run():
    rig = Rig()
    state = started(rig)
    fast = rig.measurement()
    fast = replace(fast, tcp_speed_mps=0.11)
    step = run.calibration_step(state, fast, FAST)
    assert step.progress.stage is run.CalibrationStage.FAILED
    assert "TCP speed 110.0 mm/s above the 100 mm/s calibration limit" in step.state.cause


def test_robot_motion_while_sampling_drops_the_frames_and_settles_again():
    rig = Rig()
    state = started(rig)
    step, _ = drive(
        rig, state, FAST, until=lambda s: len(s.state.readings) >= 3 and s.state.pose_index == 0
    )
    moving = replace(rig.measurement(), tcp_speed_mps=0.01)
    number_at_move = rig.frame().frame_number
    step = run.calibration_step(step.state, moving, FAST)
    assert step.progress.stage is run.CalibrationStage.SETTLING
    assert step.state.readings == ()
    assert step.events == ("pose 1/8: the robot moved while sampling; settling again",)
    last, _ = drive(rig, step.state, FAST, until=lambda s: s.progress.samples_taken == 1)
    first = last.state.results[0].frame_numbers[0]
    assert first / 60.0 >= number_at_move / 60.0 + FAST.settle_s  # all taken afresh


def test_cancel_stops_the_robot_and_later_steps_command_nothing():
    rig = Rig()
    step, _ = drive(rig, started(rig), FAST, until=lambda s: s.progress.samples_taken == 2)
    cancelled = run.cancel_calibration_run(step.state, "operator pressed Stop")
    assert cancelled.commands == (StopL(FAST.stop_deceleration_mps2),)
    assert cancelled.progress.stage is run.CalibrationStage.CANCELLED
    assert cancelled.events == ("calibration cancelled at pose 3/8: operator pressed Stop",)
    again = run.cancel_calibration_run(cancelled.state, "twice")
    assert again.commands == () and again.state.cause == cancelled.state.cause
    later = run.calibration_step(cancelled.state, rig.measurement(), FAST)
    assert later.commands == () and later.events == ()
    with pytest.raises(InvalidInput, match="run is cancelled; samples are available once"):
        run.samples(cancelled.state)


# --------------------------------------------------------------------------- start and params


def test_start_refuses_fewer_poses_than_min_samples():
    rig = Rig()
    with pytest.raises(InvalidInput, match="at least min_samples = 6 poses, got 5"):
        started(rig, shell()[:5])


def test_start_refuses_a_pose_that_is_not_rigid():
    poses = shell().copy()
    poses[4, :3, :3] *= 1.01
    with pytest.raises(InvalidTransform, match=r"poses_T_base_tool\[4\]"):
        started(Rig(), poses)


def test_start_refuses_a_pose_outside_the_workspace():
    workspace = Workspace(np.array([-1.0, -1.0, 0.0]), np.array([1.0, 1.0, 1.2]), 1.5)
    poses = shell().copy()
    poses[5, 2, 3] = 1.3
    with pytest.raises(InvalidInput, match="pose 6/8 is outside the workspace"):
        started(Rig(), poses, replace(FAST, workspace=workspace))


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"speed_mps": 0.15}, r"speed_mps must be in \(0, 0.1\]"),
        ({"angular_speed_rps": 0.6}, r"angular_speed_rps must be in \(0, 0.5\]"),
        ({"force_abort_n": 50.0}, r"force_abort_n must be in \(0, 45\]"),
        ({"min_samples": 5}, r"min_samples must be an int in \[6, 1000\]"),
        ({"frames_per_pose": True}, "frames_per_pose must be an int"),
        ({"pose_timeout_s": 2.5}, "pose_timeout_s must exceed settle_s"),
        ({"speed_abort_mps": 0.04}, r"speed_abort_mps must be in \[0.05, 0.25\]"),
        ({"settle_s": math.nan}, "settle_s must be finite"),
        ({"coil_tool": ""}, "coil_tool must be a non-empty"),
    ],
)
def test_parameters_are_validated_with_their_bounds(change, match):
    with pytest.raises(InvalidInput, match=match):
        run.CalibrationRunParams(**change)


# --------------------------------------------------------------------------- combining frames


def _reading(number: int, offset_m=(0.0, 0.0, 0.0), rotvec=(0.0, 0.0, 0.0)) -> run.MarkerReading:
    T_cam_marker = make_transform(rotvec_to_matrix(np.array(rotvec)), np.array(offset_m))
    return run.MarkerReading(number, T_cam_marker, START)


def test_combining_identical_frames_gives_that_pose_with_zero_spread():
    readings = tuple(_reading(n, (0.1, 0.2, 1.5), (0.1, 0.0, 0.0)) for n in range(5))
    result = run.combine_readings(readings, T_TOOL_FLANGE, 4)
    np.testing.assert_allclose(result.sample.T_cam_marker, readings[0].T_cam_marker, atol=1e-12)
    np.testing.assert_allclose(result.sample.T_base_flange, START @ T_TOOL_FLANGE, atol=1e-12)
    assert result.spread_mm == pytest.approx(0.0, abs=1e-9) and result.frames_rejected == 0
    assert result.pose_index == 4 and result.frame_numbers == (0, 1, 2, 3, 4)


def test_combining_leaves_out_a_frame_far_from_the_others():
    rng = np.random.default_rng(1)
    readings = [_reading(n, rng.normal(0.0, 0.05e-3, 3)) for n in range(9)]
    readings.append(_reading(9, (3e-3, 0.0, 0.0)))  # a bumped marker: 3 mm off
    result = run.combine_readings(tuple(readings), T_TOOL_FLANGE, 0)
    assert result.frames_rejected == 1
    assert np.linalg.norm(result.sample.T_cam_marker[:3, 3]) < 0.1e-3
    assert result.spread_mm < 0.15


# --------------------------------------------------------------------------- pose sets


def test_poses_ahead_aim_the_coil_at_the_point_ahead_within_the_tilt():
    poses = shell(12)
    centre = START[:3, 3] + 0.3 * START[:3, 2]
    for T in poses:
        flange = T @ T_TOOL_FLANGE
        to_centre = centre - flange[:3, 3]
        r = np.linalg.norm(to_centre)
        assert 0.41 - 0.05 - 1e-9 <= r <= 0.41 + 0.05 + 1e-9  # 0.3 m + the 0.11 m coil
        tilt = math.acos(float(T[:3, 2] @ to_centre) / r)
        assert tilt <= math.radians(10.0) + 1e-9
        seen_from = math.acos(float((flange[:3, 3] - centre) @ -START[:3, 2]) / r)
        assert seen_from <= math.radians(40.0) + 1e-9


def test_the_shell_ahead_is_centred_on_the_present_pose_and_keeps_its_roll():
    poses = run.calibration_poses_ahead(
        START,
        6,
        np.random.default_rng(0),
        T_tool_flange=T_TOOL_FLANGE,
        radius_spread_m=0.0,
        cone_half_angle_rad=1e-3,
        tilt_max_rad=0.0,
        roll_max_rad=0.0,
        diversity=run.PoseDiversityParams(0.0, 0.0, 0.0),
    )
    for T in poses:
        assert np.linalg.norm(T[:3, 3] - START[:3, 3]) < 0.5e-3
        assert rotation_angle_between(T[:3, :3], START[:3, :3]) < 2e-3


def test_poses_ahead_are_deterministic_for_a_seed_and_refuse_a_bad_spread():
    np.testing.assert_array_equal(shell(8, seed=5), shell(8, seed=5))
    with pytest.raises(InvalidInput, match="radius_spread_m must be in"):
        run.calibration_poses_ahead(
            START,
            8,
            np.random.default_rng(0),
            0.3,
            T_tool_flange=T_TOOL_FLANGE,
            radius_spread_m=0.5,
        )


# --------------------------------------------------------------------------- properties


def _nearby_poses(rng: np.random.Generator, count: int, reach_m: float, turn_rad: float):
    poses = []
    for _ in range(count):
        R = rotvec_to_matrix(rng.uniform(-turn_rad, turn_rad, 3)) @ START[:3, :3]
        poses.append(make_transform(R, START[:3, 3] + rng.uniform(-reach_m, reach_m, 3)))
    return np.array(poses)


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    speed=st.floats(0.005, 0.1),
    angular=st.floats(0.02, 0.5),
    gain=st.floats(0.5, 20.0),
    slip=st.floats(0.0, 2.0),
    kick_m=st.floats(0.0, 0.05),
)
def test_commanded_speeds_never_exceed_the_caps(seed, speed, angular, gain, slip, kick_m):
    """Whatever the robot does with the commands (slow, fast, kicked off its path), every
    commanded linear and angular speed stays within the caps."""
    rng = np.random.default_rng(seed)
    params = run.CalibrationRunParams(
        speed_mps=speed,
        angular_speed_rps=angular,
        position_gain=gain,
        rotation_gain=gain,
        settle_s=0.02,
        frames_per_pose=1,
    )
    rig = Rig(rng=rng)
    state = started(rig, _nearby_poses(rng, 6, 0.2, 1.5), params)
    for i in range(1500):
        step = run.calibration_step(state, rig.measurement(), params)
        for command in step.commands:
            if isinstance(command, SpeedL):
                assert np.linalg.norm(command.twist_base[:3]) <= speed * (1 + 1e-12)
                assert np.linalg.norm(command.twist_base[3:]) <= angular * (1 + 1e-12)
        rig.execute(step.commands)
        rig.twist = rig.twist * slip  # the robot follows badly
        if i % 250 == 0:
            rig.T = rig.T.copy()
            rig.T[:3, 3] += rng.uniform(-kick_m, kick_m, 3)
        state = step.state
        if state.stage in run.FINAL_STAGES:
            break


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    disruption=st.sampled_from(["cancel", "force", "speed", "freeze", "none"]),
    at_cycle=st.integers(0, 3000),
)
def test_no_motion_is_ever_commanded_once_done_failed_or_cancelled(seed, disruption, at_cycle):
    rng = np.random.default_rng(seed)
    params = run.CalibrationRunParams(
        speed_mps=0.1, settle_s=0.05, frames_per_pose=2, pose_timeout_s=2.5, marker_wait_s=0.5
    )
    rig = Rig(rng=rng)
    state = started(rig, _nearby_poses(rng, 6, 0.02, 0.1), params)
    final_at = None
    for i in range(6000):
        measurement = rig.measurement()
        if i >= at_cycle and disruption == "force":
            measurement = replace(measurement, wrench_base=np.array([0, 0, 30.0, 0, 0, 0]))
        if i >= at_cycle and disruption == "speed":
            measurement = replace(measurement, tcp_speed_mps=0.2)
        rig.frozen = i >= at_cycle and disruption == "freeze"
        rig.hidden = bool(rng.uniform() < 0.3)
        if i == at_cycle and disruption == "cancel":
            step = run.cancel_calibration_run(state, "stop")
        else:
            step = run.calibration_step(state, measurement, params)
        if final_at is None and step.state.stage in run.FINAL_STAGES:
            final_at = i
            assert step.commands == (StopL(params.stop_deceleration_mps2),)
        elif final_at is not None:
            assert step.commands == () and step.events == ()
            assert step.state is state  # nothing changes any more
        rig.execute(step.commands)
        state = step.state
        if final_at is not None and i > final_at + 50:
            break
    assert final_at is not None


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    frames_per_pose=st.integers(1, 6),
    steps=st.lists(st.sampled_from([0, 0, 0, 0, 1, 1, 2, 5, -4]), min_size=50, max_size=50),
)
def test_samples_come_only_from_distinct_fresh_frames_with_the_marker_seen(
    seed, frames_per_pose, steps
):
    """With a tracker whose frame number repeats, jumps and runs backwards, and a marker that
    comes and goes, each sample's frames have increasing numbers, all above every number seen
    before its sampling began, and all showed the marker."""
    rng = np.random.default_rng(seed)
    params = run.CalibrationRunParams(
        settle_s=0.01, frames_per_pose=frames_per_pose, marker_wait_s=0.3, pose_timeout_s=5.0
    )
    T = START
    visible = {}
    number = 0

    def frame(number: int) -> TrackerFrame:
        seen = visible.setdefault(number, bool(rng.uniform() < 0.7))
        coil = ToolPose(T_CAM_BASE @ T @ T_TOOL_FLANGE, 0.1e-3, ToolStatus.OK)
        return TrackerFrame(number, 0.0, 0, {"coil": coil if seen else MISSING_TOOL})

    poses = np.array([START] * 6)  # at the pose already: sampling starts at once
    t = 0.0
    measurement = measure(t, matrix_to_ur_pose(T), np.zeros(6), np.zeros(6), frame(number))
    state = run.start_calibration_run(poses, T_TOOL_FLANGE, params, measurement)
    seen_max = number
    floor_at_sampling = {}
    for i in range(3000):
        number = max(number + steps[i % len(steps)], 0)
        t += PERIOD
        measurement = measure(t, matrix_to_ur_pose(T), np.zeros(6), np.zeros(6), frame(number))
        step = run.calibration_step(state, measurement, params)
        if (
            step.state.stage is run.CalibrationStage.SAMPLING
            and state.stage is not run.CalibrationStage.SAMPLING
        ):
            floor_at_sampling[step.state.pose_index] = max(seen_max, number)
        seen_max = max(seen_max, number)
        state = step.state
        if state.stage in run.FINAL_STAGES:
            break
    for result in state.results:
        numbers = result.frame_numbers
        assert len(numbers) == frames_per_pose
        assert all(a < b for a, b in itertools.pairwise(numbers))
        assert numbers[0] > floor_at_sampling[result.pose_index]
        assert all(visible[n] for n in numbers)
