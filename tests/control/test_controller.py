"""The controller step: approach, contact detection, zeroing, force control, safety reactions.

The robot here is an ideal kinematic one (``speedL`` integrated exactly, force mode moving the
coil along its axis until the wrench balances a linear scalp spring) and the head a sphere:
enough to check the step's logic and its commands without the MuJoCo twin, which tests the
physics separately.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from control import controller as ctl
from control import trajectory as tr
from control.commands import ForceMode, ForceModeStop, SetCompliance, SpeedL, StopL, ZeroFtSensor
from control.errors import InvalidInput
from control.frames import make_transform, matrix_to_ur_pose, rotation_with_z_axis, rotvec_to_matrix
from control.safety import MotionPhase
from control.tracker.protocol import MISSING_TOOL, ToolPose, ToolStatus, TrackerFrame

PERIOD = 0.002
HEAD_CENTRE = np.array([0.5, 0.0, 0.3])
HEAD_RADIUS = 0.09
SCALP_STIFFNESS = 50_000.0  # N/m: a stiff dummy head, 40 N at 0.8 mm
UP = np.array([0.0, 0.0, 1.0])
DIRECTION = np.array([0.5, 0.4, 0.768])  # from the head centre to the target (front-left-up)
DIRECTION /= np.linalg.norm(DIRECTION)


def head_marker_pose(offset=(0.0, 0.0, 0.0)) -> np.ndarray:
    """T_cam_marker with the camera frame = base frame; the marker at the head centre."""
    return make_transform(np.eye(3), HEAD_CENTRE + np.asarray(offset))


def setup() -> ctl.Setup:
    target_point = DIRECTION * HEAD_RADIUS  # marker frame = head-centred
    T_marker_target = make_transform(
        rotation_with_z_axis(-DIRECTION, np.array([-1.0, 0.0, 0.0])), target_point
    )
    return ctl.Setup(
        T_base_cam=np.eye(4),
        T_marker_target=T_marker_target,
        sphere_centre_marker=0.025 * UP,
        sphere_radius=HEAD_RADIUS + 0.025 + 0.03,
        up_marker=UP,
    )


@dataclass
class World:
    """Ideal kinematic robot + sphere head + 60 Hz tracker on the cycle clock."""

    T: np.ndarray
    t: float = 0.0
    head_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    head_status: ToolStatus = ToolStatus.OK
    force_mode: bool = False
    zero: float = 0.0
    extra_force: float = 0.0

    def wrench(self) -> np.ndarray:
        centre = HEAD_CENTRE + np.asarray(self.head_offset)
        depth = HEAD_RADIUS - float(np.linalg.norm(self.T[:3, 3] - centre))
        axis = self.T[:3, 2]
        pressing = SCALP_STIFFNESS * max(depth, 0.0) + self.extra_force
        return np.concatenate((pressing * axis, np.zeros(3))) - np.r_[self.zero * axis, 0, 0, 0]

    def frame(self) -> TrackerFrame:
        number = int(self.t * 60.0)
        pose = (
            ToolPose(head_marker_pose(self.head_offset), 0.1e-3, ToolStatus.OK)
            if self.head_status is ToolStatus.OK
            else MISSING_TOOL
        )
        return TrackerFrame(number, number / 60.0, int(self.t * 1e9), {"head": pose})

    def measurement(self) -> ctl.Measurement:
        return ctl.measure(
            self.t, matrix_to_ur_pose(self.T), self.wrench(), np.zeros(6), self.frame()
        )

    def execute(self, commands) -> None:
        for command in commands:
            if isinstance(command, SpeedL):
                v, w = command.twist_base[:3], command.twist_base[3:]
                self.T = self.T.copy()
                self.T[:3, 3] += v * PERIOD
                self.T[:3, :3] = rotvec_to_matrix(w * PERIOD) @ self.T[:3, :3]
                self.force_mode = False
            elif isinstance(command, ZeroFtSensor):
                self.zero = float(self.wrench()[:3] @ self.T[:3, 2]) + self.zero
            elif isinstance(command, ForceMode):
                self.force_mode = True
                # Admittance along the coil axis only: move so the spring balances the command.
                error = command.command.wrench[2] - float(self.wrench()[:3] @ self.T[:3, 2])
                self.T = self.T.copy()
                self.T[:3, 3] += self.T[:3, 2] * np.clip(error * 1e-5, -2e-5, 2e-5)
            elif isinstance(command, ForceModeStop | StopL):
                self.force_mode = False
        self.t += PERIOD


def home() -> np.ndarray:
    R = rotation_with_z_axis(np.array([0.0, 0.0, -1.0]), np.array([1.0, 0.0, 0.0]))
    return make_transform(R, HEAD_CENTRE + np.array([-0.1, 0.05, 0.3]))


def run(world: World, state: ctl.ControllerState, until, limit_s: float = 60.0):
    """Step until ``until(step)`` holds; return the last step and every step's commands."""
    params = ctl.ControllerParams()
    log = []
    for _ in range(int(limit_s / PERIOD)):
        result = ctl.step(setup(), params, state, world.measurement())
        world.execute(result.commands)
        log.append(result)
        state = result.state
        if until(result):
            return result, log
    raise AssertionError(f"condition not reached in {limit_s} s; phase {state.phase}")


def started(world: World) -> ctl.ControllerState:
    return ctl.start(setup(), ctl.ControllerParams(), world.measurement())


def test_start_plans_from_the_robot_pose_to_the_tracked_target():
    state = started(World(home()))
    assert state.phase is ctl.Phase.APPROACH
    np.testing.assert_allclose(state.T_base_target[:3, 3], HEAD_CENTRE + DIRECTION * HEAD_RADIUS)
    np.testing.assert_allclose(state.plan.x_initial, home()[:3, 3])


def test_start_refuses_without_a_tracked_headband():
    world = World(home(), head_status=ToolStatus.MISSING)
    with pytest.raises(InvalidInput, match="headband marker is not tracked"):
        started(world)


def test_on_the_plan_the_command_is_the_plans_velocity():
    world = World(home())
    state = started(world)
    tau = 0.7
    sample = state.plan.pose_at(tau)
    world.T, world.t = sample.T_base_tool, tau
    state = replace(state, t_prev_s=tau - PERIOD)  # as if the loop had run up to here
    result = ctl.step(setup(), ctl.ControllerParams(), state, world.measurement())
    (command,) = result.commands
    np.testing.assert_allclose(command.twist_base[:3], sample.velocity, atol=1e-9)
    np.testing.assert_allclose(command.twist_base[3:], sample.angular_velocity, atol=1e-9)


def test_full_session_approaches_zeroes_and_holds_the_target_in_force_control():
    world = World(home())
    state = started(world)
    touched, log = run(world, state, lambda s: s.state.phase is ctl.Phase.ZEROING)
    assert any("contact" in e for e in touched.events)
    assert all(s.verdict.reaction == 0 for s in log), [s.verdict.cause for s in log][-1]
    zeroed, log = run(
        world, touched.state, lambda s: any(isinstance(c, ZeroFtSensor) for c in s.commands)
    )
    assert zeroed.state.phase is ctl.Phase.ZEROING
    entered, _ = run(world, zeroed.state, lambda s: s.state.phase is ctl.Phase.CONTACT)
    assert any(isinstance(c, SetCompliance) for c in entered.commands)
    (compliance,) = [c for c in entered.commands if isinstance(c, SetCompliance)]
    assert (compliance.damping, compliance.gain_scaling) == (0.1, 1.0)
    state = entered.state
    for _ in range(500):
        result = ctl.step(setup(), ctl.ControllerParams(), state, world.measurement())
        world.execute(result.commands)
        state = result.state
    assert state.phase is ctl.Phase.CONTACT
    (command,) = result.commands
    assert isinstance(command, ForceMode)
    assert result.metrics is not None
    assert 2.0 <= result.metrics.commanded_force <= 40.0
    assert result.metrics.e < 0.001  # on the ray to the target, pressed in by F / stiffness


def test_head_motion_in_contact_moves_the_target_with_the_head():
    world = World(home())
    state = started(world)
    contact, _ = run(world, state, lambda s: s.state.phase is ctl.Phase.CONTACT)
    before = contact.state.T_base_target[:3, 3].copy()
    world.head_offset = (0.003, 0.0, 0.0)  # 3 mm in one frame: below the 10 mm jump limit
    world.t += 1 / 60
    result = ctl.step(setup(), ctl.ControllerParams(), contact.state, world.measurement())
    np.testing.assert_allclose(
        result.state.T_base_target[:3, 3] - before, [0.003, 0, 0], atol=1e-12
    )


def test_force_above_the_abort_limit_retracts_15_mm_and_faults():
    world = World(home())
    state = started(world)
    contact, _ = run(world, state, lambda s: s.state.phase is ctl.Phase.CONTACT)
    world.extra_force = 50.0
    # The abort acts on the 5 ms low-passed force: it trips within a few cycles.
    result, log = run(world, contact.state, lambda s: s.state.phase is ctl.Phase.RETRACT, 0.02)
    assert len(log) <= 10  # within 20 ms
    assert isinstance(result.commands[0], ForceModeStop)
    assert isinstance(result.commands[1], SpeedL)
    world.extra_force = 0.0
    start_point, axis = result.state.retract_from, result.state.retract_axis
    done, log = run(world, result.state, lambda s: s.state.phase is ctl.Phase.FAULT, limit_s=2.0)
    assert isinstance(done.commands[-1], StopL)
    assert "force_abort" in done.state.cause or "45 N" in done.state.cause
    travelled = float((start_point - world.T[:3, 3]) @ axis)
    assert 0.015 <= travelled < 0.016
    speeds = [
        np.linalg.norm(s.commands[-1].twist_base[:3])
        for s in log
        if isinstance(s.commands[-1], SpeedL)
    ]
    assert max(speeds) <= 0.05


def test_losing_the_headband_during_the_approach_holds_in_place_and_resumes():
    world = World(home())
    state = started(world)
    moving, _ = run(world, state, lambda s: s.state.plan_t0_s is not None and world.t > 0.5)
    world.head_status = ToolStatus.MISSING
    held = ctl.step(setup(), ctl.ControllerParams(), moving.state, world.measurement())
    assert held.verdict.reaction >= 2  # HOLD
    (command,) = held.commands
    np.testing.assert_array_equal(command.twist_base, np.zeros(6))
    assert held.state.plan_t0_s == pytest.approx(moving.state.plan_t0_s + PERIOD)
    world.execute(held.commands)
    world.head_status = ToolStatus.OK
    resumed, _ = run(world, held.state, lambda s: s.verdict.reaction == 0, limit_s=0.1)
    assert resumed.state.phase is ctl.Phase.APPROACH
    assert np.linalg.norm(resumed.commands[0].twist_base[:3]) > 0.0


def test_no_contact_within_the_overshoot_is_a_fault():
    world = World(home())
    state = started(world)

    # The head is 5 cm lower than navigation says: the coil passes the target in free air.
    def lower_head_wrench():
        return np.zeros(6)

    world.wrench = lower_head_wrench  # type: ignore[method-assign]
    done, _ = run(world, state, lambda s: s.state.phase is ctl.Phase.FAULT)
    assert "no contact within the overshoot" in done.state.cause
    assert isinstance(done.commands[-1], StopL)


def test_the_step_is_pure():
    world = World(home())
    state = started(world)
    measurement = world.measurement()
    a = ctl.step(setup(), ctl.ControllerParams(), state, measurement)
    b = ctl.step(setup(), ctl.ControllerParams(), state, measurement)
    np.testing.assert_array_equal(a.commands[0].twist_base, b.commands[0].twist_base)
    assert a.state.phase == b.state.phase


def test_measure_rejects_non_finite_readings():
    with pytest.raises(InvalidInput, match="tcp_force must be finite"):
        ctl.measure(0.0, np.zeros(6), np.full(6, math.nan), np.zeros(6), None)
    with pytest.raises(InvalidInput, match="tcp_pose"):
        ctl.measure(0.0, np.zeros(5), np.zeros(6), np.zeros(6), None)


def test_params_reject_a_retract_shorter_than_the_safety_minimum():
    with pytest.raises(InvalidInput, match="retract_distance_m must be at least"):
        ctl.ControllerParams(retract_distance_m=0.01)
    with pytest.raises(InvalidInput, match="retract_speed_mps must be in"):
        ctl.ControllerParams(retract_speed_mps=0.06)


def test_params_require_speedl_headroom_over_every_plan_acceleration():
    # The default plan uses half of speedL's 1 m/s² (linear) and 1 rad/s² (angular).
    ctl.ControllerParams(speed_acceleration=1.0)
    with pytest.raises(InvalidInput, match=r"speed_acceleration must be at least 2 × .* >= 1"):
        ctl.ControllerParams(speed_acceleration=0.99)
    turning = tr.ApproachLimits(angular_accel_radps2=1.0)  # the whole ramp: no headroom
    with pytest.raises(InvalidInput, match=r"largest acceleration \(1 m/s² or rad/s²\)"):
        ctl.ControllerParams(approach=turning)
    ctl.ControllerParams(approach=turning, speed_acceleration=2.0)


def test_a_15_mm_head_jump_in_contact_ends_force_control_with_a_retract():
    world = World(home())
    state = started(world)
    contact, _ = run(world, state, lambda s: s.state.phase is ctl.Phase.CONTACT)
    for _ in range(10):  # into force control
        result = ctl.step(setup(), ctl.ControllerParams(), contact.state, world.measurement())
        world.execute(result.commands)
        contact = result
    away = 0.015 * world.T[:3, 2]  # the head jumps 15 mm away from the coil, along its axis
    world.head_offset = tuple(away)
    jumped, _ = run(world, contact.state, lambda s: s.state.phase is not ctl.Phase.CONTACT)
    assert jumped.state.phase is ctl.Phase.RETRACT
    assert "head" in jumped.state.cause
    assert isinstance(jumped.commands[0], ForceModeStop)


def test_a_badly_fitting_headband_does_not_steer_the_coil():
    world = World(home())
    state = started(world)
    contact, _ = run(world, state, lambda s: s.state.phase is ctl.Phase.CONTACT)
    good_target = contact.state.T_base_target.copy()
    frame = world.frame()
    head = frame.tools["head"]
    moved = head.T_cam_tool.copy()
    moved[:3, 3] += [0.004, 0.0, 0.0]
    bad = TrackerFrame(
        frame.frame_number + 1,
        frame.t_tracker_s + 1 / 60,
        frame.t_received_ns,
        {"head": ToolPose(moved, 0.8e-3, ToolStatus.OK)},
    )
    measurement = replace(world.measurement(), frame=bad)
    result = ctl.step(setup(), ctl.ControllerParams(), contact.state, measurement)
    np.testing.assert_array_equal(result.state.T_base_target, good_target)
    assert any(v.kind == "fit_error" for v in result.verdict.violations)


def _in_phase_3(world: World, state: ctl.ControllerState):
    """Step to the start of the final approach (phase 3)."""
    params = ctl.ControllerParams()
    while True:
        result = ctl.step(setup(), params, state, world.measurement())
        world.execute(result.commands)
        state = result.state
        if state.baseline_samples > 0:
            return state


def test_one_noisy_sample_in_the_baseline_or_after_it_is_not_a_contact():
    world = World(home())
    state = _in_phase_3(world, started(world))
    params = ctl.ControllerParams()
    # A baseline sample 4 N low, then single 4 N spikes: never three cycles in a row.
    readings = [-4.0] + [0.0] * (params.contact_baseline_cycles - 2) + [0.0] * 5
    readings += [4.0, 0.0, 4.0, 4.0, 0.0, 4.0, 0.0] * 4
    world.extra_force = 0.0
    for extra in readings:
        world.extra_force = extra
        result = ctl.step(setup(), params, state, world.measurement())
        world.execute(result.commands)
        state = result.state
        assert state.phase is ctl.Phase.APPROACH, result.events
    assert state.baseline_force is not None


def test_a_force_rise_held_for_the_confirm_cycles_is_a_contact():
    world = World(home())
    state = _in_phase_3(world, started(world))
    params = ctl.ControllerParams()
    for _ in range(params.contact_baseline_cycles + 2):
        result = ctl.step(setup(), params, state, world.measurement())
        world.execute(result.commands)
        state = result.state
    world.extra_force = 3.5
    phases = []
    for _ in range(params.contact_confirm_cycles):
        result = ctl.step(setup(), params, state, world.measurement())
        world.execute(result.commands)
        state = result.state
        phases.append(state.phase)
    assert phases[:-1] == [ctl.Phase.APPROACH] * (params.contact_confirm_cycles - 1)
    assert phases[-1] is ctl.Phase.ZEROING
    assert "for 3 cycles" in result.events[0]


def test_contact_detection_parameters_are_validated():
    with pytest.raises(InvalidInput, match=r"contact_confirm_cycles must be an int in \[1, 50\]"):
        ctl.ControllerParams(contact_confirm_cycles=0)
    with pytest.raises(InvalidInput, match=r"contact_baseline_cycles must be an int in \[1, 100\]"):
        ctl.ControllerParams(contact_baseline_cycles=2.5)  # type: ignore[arg-type]


def test_the_per_cycle_state_copy_equals_dataclasses_replace():
    world = World(home())
    state = started(world)
    supervisor = replace(state.supervisor, head_frame=7)
    target = state.T_base_target + 0.001
    copied = ctl._next_cycle(state, supervisor, 1.25, target, None)
    expected = replace(
        state, supervisor=supervisor, t_prev_s=1.25, T_base_target=target, schedule=None
    )
    assert copied == expected
    assert copied is not state and state.t_prev_s != 1.25  # the input is left as it was
    assert not hasattr(ctl.ControllerState, "__post_init__")  # nothing that replace would run


# ----------------------------------------------------------------------------- following a plan


def _facing_plan():

    R = rotation_with_z_axis(np.array([-1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]))
    T = make_transform(R, [0.4, 0.0, 0.0])
    limits = tr.ApproachLimits()
    return tr.plan_approach(T, [0.0, 0.0, 0.08], np.zeros(3), 0.1, up_base=UP, limits=limits)


def test_the_follow_cap_is_nine_tenths_of_the_zone_limit_and_the_slower_zone_on_nan():
    limits = ctl.ControllerParams().safety
    free, a = MotionPhase.FREE, 0.5
    far = ctl.follow_speed_cap(free, limits.near_sphere_band_m + 1.0, limits, a)
    near = ctl.follow_speed_cap(free, limits.near_sphere_band_m, limits, a)
    assert far == pytest.approx(0.9 * limits.speed_free_mps)
    assert near == pytest.approx(0.9 * limits.speed_near_sphere_mps)
    assert ctl.follow_speed_cap(free, math.nan, limits, a) == near
    final = ctl.follow_speed_cap(MotionPhase.FINAL_APPROACH, 1.0, limits, a)
    assert final == pytest.approx(0.9 * limits.speed_final_approach_mps)


@given(outside=st.floats(0.0, 0.5), braking=st.floats(0.01, 2.0))
def test_outside_the_near_zone_the_cap_can_brake_to_the_near_cap_at_its_boundary(outside, braking):
    """Braking from the cap at ``braking`` over the distance left reaches the boundary no
    faster than the near zone's cap."""
    limits = ctl.ControllerParams().safety
    cap = ctl.follow_speed_cap(
        MotionPhase.FREE, limits.near_sphere_band_m + outside, limits, braking
    )
    near = 0.9 * limits.speed_near_sphere_mps
    at_boundary_sq = cap * cap - 2.0 * braking * outside
    assert at_boundary_sq <= near * near * (1 + 1e-9)
    assert near <= cap <= 0.9 * limits.speed_free_mps


@given(
    to_final=st.floats(-1.0, 2.0),
    distance=st.floats(0.0, 0.5),
    braking=st.floats(0.01, 2.0),
)
def test_before_the_final_approach_the_cap_can_brake_to_its_limit_when_plan_time_gets_there(
    to_final, distance, braking
):
    """An arm catching up on its plan is never faster, when plan time turns to the final
    approach, than braking at ``braking`` from the cap leaves it: at most the final cap."""
    limits = ctl.ControllerParams().safety
    cap = ctl.follow_speed_cap(MotionPhase.FREE, distance, limits, braking, to_final)
    final = 0.9 * limits.speed_final_approach_mps
    assert final <= cap <= final + braking * max(to_final, 0.0) + 1e-12
    assert cap <= ctl.follow_speed_cap(MotionPhase.FREE, distance, limits, braking)
    assert ctl.follow_speed_cap(MotionPhase.FREE, distance, limits, braking, math.nan) == final


@settings(max_examples=200, deadline=None)
@given(
    fraction=st.floats(0.0, 1.0),
    lag=st.lists(st.floats(-0.05, 0.05), min_size=3, max_size=3),
    cap=st.floats(0.001, 0.3),
)
def test_following_a_plan_never_asks_for_more_than_the_cap_however_far_behind(fraction, lag, cap):
    """A robot lagging its plan by up to 50 mm (late cycles, latency) is brought back no
    faster than the cap; the direction toward the plan is kept."""
    plan = _facing_plan()
    tau = fraction * plan.duration
    T = plan.pose_at(tau).T_base_tool.copy()
    T[:3, 3] += np.array(lag)
    params = ctl.ControllerParams()
    command = ctl._follow(plan, tau, T, params, cap)
    v = command.twist_base[:3]
    assert np.linalg.norm(v) <= cap * (1 + 1e-12)
    uncapped = ctl._follow(plan, tau, T, params, math.inf).twist_base[:3]
    if np.linalg.norm(uncapped) > 0:
        np.testing.assert_allclose(
            v / max(np.linalg.norm(v), 1e-300),
            uncapped / np.linalg.norm(uncapped),
            atol=1e-9,
        )
