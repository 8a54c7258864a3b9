"""The twin's UR controller (sim.ur.TwinRobot), its constants (sim.ur_params) and the wrist F/T
model (sim.ftsensor): Cartesian motion, force mode free and against the head, the F/T errors,
the script state, the watchdog, protective stops, determinism.

Frames: base = MuJoCo world = UR base; tool = coil-floor centre, +z into the head. Wrenches are
tool-on-environment (+ tool z = pressing into the head). Units: m, rad, s, N, N·m.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import re

import numpy as np
import pytest
from support import twin

from control import frames
from control.errors import InvalidInput
from control.robot.protocol import CONTROL_PERIOD_S, Robot, RuntimeState, SafetyMode
from sim import ur
from sim.ftsensor import FTSensorParams, WristFTSensor
from sim.ur_params import URControllerParams

NOISELESS = FTSensorParams(
    noise_force_n=0.0,
    noise_torque_nm=0.0,
    bias_force_n=0.0,
    bias_torque_nm=0.0,
    drift_force_n_per_s=0.0,
    drift_torque_nm_per_s=0.0,
)
"""A perfect F/T sensor (only payload compensation and the lever to the TCP)."""
PAPER_SELECTION = np.array([1.0, 1.0, 1.0, 1.0, 1.0, 0.0])
"""SPEC §4: compliant in all tool axes but the rotation about the coil axis."""
PAPER_LIMITS = np.array([0.05, 0.05, 0.05, 0.5, 0.5, math.radians(1.0)])


def robot_at_home(params: URControllerParams | None = None, seed: int = 0) -> ur.TwinRobot:
    m, d = twin.home_scene()
    return ur.TwinRobot(m, d, params, seed=seed)


def run(robot: ur.TwinRobot, periods: int) -> None:
    for _ in range(periods):
        robot.wait_period(robot.init_period())


def rotation_base_tool(robot: ur.TwinRobot) -> np.ndarray:
    return frames.rotvec_to_matrix(robot.tcp_pose()[3:])


def no_warnings(robot: ur.TwinRobot) -> bool:
    return twin.warnings_raised(robot.data) == [0] * len(robot.data.warning)


# ----------------------------------------------------------------------------- protocol, time


def test_twin_robot_satisfies_the_robot_protocol_and_starts_just_uploaded():
    robot = robot_at_home()
    assert isinstance(robot, Robot)
    status = robot.status()
    assert status.runtime_state is RuntimeState.PLAYING
    assert status.safety_mode is SafetyMode.NORMAL
    assert status.can_move and not status.protective_stopped
    assert (robot.gain_scaling, robot.damping) == (0.5, 0.025)  # the ur_rtde script's values


def test_wait_period_advances_exactly_one_period_and_calls_listeners_every_step():
    robot = robot_at_home()
    times: list[float] = []

    def listener(t: float, data) -> None:
        assert data is robot.data
        times.append(t)

    robot.add_physics_listener(listener)
    t0 = robot.init_period()
    robot.wait_period(t0)
    robot.wait_period(t0)  # lock step: t_start does not change the advance
    assert robot.init_period() == pytest.approx(t0 + 2 * CONTROL_PERIOD_S, abs=1e-12)
    np.testing.assert_allclose(np.diff([t0, *times]), 0.001, atol=1e-12)
    robot.remove_physics_listener(listener)
    run(robot, 1)
    assert len(times) == 4
    with pytest.raises(InvalidInput, match="listener was not added"):
        robot.remove_physics_listener(print)


def test_arm_holds_still_at_rest_without_warnings():
    robot = robot_at_home()
    q0 = robot.joint_positions()
    run(robot, 250)
    np.testing.assert_allclose(robot.joint_positions(), q0, atol=1e-9)
    np.testing.assert_allclose(robot.tcp_speed(), 0.0, atol=1e-9)
    assert no_warnings(robot)


def test_paced_mode_gives_the_same_trajectory_as_lock_step():
    readings = []
    for paced in (False, True):
        m, d = twin.home_scene()
        robot = ur.TwinRobot(m, d, seed=5, paced=paced)
        robot.speed_l(np.array([0.0, 0.0, 0.02, 0.0, 0.0, 0.0]), 1.0, 0.0)
        run(robot, 10)
        readings.append(np.concatenate([robot.tcp_pose(), robot.tcp_force()]))
    np.testing.assert_array_equal(readings[0], readings[1])


def test_a_deep_copy_of_the_robot_moves_exactly_like_the_original():
    """The experiments branch runs from deep copies of the twin: a copy must compute its own
    Jacobian (IK, TCP speed) as it moves, not keep the one it had when copied."""
    m, d = twin.home_scene()
    original = ur.TwinRobot(m, d, seed=5)
    run(original, 5)
    clone = copy.deepcopy(original)
    for robot in (original, clone):
        robot.speed_l(np.array([0.04, -0.02, 0.03, 0.0, 0.0, 0.2]), 1.0, 0.0)
        run(robot, 200)
    np.testing.assert_array_equal(clone.tcp_pose(), original.tcp_pose())
    np.testing.assert_array_equal(clone.tcp_speed(), original.tcp_speed())
    assert np.linalg.norm(original.tcp_speed()[:3]) > 0.01


# ----------------------------------------------------------------------------- Cartesian motion


def test_speed_l_reaches_the_twist_within_the_acceleration_limit_on_a_straight_line():
    robot = robot_at_home()
    p0, R0 = robot.tcp_pose()[:3], rotation_base_tool(robot)
    command = np.array([0.05, 0.02, -0.03, 0.0, 0.0, 0.0])
    acceleration = 0.5
    assert robot.speed_l(command, acceleration, 0.0)
    positions, speeds = [], []
    for _ in range(250):
        run(robot, 1)
        positions.append(robot.tcp_pose()[:3])
        speeds.append(robot.tcp_speed())
    speeds_arr, moved = np.array(speeds), np.array(positions) - p0
    t = CONTROL_PERIOD_S * np.arange(1, 251)
    # |v| ramps no faster than a·t (plus the servos' small lag), then holds the command.
    assert np.all(np.linalg.norm(speeds_arr[:, :3], axis=1) <= acceleration * t + 5e-4)
    assert np.linalg.norm(speeds_arr[30, :3]) == pytest.approx(acceleration * t[30], rel=0.05)
    np.testing.assert_allclose(speeds_arr[-1], command, atol=5e-5)
    direction = command[:3] / np.linalg.norm(command[:3])
    off_line = moved - np.outer(moved @ direction, direction)
    assert np.max(np.linalg.norm(off_line, axis=1)) < 5e-5  # straight within 0.05 mm
    assert frames.rotation_angle_between(R0, rotation_base_tool(robot)) < 1e-4
    assert robot.speed_stop(1.0)
    assert np.linalg.norm(robot.tcp_speed()[:3]) <= ur.REST_SPEED
    assert no_warnings(robot)


def test_speed_l_with_a_time_decelerates_to_rest_after_it():
    robot = robot_at_home()
    assert robot.speed_l(np.array([0.0, 0.03, 0.0, 0.0, 0.0, 0.1]), 1.0, 0.1)
    run(robot, 40)
    assert robot.tcp_speed()[1] > 0.02
    run(robot, 100)
    np.testing.assert_allclose(robot.tcp_speed(), 0.0, atol=1e-3)


def test_move_l_reaches_the_target_pose_within_a_tenth_of_a_millimetre():
    robot = robot_at_home()
    start = frames.ur_pose_to_matrix(robot.tcp_pose())
    turn = frames.rotvec_to_matrix(np.array([0.1, 0.05, -0.2]))
    goal = frames.make_transform(start[:3, :3] @ turn, start[:3, 3] + [0.05, -0.03, 0.02])
    t0 = robot.init_period()
    assert robot.move_l(frames.matrix_to_ur_pose(goal), 0.1, 0.5)
    reached = frames.ur_pose_to_matrix(robot.tcp_pose())
    assert np.linalg.norm(reached[:3, 3] - goal[:3, 3]) < 1e-4
    assert math.degrees(frames.rotation_angle_between(reached[:3, :3], goal[:3, :3])) < 0.05
    # The 0.229 rad turn at 0.1 rad/s and 0.5 rad/s² (2.49 s) outlasts the 62 mm line (0.82 s):
    # the rotation sets the profile, and the move ends within a few periods of it.
    assert robot.init_period() - t0 == pytest.approx(0.2291 / 0.1 + 0.1 / 0.5, abs=0.02)
    assert no_warnings(robot)


def test_servo_l_moves_toward_the_pose_and_stays_there():
    robot = robot_at_home()
    goal = robot.tcp_pose()
    goal[:3] += [0.0, 0.01, -0.01]
    for _ in range(150):
        assert robot.servo_l(goal, 0.0, 0.0, CONTROL_PERIOD_S, 0.03, 300.0)
        run(robot, 1)
    # First-order approach with τ = lookahead 0.03 s: after 0.3 s within e^-10 of 14 mm.
    np.testing.assert_allclose(robot.tcp_pose()[:3], goal[:3], atol=1e-5)
    np.testing.assert_allclose(robot.tcp_speed(), 0.0, atol=1e-3)


def test_motion_profile_is_trapezoidal_or_triangular_and_ends_at_the_distance():
    # 0.1 m at 0.1 m/s, 0.5 m/s²: 0.2 s ramps, 1.2 s in all; 0.01 m is triangular (0.283 s).
    assert ur._profile_duration(0.1, 0.1, 0.5) == pytest.approx(1.2)
    assert ur._profile_duration(0.01, 0.1, 0.5) == pytest.approx(2.0 * math.sqrt(0.02))
    assert ur._trapezoid(0.1, 0.1, 0.5, 0.6) == pytest.approx((0.5, 1.0))
    assert ur._trapezoid(0.1, 0.1, 0.5, 0.1) == pytest.approx((0.025, 0.5))
    assert ur._trapezoid(0.1, 0.1, 0.5, 1.3) == (1.0, 0.0)


# ----------------------------------------------------------------------------- force mode


def test_force_mode_in_free_space_is_capped_by_the_limit_and_holds_other_axes():
    robot = robot_at_home(URControllerParams())
    assert robot.force_mode_set_damping(0.1) and robot.force_mode_set_gain_scaling(1.0)
    assert robot.zero_ft_sensor()
    pose0 = robot.tcp_pose()
    T0 = frames.ur_pose_to_matrix(pose0)
    selection = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    limits = np.array([1e-3, 1e-3, 0.02, 0.01, 0.01, 0.01])
    wrench = np.array([0.0, 0.0, 40.0, 0.0, 0.0, 0.0])  # free terminal speed 44 mm/s
    worst = np.zeros(6)
    for _ in range(300):
        assert robot.force_mode(pose0, selection, wrench, 2, limits)
        run(robot, 1)
        T = frames.ur_pose_to_matrix(robot.tcp_pose())
        offset = T0[:3, :3].T @ (T[:3, 3] - T0[:3, 3])
        tilt = T0[:3, :3].T @ frames.matrix_to_rotvec(T[:3, :3] @ T0[:3, :3].T)
        worst = np.maximum(worst, np.abs(np.concatenate([offset, tilt])))
    v_tool = T0[:3, :3].T @ robot.tcp_speed()[:3]
    assert v_tool[2] == pytest.approx(0.02, abs=2e-4)  # along tool +z, at the limit
    assert robot.status().safety_mode is SafetyMode.NORMAL
    assert np.all(worst[:2] < 5e-5) and np.all(worst[3:] < 2e-4)  # held: < 0.05 mm, 0.01°
    assert robot.force_mode_stop()
    assert not robot.in_force_mode
    assert np.linalg.norm(robot.tcp_speed()[:3]) <= ur.REST_SPEED
    assert no_warnings(robot)


@pytest.mark.parametrize(
    ("damping", "gain"),
    [(0.1, 1.0), (0.025, 0.5)],
    ids=["paper", "just-uploaded"],
)
def test_free_space_force_mode_speed_is_the_admittance_terminal_speed(damping, gain):
    # The exact discretization's terminal speed is g·F/c with c = M·d/τ_d (sim.ur docstring):
    # 5 mm/s for the paper's values, 10 mm/s for the script's (a controller that forgets to
    # re-apply 1.0 / 0.1 moves twice as fast).
    params = URControllerParams(ft=NOISELESS)
    robot = robot_at_home(params)
    assert robot.force_mode_set_damping(damping) and robot.force_mode_set_gain_scaling(gain)
    robot.zero_ft_sensor()
    pose0 = robot.tcp_pose()
    for _ in range(400):
        robot.force_mode(pose0, PAPER_SELECTION, np.array([0, 0, 5.0, 0, 0, 0]), 2, PAPER_LIMITS)
        run(robot, 1)
    c = params.virtual_mass_kg * damping / params.damping_time_constant_s
    expected = gain * 5.0 / c
    v_tool = rotation_base_tool(robot).T @ robot.tcp_speed()[:3]
    assert v_tool[2] == pytest.approx(expected, rel=0.01)
    assert expected == pytest.approx(0.005 if damping == 0.1 else 0.010, rel=1e-3)


def test_force_mode_against_the_head_settles_at_the_commanded_force():
    """The coil 2 mm above the vertex, tool +z down. Zeroed out of contact, then 10 N into the
    head with the paper's damping 0.1 and gain 1.0: the tool-z reading averages 10 N over the
    last 0.5 s (tolerance 0.3 N: the admittance integrates the error, and 250 samples of
    0.5 N noise with ~1 N of rocking average to ~0.1 N), and the head really carries ~10 N
    (within 1.5 N: the zeroing sample's noise and the drift shift the truth, not the reading)."""
    m, d = twin.above_head_scene(0.002)
    robot = ur.TwinRobot(m, d, seed=3)
    run(robot, 25)
    assert d.ncon == 0
    assert robot.force_mode_set_damping(0.1) and robot.force_mode_set_gain_scaling(1.0)
    assert robot.zero_ft_sensor()
    force_tool, on_head = [], []
    wrench = np.array([0.0, 0.0, 10.0, 0.0, 0.0, 0.0])
    for _ in range(750):
        t = robot.init_period()
        assert robot.force_mode(robot.tcp_pose(), PAPER_SELECTION, wrench, 2, PAPER_LIMITS)
        robot.wait_period(t)
        force_tool.append(rotation_base_tool(robot).T @ robot.tcp_force()[:3])
        on_head.append(twin.contact_force_on_head_n(m, d))
    last = np.array(force_tool[-250:])
    assert d.ncon >= 1
    assert last[:, 2].mean() == pytest.approx(10.0, abs=0.3)
    # Tool-on-environment: +10 N along tool z (down) is the coil pressing the head down.
    assert np.array(on_head[-250:])[:, 2].mean() == pytest.approx(-10.0, abs=1.5)
    assert robot.status().safety_mode is SafetyMode.NORMAL
    assert no_warnings(robot)


def test_force_beyond_the_protective_limit_stops_the_robot():
    m, d = twin.above_head_scene(0.002)
    robot = ur.TwinRobot(m, d, URControllerParams(protective_force_limit_n=5.0), seed=3)
    robot.zero_ft_sensor()
    wrench = np.array([0.0, 0.0, 10.0, 0.0, 0.0, 0.0])
    for _ in range(400):
        if not robot.force_mode(robot.tcp_pose(), PAPER_SELECTION, wrench, 2, PAPER_LIMITS):
            break
        run(robot, 1)
    assert robot.status().protective_stopped
    assert "exceeds 5 N" in robot.last_error
    assert not robot.in_force_mode


def test_a_held_axis_pushed_beyond_its_deviation_limit_protective_stops():
    robot = robot_at_home()
    pose0 = robot.tcp_pose()
    limits = np.array([1e-4, 1e-4, 0.05, 0.5, 0.5, 0.1])  # x, y held within 0.1 mm
    selection = np.array([0.0, 0.0, 1.0, 1.0, 1.0, 1.0])
    robot.data.xfrc_applied[robot.handles.coil_body, :3] = [0.0, 100.0, 0.0]  # a 100 N shove
    for _ in range(100):
        if not robot.force_mode(pose0, selection, np.zeros(6), 2, limits):
            break
        run(robot, 1)
    assert robot.status().protective_stopped
    assert "force-mode deviation" in robot.last_error


@pytest.mark.parametrize("force_type", [1, 3])
def test_force_mode_types_other_than_2_are_refused_with_a_reason(force_type):
    robot = robot_at_home()
    pose = robot.tcp_pose()
    assert not robot.force_mode(pose, PAPER_SELECTION, np.zeros(6), force_type, PAPER_LIMITS)
    assert f"type {force_type} is not emulated" in robot.last_error
    assert not robot.in_force_mode


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda r: r.force_mode_set_damping(1.5), r"1.5 is outside \[0, 1\]"),
        (lambda r: r.force_mode_set_damping(-0.01), r"outside \[0, 1\]"),
        (lambda r: r.force_mode_set_gain_scaling(2.5), r"2.5 is outside \[0, 2\]"),
    ],
)
def test_damping_and_gain_outside_ur_ranges_are_refused_and_unchanged(call, match):
    robot = robot_at_home()
    assert not call(robot)
    assert re.search(match, robot.last_error)
    assert (robot.gain_scaling, robot.damping) == (0.5, 0.025)
    assert robot.force_mode_set_damping(1.0) and robot.force_mode_set_gain_scaling(2.0)


def test_motion_commands_are_refused_during_force_mode():
    robot = robot_at_home()
    pose = robot.tcp_pose()
    assert robot.force_mode(pose, PAPER_SELECTION, np.zeros(6), 2, PAPER_LIMITS)
    assert not robot.speed_l(np.zeros(6), 1.0, 0.0)
    assert "force mode is active" in robot.last_error
    assert not robot.move_l(pose, 0.1, 1.0)
    assert not robot.servo_l(pose, 0.0, 0.0, 0.002, 0.1, 300.0)
    assert robot.stop_l(1.0)  # a stop always stops, force mode included
    assert not robot.in_force_mode
    assert robot.speed_l(np.zeros(6), 1.0, 0.0)


# ----------------------------------------------------------------------------- F/T sensor


def ft_samples(robot: ur.TwinRobot, periods: int) -> np.ndarray:
    """Readings (periods, 6) in tool axes, force then torque about the TCP."""
    out = []
    for _ in range(periods):
        run(robot, 1)
        R = rotation_base_tool(robot)
        w = robot.tcp_force()
        out.append(np.concatenate([R.T @ w[:3], R.T @ w[3:]]))
    return np.array(out)


def test_payload_compensation_removes_the_coil_weight_in_any_orientation():
    robot = robot_at_home(URControllerParams(ft=NOISELESS))
    np.testing.assert_allclose(robot.tcp_force(), 0.0, atol=1e-6)
    goal = frames.ur_pose_to_matrix(robot.tcp_pose())
    goal[:3, :3] = goal[:3, :3] @ frames.rotvec_to_matrix(np.array([0.6, -0.4, 0.3]))
    assert robot.move_l(frames.matrix_to_ur_pose(goal), 0.2, 1.0)
    run(robot, 50)
    np.testing.assert_allclose(robot.tcp_force(), 0.0, atol=1e-3)  # 15 N of weight removed


def test_a_payload_mass_error_reads_as_its_weight_with_the_lever_to_the_tcp():
    error_kg = 0.2
    ft = dataclasses.replace(NOISELESS, payload_mass_error_kg=error_kg)
    robot = robot_at_home(URControllerParams(ft=ft))
    run(robot, 5)
    g = np.array([0.0, 0.0, -9.81])
    wrench = robot.tcp_force()
    np.testing.assert_allclose(wrench[:3], error_kg * g, atol=1e-6)
    # The configured CoM sits 0.055 m along tool z from the flange, the TCP 0.11 m: the weight
    # error acts 0.055 m behind the TCP, along the tool axis (straight down at home): no torque.
    np.testing.assert_allclose(wrench[3:], 0.0, atol=1e-6)
    tilt = frames.ur_pose_to_matrix(robot.tcp_pose())
    tilt[:3, :3] = tilt[:3, :3] @ frames.rotvec_to_matrix(np.array([0.5, 0.0, 0.0]))
    assert robot.move_l(frames.matrix_to_ur_pose(tilt), 0.2, 1.0)
    run(robot, 50)
    c_minus_r = rotation_base_tool(robot) @ np.array([0.0, 0.0, -0.055])
    np.testing.assert_allclose(robot.tcp_force()[3:], np.cross(c_minus_r, error_kg * g), atol=1e-5)


def test_zero_ft_sensor_removes_the_bias():
    ft = FTSensorParams(
        bias_force_n=3.0, bias_torque_nm=0.2, drift_force_n_per_s=0.0, drift_torque_nm_per_s=0.0
    )
    robot = robot_at_home(URControllerParams(ft=ft), seed=11)
    before = ft_samples(robot, 200).mean(axis=0)
    assert np.max(np.abs(before[:3])) > 1.5  # a 3 N-σ bias shows
    assert robot.zero_ft_sensor()
    after = ft_samples(robot, 200).mean(axis=0)
    # Left: the one zeroing sample's noise (σ 0.5 N, 0.06 N·m at the TCP), under 4σ.
    assert np.all(np.abs(after[:3]) < 2.0) and np.all(np.abs(after[3:]) < 0.25)
    assert np.linalg.norm(after[:3]) < 0.5 * np.linalg.norm(before[:3])


def test_noise_statistics_match_the_configured_sigmas_with_the_lever_at_the_tcp():
    ft = dataclasses.replace(FTSensorParams(), drift_force_n_per_s=0.0, drift_torque_nm_per_s=0.0)
    robot = robot_at_home(URControllerParams(ft=ft), seed=2)
    samples = ft_samples(robot, 2000)
    std = samples.std(axis=0)
    np.testing.assert_allclose(std[:3], 0.5, rtol=0.1)
    lever = math.hypot(0.02, 0.11 * 0.5)  # σ_τ and the 0.11 m lever times σ_f
    np.testing.assert_allclose(std[3:5], lever, rtol=0.1)
    assert std[5] == pytest.approx(0.02, rel=0.1)
    # The mean is the drawn bias, moved to the TCP (sensor axes = tool axes here).
    bias = robot.sensor.bias
    expected = np.concatenate([bias[:3], bias[3:] - np.cross([0.0, 0.0, 0.11], bias[:3])])
    assert np.all(np.abs(samples.mean(axis=0) - expected) < 4.0 * std / math.sqrt(2000))


def test_bias_and_drift_draws_match_the_configured_sigmas():
    params = FTSensorParams()
    biases, drifts = [], []
    for seed in range(400):
        sensor = WristFTSensor(
            params,
            np.random.default_rng(seed),
            payload_mass_kg=1.5,
            com_sensor=np.zeros(3),
            tcp_sensor=np.zeros(3),
            gravity_base=np.zeros(3),
        )
        biases.append(sensor.bias)
        drifts.append(sensor.drift_rate)
    bias_std = np.array(biases).std(axis=0)
    np.testing.assert_allclose(bias_std[:3], 1.3, rtol=0.1)
    np.testing.assert_allclose(bias_std[3:], 0.1, rtol=0.1)
    drift_std = np.array(drifts).std(axis=0)
    np.testing.assert_allclose(drift_std[:3], 0.01, rtol=0.1)
    np.testing.assert_allclose(drift_std[3:], 0.0005, rtol=0.1)


def test_drift_grows_linearly_from_the_start():
    ft = dataclasses.replace(NOISELESS, drift_force_n_per_s=0.05)
    robot = robot_at_home(URControllerParams(ft=ft), seed=4)
    run(robot, 500)  # 1 s
    rate = robot.sensor.drift_rate
    np.testing.assert_allclose(
        rotation_base_tool(robot).T @ robot.tcp_force()[:3], rate[:3], atol=1e-6
    )


def test_an_injected_force_drift_ramps_in_sensor_axes_and_zeroing_removes_it_so_far():
    robot = robot_at_home(URControllerParams(ft=NOISELESS), seed=4)
    run(robot, 50)
    assert robot.zero_ft_sensor()
    t0 = robot.init_period()
    robot.sensor.inject_force_drift(t0 + 0.2, 0.4, (0.0, 0.0, -3.0))  # -3 N along z in 0.4 s
    run(robot, 100)  # 0.2 s: not yet
    np.testing.assert_allclose(robot.tcp_force()[:3], 0.0, atol=1e-6)
    run(robot, 100)  # half of the ramp
    tool = rotation_base_tool(robot).T @ robot.tcp_force()[:3]
    np.testing.assert_allclose(tool, [0.0, 0.0, -1.5], atol=0.02)
    run(robot, 300)  # past its end: the full 3 N, and no more
    tool = rotation_base_tool(robot).T @ robot.tcp_force()[:3]
    np.testing.assert_allclose(tool, [0.0, 0.0, -3.0], atol=1e-6)
    assert robot.zero_ft_sensor()
    run(robot, 10)
    np.testing.assert_allclose(robot.tcp_force()[:3], 0.0, atol=1e-6)
    with pytest.raises(InvalidInput, match="duration_s"):
        robot.sensor.inject_force_drift(0.0, -1.0, (0.0, 0.0, 1.0))


def test_same_seed_gives_the_same_force_readings():
    def sequence(seed: int) -> np.ndarray:
        robot = robot_at_home(seed=seed)
        robot.speed_l(np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.0]), 0.5, 0.0)
        readings = []
        for _ in range(60):
            run(robot, 1)
            readings.append(robot.tcp_force())
        return np.array(readings)

    np.testing.assert_array_equal(sequence(7), sequence(7))
    assert not np.array_equal(sequence(7), sequence(8))


# ----------------------------------------------------------------------------- command latency


def _command(pose: np.ndarray, n: int) -> tuple[str, tuple]:
    """Cycle ``n`` of a realtime command sequence, from the TCP pose ``pose`` (6,): speed_l
    with a changing twist, then servo_l toward a pose offset from it, then force mode in free
    space in its frame; the TwinRobot method and its arguments."""
    if n < 60:
        twist = np.array([0.03 * math.sin(0.1 * n), 0.02, -0.01 * math.cos(0.07 * n), 0, 0, 0.1])
        return "speed_l", (twist, 1.0, 0.0)
    if n < 100:
        goal = pose + np.array([0.002, -0.001, 0.001, 0.0, 0.0, 0.0])
        return "servo_l", (goal, 0.0, 0.0, CONTROL_PERIOD_S, 0.1, 300.0)
    wrench = np.array([0.0, 2.0 + 0.05 * (n - 100), 3.0, 0.0, 0.0, 0.0])
    return "force_mode", (pose, PAPER_SELECTION, wrench, 2, PAPER_LIMITS)


def test_with_latency_one_each_command_drives_the_period_after_the_one_it_drives_by_default():
    """L = 1 is L = 0 with every command sent one cycle later: the same trajectory, bit for
    bit, with one idle period first (each command computed once, from the late robot's
    state when it sends it)."""
    prompt = robot_at_home(URControllerParams(command_latency_periods=0), seed=3)
    late = robot_at_home(URControllerParams(command_latency_periods=1), seed=3)
    run(prompt, 1)
    for n in range(150):
        method, args = _command(late.tcp_pose(), n)
        assert getattr(late, method)(*args)
        run(late, 1)
        np.testing.assert_array_equal(late.tcp_pose(), prompt.tcp_pose())
        np.testing.assert_array_equal(late.tcp_force(), prompt.tcp_force())
        assert getattr(prompt, method)(*args)
        run(prompt, 1)
    assert late.in_force_mode and np.linalg.norm(late.tcp_speed()[:3]) > 1e-3
    assert no_warnings(late)


def test_with_latency_a_command_is_validated_and_accepted_or_refused_when_called():
    robot = robot_at_home(URControllerParams(command_latency_periods=1))
    with pytest.raises(InvalidInput, match="twist_base"):
        robot.speed_l(np.array([0.0, math.nan, 0.0, 0.0, 0.0, 0.0]), 1.0, 0.0)
    assert robot.trigger_protective_stop()
    assert not robot.speed_l(np.zeros(6), 1.0, 0.0)
    assert "PROTECTIVE_STOP" in robot.last_error


def test_a_stop_applies_the_commands_in_flight_first_and_a_reupload_drops_them():
    for stop in (
        lambda r: r.stop_l(2.0),
        lambda r: r.speed_stop(2.0),
        ur.TwinRobot.reupload_script,
    ):
        robot = robot_at_home(URControllerParams(command_latency_periods=1))
        assert robot.speed_l(np.array([0.05, 0.0, 0.0, 0.0, 0.0, 0.0]), 1.0, 0.0)
        assert stop(robot)
        run(robot, 20)  # a command left in flight would start the arm here
        assert np.linalg.norm(robot.tcp_speed()) < 1e-6, robot.last_error


def test_with_latency_a_closed_robot_runs_no_period_for_a_refused_command():
    robot = robot_at_home(URControllerParams(command_latency_periods=1))
    robot.close()
    t = robot.init_period()
    assert not robot.stop_l(1.0)
    assert not robot.reupload_script()
    assert robot.init_period() == t


def test_a_command_the_program_no_longer_accepts_when_due_is_dropped_with_the_reason():
    robot = robot_at_home(URControllerParams(command_latency_periods=1))
    assert robot.force_mode(robot.tcp_pose(), PAPER_SELECTION, np.zeros(6), 2, PAPER_LIMITS)
    # Accepted when called (force mode not active yet), refused once force mode took effect.
    assert robot.speed_l(np.array([0.05, 0.0, 0.0, 0.0, 0.0, 0.0]), 1.0, 0.0)
    run(robot, 2)
    assert robot.in_force_mode
    assert robot.last_error == (
        "speed_l dropped before it took effect: speed_l: force mode is active (call "
        "force_mode_stop first)"
    )


# ----------------------------------------------------------------------------- safety, script


def test_watchdog_stop_refuses_commands_until_reupload_which_resets_gain_and_damping():
    robot = robot_at_home()
    assert robot.force_mode_set_damping(0.1) and robot.force_mode_set_gain_scaling(1.0)
    assert robot.set_watchdog(50.0)  # 20 ms
    for _ in range(20):  # kicked every period: keeps running
        assert robot.kick_watchdog()
        run(robot, 1)
    assert robot.speed_l(np.array([0.0, 0.0, 0.02, 0.0, 0.0, 0.0]), 1.0, 0.0)
    run(robot, 12)  # 24 ms without a kick
    status = robot.status()
    assert status.runtime_state is RuntimeState.STOPPED and not status.program_running
    assert not status.can_move and status.safety_mode is SafetyMode.NORMAL
    assert "watchdog" in robot.last_error
    assert not robot.speed_l(np.zeros(6), 1.0, 0.0)
    assert not robot.kick_watchdog() and not robot.zero_ft_sensor()
    run(robot, 100)
    np.testing.assert_allclose(robot.tcp_speed(), 0.0, atol=1e-3)  # braked
    assert robot.reupload_script()
    assert robot.status().can_move
    assert (robot.gain_scaling, robot.damping) == (0.5, 0.025)
    run(robot, 50)  # the new script has no watchdog until it is set again
    assert robot.status().program_running


def test_protective_stop_refuses_commands_until_unlocked_after_5_s_and_reuploaded():
    robot = robot_at_home()
    assert robot.speed_l(np.array([0.02, 0.0, 0.0, 0.0, 0.0, 0.0]), 1.0, 0.0)
    run(robot, 30)
    assert robot.trigger_protective_stop()
    status = robot.status()
    assert status.protective_stopped and not status.can_move
    assert status.safety_mode is SafetyMode.PROTECTIVE_STOP
    pose = robot.tcp_pose()
    refused = [
        robot.speed_l(np.zeros(6), 1.0, 0.0),
        robot.move_l(pose, 0.1, 1.0),
        robot.force_mode(pose, PAPER_SELECTION, np.zeros(6), 2, PAPER_LIMITS),
        robot.zero_ft_sensor(),
        robot.kick_watchdog(),
        robot.reupload_script(),
    ]
    assert not any(refused)
    assert not robot.unlock_protective_stop()
    assert "5 s after the stop" in robot.last_error
    run(robot, 2500)
    np.testing.assert_allclose(robot.tcp_speed(), 0.0, atol=1e-6)
    assert robot.unlock_protective_stop()
    assert not robot.speed_l(np.zeros(6), 1.0, 0.0)  # the script is gone
    assert robot.reupload_script() and robot.speed_l(np.zeros(6), 1.0, 0.0)


def test_close_stops_motion_is_idempotent_and_refuses_later_commands():
    robot = robot_at_home()
    robot.speed_l(np.array([0.0, 0.02, 0.0, 0.0, 0.0, 0.0]), 1.0, 0.0)
    run(robot, 30)
    robot.close()
    assert np.linalg.norm(robot.tcp_speed()[:3]) <= ur.REST_SPEED
    robot.close()
    assert not robot.status().connected
    assert not robot.speed_l(np.zeros(6), 1.0, 0.0)
    assert "not connected" in robot.last_error
    assert not robot.trigger_protective_stop() and not robot.reupload_script()


# ----------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda r, p: r.speed_l(np.array([0, 0, math.nan, 0, 0, 0]), 1.0, 0.0), "finite"),
        (lambda r, p: r.speed_l(np.zeros(5), 1.0, 0.0), r"shape \(6\)"),
        (lambda r, p: r.speed_l(np.zeros(6), 0.0, 0.0), r"acceleration must be in \(0"),
        (lambda r, p: r.speed_l(np.zeros(6), 200.0, 0.0), "150"),
        (lambda r, p: r.move_l(p, 4.0, 1.0), r"speed must be in \(0, 3\]"),
        (lambda r, p: r.servo_l(p, 0.0, 0.0, 0.002, 0.01, 300.0), "lookahead_s"),
        (lambda r, p: r.servo_l(p, 0.0, 0.0, 0.002, 0.1, 50.0), "gain"),
        (
            lambda r, p: r.force_mode(p, np.full(6, 0.5), np.zeros(6), 2, PAPER_LIMITS),
            "selection must hold only 0 and 1",
        ),
        (
            lambda r, p: r.force_mode(p, PAPER_SELECTION, np.zeros(6), 2, -PAPER_LIMITS),
            "limits must be ≥ 0",
        ),
        (
            lambda r, p: r.force_mode(p, PAPER_SELECTION, np.zeros(6), True, PAPER_LIMITS),
            "force_type must be an integer",
        ),
        (
            lambda r, p: r.force_mode(p[:5], PAPER_SELECTION, np.zeros(6), 2, PAPER_LIMITS),
            r"task_frame must have shape",
        ),
        (lambda r, p: r.force_mode_set_damping(math.nan), "damping must be finite"),
        (lambda r, p: r.set_watchdog(0.0), r"min_frequency_hz must be in \(0"),
        (lambda r, p: r.stop_l(-1.0), "deceleration"),
        (lambda r, p: r.wait_period(math.inf), "t_start must be finite"),
    ],
)
def test_malformed_commands_raise_invalid_input(call, match):
    robot = robot_at_home()
    with pytest.raises(InvalidInput, match=match):
        call(robot, robot.tcp_pose())


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: URControllerParams(control_period_s=0.0), r"control_period_s must be in \(0"),
        (lambda: URControllerParams(virtual_mass_kg=-1.0), "virtual_mass_kg"),
        (lambda: URControllerParams(joint_speed_limit=10.0), "joint_speed_limit"),
        (lambda: URControllerParams(ft="sensor"), "ft must be an FTSensorParams"),
        (
            lambda: URControllerParams(command_latency_periods=2),
            "command_latency_periods must be 0 or 1, got 2",
        ),
        (lambda: URControllerParams(command_latency_periods=0.5), "got 0.5"),  # type: ignore[arg-type]
        (lambda: URControllerParams(command_latency_periods=True), "got True"),
        (lambda: FTSensorParams(noise_force_n=-0.1), "noise_force_n"),
        (lambda: FTSensorParams(bias_torque_nm=math.inf), "bias_torque_nm must be finite"),
        (
            lambda: ur.TwinRobot(*twin.home_scene(), URControllerParams(control_period_s=0.0025)),
            "whole multiple of the model timestep",
        ),
        (lambda: ur.TwinRobot(*twin.home_scene(), FTSensorParams()), "URControllerParams"),
        (
            lambda: WristFTSensor(
                FTSensorParams(payload_mass_error_kg=-2.0),
                np.random.default_rng(0),
                payload_mass_kg=1.5,
                com_sensor=np.zeros(3),
                tcp_sensor=np.zeros(3),
                gravity_base=np.zeros(3),
            ),
            "configured payload negative",
        ),
    ],
)
def test_invalid_parameters_are_refused_with_a_message(make, match):
    with pytest.raises(InvalidInput, match=match):
        make()


def test_an_arm_outside_its_joint_limits_is_refused():
    m, d = twin.home_scene()
    d.qpos[0] = 7.0
    with pytest.raises(InvalidInput, match="outside its joint limits"):
        ur.TwinRobot(m, d)
