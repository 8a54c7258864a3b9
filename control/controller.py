"""The controller step: one control cycle of the paper's pipeline, state in, commands out.

Issue 3 item 2. The experiment runner on the twin and the worker process both call
:func:`step` every control period; there is no second copy of the law anywhere. Calibration
and registration happen before the loop and arrive as a :class:`Setup` (``T_base_cam`` from
control.calibration, the target and keep-out sphere in the head-marker frame from
control.navigation). :func:`start` plans the approach from the robot's pose (or
:func:`start_at_contact` begins at phase 4 with the coil already on the head); :func:`step`
then runs (SPEC §3-§5):

* ``APPROACH`` (phases 1-3): follow the plan with ``speedL`` (plan velocity plus a
  proportional correction of the pose error); in phase 3 contact is the wrist force along the
  coil axis rising more than ``contact_threshold_n`` above its baseline (the mean of the
  first ``contact_baseline_cycles`` cycles of phase 3) in ``contact_confirm_cycles``
  consecutive cycles: one noisy sample, in the baseline or after it, is never a contact (a
  contact declared in the air would zero the sensor there). Reaching the end of phase 3 (the
  overshoot) without contact is a fault, not a success.
* ``ZEROING`` (phase 4): retreat 5 mm, rest, ``zeroFtSensor``, return to the contact point.
* ``CONTACT``: re-apply damping and gain, then every cycle the force/torque law
  (control.contact.force_torque_step) toward the target recomputed from the latest headband
  frame (control.navigation.target_in_base: the head-motion compensation of SPEC §5).
* ``RETRACT``: leave force mode and move ``retract_distance_m`` back along the coil axis at
  ``retract_speed_mps``; then ``FAULT`` with the cause.
* ``DONE`` / ``FAULT``: nothing more is commanded (the executor keeps the robot stopped).

Every cycle passes control.supervisor's checks before a command is produced; a HOLD freezes
the plan in place (or keeps adhesion toward the last good target in contact), STOP_REPLAN
stops the approach (retracts in contact), RETRACT retracts, PROTECTIVE_STOP stops.

Force convention (docs/method.md, twin F/T docstring): the measured wrench is what the tool
applies to its environment, in base axes, the same sign as the force_mode wrench; pressing
into the head reads positive along the coil axis. The real UR's sign is to be checked once on
hardware (UR-RTDE.md).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np

from control.arrays import FloatArray, Transform, Vec3, as_array, as_vec3, float_field, int_field
from control.commands import (
    Command,
    ForceMode,
    ForceModeStop,
    SetCompliance,
    SpeedL,
    StopL,
    ZeroFtSensor,
)
from control.contact import ForceCycleInput, ForceTorqueParams, force_torque_step
from control.errors import InvalidInput
from control.force import ScheduleState
from control.frames import (
    invert,
    matrix_to_rotvec,
    transform_point,
    ur_pose_to_matrix,
    validate_transform,
)
from control.metrics import ControlMetrics
from control.navigation import target_in_base
from control.safety import (
    HARD_CAPS,
    ContactErrorTimer,
    ForceBudget,
    MotionPhase,
    Reaction,
    SafetyLimits,
    Workspace,
    sphere_surface_distance,
)
from control.safety import SafetyVerdict as Verdict
from control.segments import MotionPlan
from control.supervisor import CycleFacts, SupervisorState, supervise
from control.tracker.protocol import ToolStatus, TrackerFrame
from control.trajectory import ApproachLimits, ApproachPlan, ZeroingPlan
from control.trajectory import plan_approach as _plan_approach
from control.trajectory import plan_zeroing as _plan_zeroing


class Phase(enum.StrEnum):
    """Where the controller is (module docstring)."""

    APPROACH = "approach"
    ZEROING = "zeroing"
    CONTACT = "contact"
    RETRACT = "retract"
    DONE = "done"
    FAULT = "fault"


@dataclass(frozen=True)
class Setup:
    """What calibration and registration produced, fixed for one treatment.

    Attributes:
        T_base_cam: (4, 4) camera in the robot base (control.calibration).
        T_marker_target: (4, 4) target coil pose in the head-marker frame (navigation).
        sphere_centre_marker: (3,) keep-out centre x_o in the head-marker frame [m].
        sphere_radius: keep-out radius [m].
        up_marker: (3,) the head's superior axis in the head-marker frame.
        target_id: the operator's treatment target (force budgets are per target).
        head_tool: the headband marker's tracker tool name.
        T_tool_marker: (4, 4) the coil marker in the tool (TCP) frame, from the hand-eye part
            of the calibration, or None; with it the supervisor checks every tracker frame
            that the coil marker is where the calibration says (SAFETY.md req 6).
        coil_tool: the coil marker's tracker tool name.
    """

    T_base_cam: Transform
    T_marker_target: Transform
    sphere_centre_marker: Vec3
    sphere_radius: float
    up_marker: Vec3
    target_id: int = 1
    head_tool: str = "head"
    T_tool_marker: Transform | None = None
    coil_tool: str = "coil"

    def __post_init__(self) -> None:
        object.__setattr__(self, "T_base_cam", validate_transform(self.T_base_cam, "T_base_cam"))
        object.__setattr__(
            self, "T_marker_target", validate_transform(self.T_marker_target, "T_marker_target")
        )
        object.__setattr__(
            self, "sphere_centre_marker", as_vec3(self.sphere_centre_marker, "sphere_centre")
        )
        object.__setattr__(self, "up_marker", as_vec3(self.up_marker, "up_marker"))
        if not (math.isfinite(self.sphere_radius) and self.sphere_radius > 0.0):
            raise InvalidInput(f"sphere_radius must be > 0 m, got {self.sphere_radius}")
        if self.T_tool_marker is not None:
            object.__setattr__(
                self, "T_tool_marker", validate_transform(self.T_tool_marker, "T_tool_marker")
            )

    @cached_property
    def T_cam_base(self) -> Transform:  # noqa: N802 (frame names read like the math)
        """(4, 4) the robot base in the camera frame, computed once."""
        return invert(self.T_base_cam)

    @cached_property
    def T_target_marker(self) -> Transform:  # noqa: N802 (frame names read like the math)
        """(4, 4) the headband marker in the target frame, computed once (not per cycle)."""
        return invert(self.T_marker_target)


SPEEDL_HEADROOM = 2.0
"""``speedL``'s acceleration over the plan's largest (linear in m/s², angular in rad/s²): the
ramp the arm follows the commands with must leave as much again for the correction toward the
plan (a lagging arm, ur_rtde's period of latency) as the plan's own braking takes."""


@dataclass(frozen=True)
class ControllerParams:
    """Gains and thresholds of the step; every default documented.

    Attributes:
        approach: planner limits (speeds 80 % of the SAFETY.md zone caps).
        force: the force/torque law's parameters (schedule, law, clamp, k_p, compliance).
        safety: the active safety limits (the hard caps by default).
        period_s: control period [s] (UR e-Series RTDE: 2 ms).
        contact_threshold_n: rise of the force along the coil axis [N] that means contact in
            phase 3. 3 N: above the UR5e wrist's noise (σ well under 1 N after filtering) and
            far below the 45 N abort; the paper gives no value.
        contact_baseline_cycles: cycles at the start of phase 3 whose mean force is the
            baseline (10: 20 ms; its noise is the sensor's divided by √10).
        contact_confirm_cycles: consecutive cycles above the threshold that make a contact
            (3: 6 ms, 0.06 mm of travel at the 10 mm/s final-approach cap).
        position_gain: [1/s] plan-following correction of the position error (5: a 1 mm lag
            adds 5 mm/s), small against the zone speeds.
        rotation_gain: [1/s] the same for the orientation error.
        speed_acceleration: [m/s²] ``speedL`` acceleration (the UR applies it to rotation
            too, in rad/s²); at least :data:`SPEEDL_HEADROOM` × every acceleration of the
            approach plan, linear and angular, so the correction toward the plan is never
            starved by the plan's own braking.
        stop_deceleration: [m/s²] ``stopL`` deceleration on a stop.
        retract_distance_m: retract along −(coil axis) [m] (SAFETY.md req 1: ≥ 15 mm).
        retract_speed_mps: retract speed [m/s] (req 1: ≤ 50 mm/s; 80 % of it).
        workspace: the installation's workspace (box and reach, base frame), checked every
            cycle in every phase (STOP_REPLAN outside), or None: unchecked. It has no default
            because it depends on the installation; a console driving a real robot sets it.
    """

    approach: ApproachLimits = field(default_factory=ApproachLimits)
    force: ForceTorqueParams = field(default_factory=ForceTorqueParams)
    safety: SafetyLimits = HARD_CAPS
    period_s: float = 0.002
    contact_threshold_n: float = 3.0
    contact_baseline_cycles: int = 10
    contact_confirm_cycles: int = 3
    position_gain: float = 5.0
    rotation_gain: float = 5.0
    speed_acceleration: float = 1.0
    stop_deceleration: float = 0.5
    retract_distance_m: float = 0.015
    retract_speed_mps: float = 0.04
    workspace: Workspace | None = None

    def __post_init__(self) -> None:
        for name in (
            "period_s",
            "contact_threshold_n",
            "position_gain",
            "rotation_gain",
            "speed_acceleration",
            "stop_deceleration",
        ):
            float_field(self, name, low=0.0, low_open=True)
        for name, high in (("contact_baseline_cycles", 100), ("contact_confirm_cycles", 50)):
            int_field(self, name, low=1, high=high)
        plan_accel = max(
            self.approach.accel_far_mps2,
            self.approach.accel_near_mps2,
            self.approach.accel_final_mps2,
            self.approach.angular_accel_radps2,
        )
        if not self.speed_acceleration >= SPEEDL_HEADROOM * plan_accel:
            raise InvalidInput(
                f"ControllerParams.speed_acceleration must be at least {SPEEDL_HEADROOM:g} × the "
                f"approach plan's largest acceleration ({plan_accel:g} m/s² or rad/s²), i.e. "
                f">= {SPEEDL_HEADROOM * plan_accel:g}, got {self.speed_acceleration:g}: lower "
                "the plan's accelerations or raise speed_acceleration"
            )
        if not self.retract_distance_m >= self.safety.retract_distance_min_m:
            raise InvalidInput(
                "ControllerParams.retract_distance_m must be at least the safety minimum "
                f"{self.safety.retract_distance_min_m:g} m, got {self.retract_distance_m:g}"
            )
        if not 0.0 < self.retract_speed_mps <= self.safety.retract_speed_max_mps:
            raise InvalidInput(
                "ControllerParams.retract_speed_mps must be in (0, "
                f"{self.safety.retract_speed_max_mps:g}] m/s, got {self.retract_speed_mps:g}"
            )


@dataclass(frozen=True)
class Measurement:
    """One cycle's readings, validated once (:func:`measure`).

    Attributes:
        t_s: the cycle's time [s] (monotonic clock, or the twin's simulated clock).
        T_base_tool: (4, 4) TCP pose from ``getActualTCPPose``.
        wrench_base: (6,) TCP wrench from ``getActualTCPForce`` (module docstring: sign).
        tcp_speed_mps: TCP linear speed from ``getActualTCPSpeed``.
        frame: the latest tracker frame, or None before the first.
    """

    t_s: float
    T_base_tool: Transform
    wrench_base: FloatArray
    tcp_speed_mps: float
    frame: TrackerFrame | None


def measure(
    t_s: float,
    tcp_pose: FloatArray,
    tcp_force: FloatArray,
    tcp_speed: FloatArray,
    frame: TrackerFrame | None,
) -> Measurement:
    """Validate the robot's readings (UR pose vector, wrench, twist) into a Measurement.

    Raises:
        InvalidInput: a reading is not finite or has the wrong shape.
    """
    T = ur_pose_to_matrix(tcp_pose, "tcp_pose")  # rigid by construction (Rodrigues)
    wrench = as_array(tcp_force, (6,), "tcp_force")
    speed = as_array(tcp_speed, (6,), "tcp_speed")
    if not math.isfinite(t_s):
        raise InvalidInput(f"t_s must be finite, got {t_s}")
    linear = speed[:3]
    return Measurement(float(t_s), T, wrench, math.sqrt(float(linear @ linear)), frame)


@dataclass(frozen=True)
class ControllerState:
    """Everything the step remembers between cycles (frozen; the step returns a new one).

    Attributes:
        phase: where the controller is.
        plan: the plan being followed (APPROACH, ZEROING), else None.
        plan_t0_s: time at which plan time 0 was (shifted forward while holding).
        T_base_target: (4, 4) the target in the base from the last good headband frame.
        baseline_force: the mean force along the coil axis [N] over the first cycles of
            phase 3 (None until those cycles are in).
        baseline_sum, baseline_samples: the sum and count gathered for it so far.
        contact_cycles: consecutive phase-3 cycles so far above the contact threshold.
        zeroed: the F/T sensor has been zeroed in this phase 4.
        schedule: the force schedule's state (None until force control starts).
        retract_from: (3,) where the retract started, and ``retract_axis`` its direction.
        supervisor: the safety checks' memory.
        t_prev_s: the previous cycle's time.
        blocked: the last cycle's commands included a blocking one (its cycle may be long).
        cause: why the controller is in FAULT (None otherwise).
        operator_hold: the operator paused (:func:`hold`): the approach or zeroing stands still
            with its plan time frozen; in contact the target stays where it was in the base
            (head-motion compensation off) while adhesion and the torque law go on.
    """

    phase: Phase
    plan: MotionPlan | None
    plan_t0_s: float
    T_base_target: Transform
    supervisor: SupervisorState
    t_prev_s: float
    baseline_force: float | None = None
    baseline_sum: float = 0.0
    baseline_samples: int = 0
    contact_cycles: int = 0
    zeroed: bool = False
    schedule: ScheduleState | None = None
    retract_from: Vec3 | None = None
    retract_axis: Vec3 | None = None
    blocked: bool = False
    cause: str | None = None
    operator_hold: bool = False


@dataclass(frozen=True)
class Step:
    """One cycle's result: the new state, the commands to send in order, what was measured.

    Attributes:
        state: the state for the next cycle.
        commands: robot commands, in order (empty: send nothing this cycle).
        verdict: the safety verdict of this cycle.
        metrics: SPEC §6 metrics in CONTACT, else None.
        events: human-readable phase changes and faults of this cycle.
    """

    state: ControllerState
    commands: tuple[Command, ...]
    verdict: Verdict
    metrics: ControlMetrics | None = None
    events: tuple[str, ...] = ()


def _cam_marker(setup: Setup, frame: TrackerFrame | None, limits: SafetyLimits) -> Transform | None:
    """``T_cam_marker`` of the headband from a frame, if it may steer the coil: seen, in the
    measurement volume, and fitting within the safety limit (otherwise the last good target
    stays in force and the supervisor reports why)."""
    if frame is None:
        return None
    head = frame.tool(setup.head_tool)
    if (
        head.status is not ToolStatus.OK
        or not head.visible
        or not head.fit_error_m <= limits.fit_error_max_m
    ):
        return None
    return head.T_cam_tool


def start(setup: Setup, params: ControllerParams, measurement: Measurement) -> ControllerState:
    """Plan the approach from the robot's pose to the tracked target (phases 1-3).

    Raises:
        InvalidInput: the headband marker is not usable in the measurement's frame.
        PlanningError: no safe approach exists (control.trajectory.plan_approach).
    """
    T_cam_marker = _cam_marker(setup, measurement.frame, params.safety)
    if T_cam_marker is None:
        raise InvalidInput("cannot plan: the headband marker is not tracked; make it visible")
    T_base_marker = setup.T_base_cam @ T_cam_marker
    T_base_target = target_in_base(setup.T_base_cam, T_cam_marker, setup.T_marker_target)
    plan = _plan_approach(
        measurement.T_base_tool,
        T_base_target[:3, 3],
        transform_point(T_base_marker, setup.sphere_centre_marker),
        setup.sphere_radius,
        up_base=T_base_marker[:3, :3] @ setup.up_marker,
        limits=params.approach,
    )
    return ControllerState(
        phase=Phase.APPROACH,
        plan=plan,
        plan_t0_s=measurement.t_s,
        T_base_target=T_base_target,
        supervisor=SupervisorState(ForceBudget(setup.target_id)),
        t_prev_s=measurement.t_s - params.period_s,
    )


def start_at_contact(
    setup: Setup, params: ControllerParams, measurement: Measurement
) -> ControllerState:
    """Begin at phase 4 from a coil already resting on the head (placed by hand in freedrive,
    or a scenario's start in contact): retreat 5 mm, zero the F/T sensor, return, then force
    control. Phases 1-3 are skipped; everything after them is the same code as after an
    approach.

    Raises:
        InvalidInput: the headband marker is not usable in the measurement's frame.
    """
    T_cam_marker = _cam_marker(setup, measurement.frame, params.safety)
    if T_cam_marker is None:
        raise InvalidInput("cannot start: the headband marker is not tracked; make it visible")
    return ControllerState(
        phase=Phase.ZEROING,
        plan=_plan_zeroing(measurement.T_base_tool, params.approach),
        plan_t0_s=measurement.t_s,
        T_base_target=target_in_base(setup.T_base_cam, T_cam_marker, setup.T_marker_target),
        supervisor=SupervisorState(ForceBudget(setup.target_id)),
        t_prev_s=measurement.t_s - params.period_s,
    )


FOLLOW_SPEED_MARGIN = 0.9
"""A followed plan's linear speed command stays below this fraction of its speed zone's limit."""
FOLLOW_BRAKING_FRACTION = 0.5
"""The braking a followed plan's speed cap assumes before the near zone, as a fraction of the
speedL acceleration (half: the robot's response lags the command)."""


def follow_speed_cap(
    motion: MotionPhase,
    sphere_distance_m: float,
    limits: SafetyLimits,
    braking_mps2: float,
    to_final_s: float = math.inf,
) -> float:
    """The fastest linear speed [m/s] a command that follows a plan may ask for:
    :data:`FOLLOW_SPEED_MARGIN` × the limit of the speed zone the TCP is in (SAFETY 5, as the
    supervisor's speed check defines the zones; contact and retract have no followed plan
    and get the final-approach limit). Outside the near zone it is also held to what can
    still brake at ``braking_mps2`` [m/s²] to the near zone's cap at its boundary:
    ``sqrt(v_near² + 2 a (d - band))``; and, ``to_final_s`` [s] of plan time before the final
    approach begins (where the zone is chosen by plan time, not by distance), to what can
    still brake to the final approach's cap by then: ``v_final + a · to_final_s``.

    The plans cruise at 80 % of their zone's limit and stop at the near zone's boundary and
    at the final approach's start; only the correction toward a plan the robot lags behind (a
    late cycle, ur_rtde's latency, the UR's acceleration limits, robot states that come late)
    can ask for more, and catching up must carry the coil neither over its zone's limit nor
    into the near zone or the final approach faster than that zone allows (through ur_rtde,
    an arm catching up on its arc at the near zone's cap was still at 45 mm/s when plan time
    reached the final approach, whose limit is 10 mm/s).
    """
    near_cap = FOLLOW_SPEED_MARGIN * limits.speed_near_sphere_mps
    final_cap = FOLLOW_SPEED_MARGIN * limits.speed_final_approach_mps
    if motion is not MotionPhase.FREE:
        return final_cap
    # (not > 0 also when NaN: brake now)
    to_final = final_cap + braking_mps2 * (to_final_s if to_final_s > 0.0 else 0.0)
    outside = sphere_distance_m - limits.near_sphere_band_m
    if not outside > 0.0:  # inside the near zone, or NaN: the slower zone
        return min(near_cap, to_final)
    braking = math.sqrt(near_cap * near_cap + 2.0 * braking_mps2 * outside)
    return min(FOLLOW_SPEED_MARGIN * limits.speed_free_mps, braking, to_final)


def _follow(
    plan: MotionPlan, tau: float, T: Transform, params: ControllerParams, cap_mps: float
) -> SpeedL:
    """``speedL`` that follows ``plan`` at plan time ``tau``: feed-forward plus correction,
    the linear part scaled down to at most ``cap_mps`` [m/s] (:func:`follow_speed_cap`)."""
    sample = plan.pose_at(min(max(tau, 0.0), plan.duration))
    desired = sample.T_base_tool
    v = sample.velocity + params.position_gain * (desired[:3, 3] - T[:3, 3])
    speed = math.sqrt(float(v @ v))
    if speed > cap_mps:
        v = v * (cap_mps / speed)
    w = sample.angular_velocity + params.rotation_gain * matrix_to_rotvec(
        desired[:3, :3] @ T[:3, :3].T
    )
    return SpeedL(np.concatenate((v, w)), params.speed_acceleration)


_STILL = np.zeros(6)


def _motion(state: ControllerState, tau: float) -> MotionPhase:
    if state.phase is Phase.CONTACT:
        return MotionPhase.CONTACT
    if state.phase is Phase.RETRACT:
        return MotionPhase.RETRACT
    if state.phase is Phase.ZEROING:
        return MotionPhase.FINAL_APPROACH
    plan = state.plan
    if isinstance(plan, ApproachPlan) and tau >= plan.t_approach_start:
        return MotionPhase.FINAL_APPROACH
    return MotionPhase.FREE


_BLOCKING = (StopL, ZeroFtSensor, SetCompliance, ForceModeStop)


def step(
    setup: Setup, params: ControllerParams, state: ControllerState, measurement: Measurement
) -> Step:
    """One control cycle (module docstring). Pure: the same inputs give the same result."""
    return _mark_blocking(_step(setup, params, state, measurement))


def _mark_blocking(result: Step) -> Step:
    """Record in the state whether the step's commands include a blocking one (the next
    cycle may then start late without being an overrun)."""
    blocked = False
    for command in result.commands:
        if isinstance(command, _BLOCKING):
            blocked = True
            break
    if blocked == result.state.blocked:
        return result
    return replace(result, state=replace(result.state, blocked=blocked))


def _next_cycle(
    state: ControllerState,
    supervisor: SupervisorState,
    t_s: float,
    T_base_target: Transform,
    schedule: ScheduleState | None,
) -> ControllerState:
    """``replace(state, supervisor=..., t_prev_s=t_s, T_base_target=..., schedule=...)``,
    the one state copy of every cycle, without ``dataclasses.replace``'s per-field
    introspection (4 µs of a 2 ms period). ControllerState has no ``__post_init__``, so
    copying its fields is all ``replace`` would do."""
    copied = object.__new__(ControllerState)
    fields = copied.__dict__
    fields.update(state.__dict__)
    fields["supervisor"] = supervisor
    fields["t_prev_s"] = t_s
    fields["T_base_target"] = T_base_target
    fields["schedule"] = schedule
    return copied


def _step(
    setup: Setup, params: ControllerParams, state: ControllerState, measurement: Measurement
) -> Step:
    if state.phase in (Phase.DONE, Phase.FAULT):
        return Step(replace(state, t_prev_s=measurement.t_s), (), Verdict(Reaction.NONE, ()))
    T = measurement.T_base_tool
    tau = measurement.t_s - state.plan_t0_s
    T_cam_marker = _cam_marker(setup, measurement.frame, params.safety)
    if state.operator_hold and state.phase is Phase.CONTACT:
        T_cam_marker = None  # paused: the coil stays on the last target, not the head
    if T_cam_marker is not None:
        # target_in_base (the head-motion compensation), sharing its first product.
        T_base_marker = setup.T_base_cam @ T_cam_marker
        T_base_target = T_base_marker @ setup.T_marker_target
    else:  # keep the last good target; the supervisor says why the marker is not used
        T_base_target = state.T_base_target
        T_base_marker = T_base_target @ setup.T_target_marker
    sphere_centre = transform_point(T_base_marker, setup.sphere_centre_marker)

    # The force law runs first in contact so that its commanded force is checked this cycle.
    contact_step = None
    if state.phase is Phase.CONTACT:
        # Not validated again: the pose and wrench were in measure(), the target is the setup's
        # (validated) composed with the headband pose, which the tracker backends check where
        # frames enter (tracker.protocol.validate_tool_pose). Twice per cycle is waste.
        cycle = ForceCycleInput(T, T_base_target[:3, 3], measurement.wrench_base)
        contact_step = force_torque_step(cycle, state.schedule, params.force)

    force = measurement.wrench_base[:3]
    facts = CycleFacts(
        t_s=measurement.t_s,
        cycle_s=measurement.t_s - state.t_prev_s,
        after_blocking=state.blocked,
        period_s=params.period_s,
        motion=_motion(state, tau),
        tcp=T[:3, 3],
        tcp_speed_mps=measurement.tcp_speed_mps,
        contact_force_n=math.sqrt(float(force @ force)),
        commanded_force_n=0.0 if contact_step is None else contact_step.force.magnitude,
        error_m=math.nan if contact_step is None else contact_step.metrics.e,
        sphere_centre=sphere_centre,
        sphere_radius=setup.sphere_radius,
        target_point=None if T_cam_marker is None else T_base_target[:3, 3],
        # Predicted only when the supervisor will compare it: a coil frame newer than its
        # last evaluation (the check runs at the tracker's 60 Hz, not at every cycle).
        coil_marker_predicted=None
        if setup.T_tool_marker is None
        or measurement.frame is None
        or measurement.frame.frame_number <= state.supervisor.coil_frame
        else setup.T_cam_base @ T @ setup.T_tool_marker,
        coil_tool=setup.coil_tool,
        workspace=params.workspace,
    )
    supervisor, verdict = supervise(
        state.supervisor, facts, measurement.frame, setup.head_tool, params.safety
    )
    reaction = verdict.reaction
    if (
        contact_step is not None
        and reaction >= Reaction.HOLD
        and T_cam_marker is not None
        and reaction < Reaction.STOP_REPLAN
    ):
        # Held in contact (a tracking or calibration doubt): adhesion and the torque law go
        # on toward the last target from before the doubt; the head is not followed.
        T_base_target = state.T_base_target
        cycle = ForceCycleInput(T, T_base_target[:3, 3], measurement.wrench_base)
        contact_step = force_torque_step(cycle, state.schedule, params.force)
    # The schedule's new state is taken now (one copy of the state per cycle); it only matters
    # in CONTACT, and a phase left for a fault or a retract never reads it again.
    state = _next_cycle(
        state,
        supervisor,
        measurement.t_s,
        T_base_target,
        state.schedule if contact_step is None else contact_step.state,
    )

    if reaction >= Reaction.PROTECTIVE_STOP:
        commands: tuple[Command, ...] = (StopL(params.stop_deceleration),)
        if state.phase is Phase.CONTACT:
            commands = (ForceModeStop(), *commands)
        return _fault(state, verdict, commands, f"protective stop: {verdict.cause}")
    if reaction >= Reaction.RETRACT or (
        reaction >= Reaction.STOP_REPLAN and state.phase is Phase.CONTACT
    ):
        if state.phase is not Phase.RETRACT:
            return _begin_retract(state, verdict, T, params, f"retract: {verdict.cause}")
    elif reaction >= Reaction.STOP_REPLAN and state.phase in (Phase.APPROACH, Phase.ZEROING):
        return _fault(
            state, verdict, (StopL(params.stop_deceleration),), f"stopped: {verdict.cause}"
        )

    if (reaction >= Reaction.HOLD or state.operator_hold) and state.phase in (
        Phase.APPROACH,
        Phase.ZEROING,
    ):
        # Stand still and freeze plan time: the plan resumes where it stopped.
        held = replace(state, plan_t0_s=state.plan_t0_s + params.period_s)
        return Step(held, (SpeedL(_STILL, params.speed_acceleration),), verdict)
    if state.phase in (Phase.APPROACH, Phase.ZEROING):
        plan = state.plan
        cap = follow_speed_cap(
            facts.motion,
            sphere_surface_distance(T[:3, 3], sphere_centre, setup.sphere_radius),
            params.safety,
            FOLLOW_BRAKING_FRACTION * params.speed_acceleration,
            plan.t_approach_start - tau if isinstance(plan, ApproachPlan) else math.inf,
        )
        if state.phase is Phase.APPROACH:
            return _approach(state, verdict, measurement, tau, params, cap)
        return _zeroing(state, verdict, measurement, tau, params, cap)
    if state.phase is Phase.CONTACT and contact_step is not None:
        return Step(
            state,
            (ForceMode(contact_step.command),),
            verdict,
            contact_step.metrics,
        )
    return _retract(state, verdict, T, params)


# --------------------------------------------------------------------------- operator commands


def rebase(state: ControllerState, t_s: float, period_s: float) -> ControllerState:
    """The same state with plan time 0 and the previous cycle moved to ``t_s`` (a plan made
    at preview time and started when the operator confirms it). Pure."""
    return replace(state, plan_t0_s=t_s, t_prev_s=t_s - period_s)


def hold(state: ControllerState) -> ControllerState:
    """Pause (the operator's HOLD): see ``ControllerState.operator_hold``. Pure."""
    return replace(state, operator_hold=True)


def resume(state: ControllerState) -> ControllerState:
    """End an operator pause: the plan goes on from where it stood, the target follows the
    head again. Pure."""
    return replace(state, operator_hold=False)


def retract(
    state: ControllerState, measurement: Measurement, params: ControllerParams, why: str
) -> Step:
    """The operator's RETRACT: leave force mode (in contact) and back the coil off along its
    axis by ``retract_distance_m``; later cycles of :func:`step` finish the retract and end in
    FAULT with ``why`` as the cause (the caller's session decides whether that is a normal
    end). A controller already retracting, done or faulted is returned unchanged with no
    command.
    """
    if state.phase in (Phase.RETRACT, Phase.DONE, Phase.FAULT):
        return Step(state, (), Verdict(Reaction.NONE, ()))
    return _mark_blocking(
        _begin_retract(
            replace(state, operator_hold=False),
            Verdict(Reaction.NONE, ()),
            measurement.T_base_tool,
            params,
            why,
        )
    )


def stop(state: ControllerState, params: ControllerParams, why: str) -> Step:
    """Stop where the coil is (the operator's STOP, a lost server, a robot fault): leave force
    mode if in it, decelerate with ``stopL``, FAULT with ``why``. Valid in every phase
    (in DONE or FAULT nothing is sent and the first cause is kept)."""
    if state.phase in (Phase.DONE, Phase.FAULT):
        return Step(state, (), Verdict(Reaction.NONE, ()))  # already stopped: keep its cause
    commands: tuple[Command, ...] = (StopL(params.stop_deceleration),)
    if state.phase is Phase.CONTACT:
        commands = (ForceModeStop(), *commands)
    return _mark_blocking(_fault(state, Verdict(Reaction.NONE, ()), commands, why))


def _fault(
    state: ControllerState, verdict: Verdict, commands: tuple[Command, ...], cause: str
) -> Step:
    return Step(
        replace(state, phase=Phase.FAULT, plan=None, cause=cause),
        commands,
        verdict,
        events=(cause,),
    )


def _begin_retract(
    state: ControllerState, verdict: Verdict, T: Transform, params: ControllerParams, why: str
) -> Step:
    commands: tuple[Command, ...] = ()
    if state.phase is Phase.CONTACT:
        commands = (ForceModeStop(),)
    axis = T[:3, 2].copy()
    retracting = replace(
        state,
        phase=Phase.RETRACT,
        plan=None,
        retract_from=T[:3, 3].copy(),
        retract_axis=axis,
        cause=why,
    )
    twist = np.concatenate((-params.retract_speed_mps * axis, np.zeros(3)))
    return Step(
        retracting, (*commands, SpeedL(twist, params.speed_acceleration)), verdict, events=(why,)
    )


def _retract(
    state: ControllerState, verdict: Verdict, T: Transform, params: ControllerParams
) -> Step:
    start_point, axis = state.retract_from, state.retract_axis
    if start_point is None or axis is None:
        raise InvalidInput("RETRACT without a retract start (internal state is inconsistent)")
    travelled = float((start_point - T[:3, 3]) @ axis)
    if travelled >= params.retract_distance_m:
        cause = state.cause or "retracted"
        return _fault(state, verdict, (StopL(params.stop_deceleration),), cause)
    twist = np.concatenate((-params.retract_speed_mps * axis, np.zeros(3)))
    return Step(state, (SpeedL(twist, params.speed_acceleration),), verdict)


def _approach(
    state: ControllerState,
    verdict: Verdict,
    measurement: Measurement,
    tau: float,
    params: ControllerParams,
    cap_mps: float,
) -> Step:
    plan = state.plan
    if not isinstance(plan, ApproachPlan):
        raise InvalidInput("APPROACH without an approach plan (internal state is inconsistent)")
    T = measurement.T_base_tool
    along = float(measurement.wrench_base[:3] @ T[:3, 2])
    if tau >= plan.t_approach_start:
        baseline = state.baseline_force
        if baseline is None:
            total, count = state.baseline_sum + along, state.baseline_samples + 1
            if count >= params.contact_baseline_cycles:
                baseline = total / count
            state = replace(
                state, baseline_force=baseline, baseline_sum=total, baseline_samples=count
            )
        elif along - baseline > params.contact_threshold_n:
            above = state.contact_cycles + 1
            state = replace(state, contact_cycles=above)
            if above >= params.contact_confirm_cycles:
                zeroing = _plan_zeroing(T, params.approach)
                touched = replace(
                    state,
                    phase=Phase.ZEROING,
                    plan=zeroing,
                    plan_t0_s=measurement.t_s,
                    zeroed=False,
                )
                return Step(
                    touched,
                    (SpeedL(_STILL, params.speed_acceleration),),
                    verdict,
                    events=(
                        f"contact: {along - baseline:.1f} N along the coil axis for {above} cycles",
                    ),
                )
        elif state.contact_cycles:
            state = replace(state, contact_cycles=0)
        if tau >= plan.duration:
            return _fault(
                state,
                verdict,
                (StopL(params.stop_deceleration),),
                "no contact within the overshoot past the target: the head is not where "
                "navigation says (check registration and calibration)",
            )
    return Step(state, (_follow(plan, tau, T, params, cap_mps),), verdict)


def _zeroing(
    state: ControllerState,
    verdict: Verdict,
    measurement: Measurement,
    tau: float,
    params: ControllerParams,
    cap_mps: float,
) -> Step:
    plan = state.plan
    if not isinstance(plan, ZeroingPlan):
        raise InvalidInput("ZEROING without a zeroing plan (internal state is inconsistent)")
    if not state.zeroed and tau >= plan.t_zero_sensor:
        return Step(
            replace(state, zeroed=True),
            (SpeedL(_STILL, params.speed_acceleration), ZeroFtSensor()),
            verdict,
            events=("F/T sensor zeroed 5 mm off the head",),
        )
    if state.zeroed and tau >= plan.duration:
        compliance = params.force.compliance
        contact = replace(
            state,
            phase=Phase.CONTACT,
            plan=None,
            schedule=None,
            supervisor=replace(state.supervisor, contact_error=ContactErrorTimer()),
        )
        return Step(
            contact,
            (
                SpeedL(_STILL, params.speed_acceleration),
                SetCompliance(compliance.damping, compliance.gain_scaling),
            ),
            verdict,
            events=("force control started",),
        )
    return Step(state, (_follow(plan, tau, measurement.T_base_tool, params, cap_mps),), verdict)
