"""Robot-driven multi-pose calibration as a pure per-cycle stepper (SPEC §1, SAFETY.md req 6).

The worker's 500 Hz loop cannot block on ``moveL`` the way the twin's experiment runner does
(sim/experiments.py ``_calibrate``), so the run is a state machine: :func:`start_calibration_run`
makes the first plan, then :func:`calibration_step` is called once per cycle with the cycle's
:class:`~control.controller.Measurement` and returns the commands to send. Frames: ``base``
robot base, ``tool`` the TCP (coil-floor centre), ``flange`` the robot flange, ``cam`` the
tracker camera, ``marker`` the coil marker; poses are (4, 4) ``T_<to>_<from>`` in metres.

Per calibration pose ``k`` of ``n`` (:class:`CalibrationStage`):

* ``MOVING``: follow a straight line with a slerp orientation move (control.segments) from
  where the robot stood when the pose began to the pose's TCP target, with ``speedL``: plan
  velocity plus a proportional correction of the pose error, the linear and angular parts
  each clamped to ``speed_mps`` / ``angular_speed_rps`` (the plan cruises at
  :data:`PLAN_SPEED_FRACTION` of them so the correction has headroom). Arrived when the plan
  time is over and the pose error is within the tolerances.
* ``SETTLING``: zero twist; the robot's TCP speed must stay at or below ``rest_speed_mps`` for
  ``settle_s`` without a break (a break restarts the clock).
* ``SAMPLING``: zero twist; collect ``frames_per_pose`` tracker frames, each with a frame
  number above every number seen before (so the frames are distinct and arrived after the
  settle ended; a frame number that does not advance is not new data, SAFETY.md "Facts"), in
  which the coil marker is OK, visible and fits within ``safety.fit_error_max_m``; with each,
  the robot's TCP pose of that cycle. Robot motion (TCP speed above ``rest_speed_mps``) drops
  the frames and returns to SETTLING. No usable frame for ``marker_wait_s``: the pose is
  SKIPPED with the reason (not fatal; a pose the camera cannot see is common).
* The frames are combined (:func:`combine_readings`) into one
  :class:`~control.calibration.CalibrationSample` with ``T_base_flange = T_base_tool ·
  T_tool_flange``; the next pose begins.

The run ends DONE (a ``stopL``) once every pose is sampled or skipped with at least
``min_samples`` samples; it FAILS as soon as the samples taken plus the poses left cannot reach
``min_samples``. Every cycle before a DONE, FAILED or CANCELLED stage, before anything else,
these checks stop the robot (``stopL``) and FAIL the run with the cause:

* contact force ``|f − f_start|`` above ``force_abort_n`` (``f_start``: the wrist force at
  :func:`start_calibration_run`; no subject is in the chair, so any contact is a collision);
* measured TCP speed above ``speed_abort_mps``;
* the TCP outside ``workspace`` (control.safety.check_workspace), when one is set;
* the pose not finished within its planned move time plus ``pose_timeout_s``.

No keep-out sphere exists during calibration (SAFETY.md req 6: no motion toward a subject
without a valid calibration, so the chair is empty), and coil-marker tracking only matters
while sampling. In DONE, FAILED and CANCELLED the step commands nothing at all.

Cost per cycle: one plan sample, one rotation log and a few small vector operations (about
50 µs while moving, 10 µs at rest, on the development machine); the plan is made and the frames
combined once per pose (at most :data:`MAX_FRAMES_PER_POSE` 4×4 matrices; about 0.3 ms for
10 frames, in the one cycle that finishes a pose). The pose set's diversity is not checked at
the end (an O(n²) loop does not belong in a cycle): ``calibrate_robot_world_hand_eye`` checks
it on the samples (:func:`samples`) and names the problem.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, replace

import numpy as np

from control.arrays import (
    ArrayLike,
    FloatArray,
    Transform,
    Vec3,
    as_array,
    as_float,
    float_field,
    int_field,
)
from control.calibration import CalibrationSample
from control.calibration_poses import (
    MIN_SAMPLES,
    PoseDiversityParams,
    ShellPoseParams,
    shell_calibration_poses,
)
from control.commands import Command, SpeedL, StopL
from control.controller import Measurement
from control.errors import InvalidInput
from control.frames import (
    invert,
    make_transform,
    matrix_to_rotvec,
    orthonormalize,
    validate_transform,
)
from control.profiles import plan_rotation, synchronise, trapezoid_profile
from control.safety import HARD_CAPS, SafetyLimits, Workspace, check_workspace
from control.segments import LineSegment, MotionPlan
from control.tracker.protocol import ToolPose, ToolStatus, TrackerFrame

SPEED_CAP_MPS = 0.1
"""Highest calibration TCP speed [m/s] accepted (well under SAFETY.md's 250 mm/s free-space
cap: calibration poses are close to the tracker and to where the head will be)."""
ANGULAR_SPEED_CAP_RPS = 0.5
"""Highest calibration angular speed [rad/s] accepted (0.5 rad/s: a 0.15 m coil edge moves at
75 mm/s)."""
PLAN_SPEED_FRACTION = 0.8
"""Fraction of the speed caps the plans cruise at; the rest is headroom for the correction."""
MAX_FRAMES_PER_POSE = 120
"""Most frames combined per pose (2 s of a 60 Hz tracker); bounds the one-cycle combine cost."""
OUTLIER_FACTOR = 3.0
"""A frame whose deviation from the pose's mean exceeds this × the median deviation (and the
floors below) is left out of the combined pose (:func:`combine_readings`)."""
OUTLIER_FLOOR_M = 0.1e-3
"""Position deviation [m] never counted as an outlier (about the tracker's 0.12 mm RMS)."""
OUTLIER_FLOOR_RAD = math.radians(0.1)
"""Rotation deviation [rad] never counted as an outlier."""


class CalibrationStage(enum.StrEnum):
    """Where a calibration run is (module docstring)."""

    MOVING = "moving"
    SETTLING = "settling"
    SAMPLING = "sampling"
    DONE = "done"
    FAILED = "failed"
    CANCELLED = "cancelled"


FINAL_STAGES = frozenset(
    {CalibrationStage.DONE, CalibrationStage.FAILED, CalibrationStage.CANCELLED}
)
"""Stages in which the run commands nothing."""


def _positive(params: object, name: str, high: float) -> float:
    """A parameter field in (0, ``high``], stored as a float (control.arrays.float_field)."""
    return float_field(params, name, low=0.0, low_open=True, high=high)


@dataclass(frozen=True)
class CalibrationRunParams:
    """Speeds, gains, timing and abort thresholds of a calibration run; SI units.

    Attributes:
        speed_mps: TCP speed cap [m/s] of every command, (0, 0.1] and at most
            ``safety.speed_free_mps``; default 50 mm/s.
        angular_speed_rps: angular speed cap [rad/s] of every command, (0, 0.5]; default 0.25.
        acceleration_mps2: ``speedL`` acceleration [m/s²] and the plans' linear acceleration,
            (0, 1]; default 0.25 (50 mm/s reached in 0.2 s over 5 mm).
        angular_acceleration_rps2: the plans' angular acceleration [rad/s²], (0, 2]; default
            0.5.
        position_gain: [1/s] correction of the position error, (0, 20]; default 5 (as the
            controller: a 1 mm lag adds 5 mm/s).
        rotation_gain: [1/s] correction of the orientation error, (0, 20]; default 5.
        settle_s: time [s] at rest after arrival before sampling, [0, 10]; default 0.5.
        rest_speed_mps: TCP speed [m/s] at or below which the robot counts as at rest,
            (0, 0.01]; default 1 mm/s.
        frames_per_pose: distinct fresh tracker frames combined per pose,
            [1, MAX_FRAMES_PER_POSE]; default 10 (1/6 s at 60 Hz).
        position_tolerance_m: arrival tolerance [m] on the TCP position, (0, 5 mm]; default
            0.5 mm.
        angle_tolerance_rad: arrival tolerance [rad] on the TCP orientation, (0, 1°];
            default 0.1°.
        pose_timeout_s: time [s] a pose may take beyond its planned move duration (arrival,
            settling, sampling) before the run FAILS naming the pose, (0, 600] and more than
            ``settle_s + marker_wait_s`` (so that an unseen marker skips the pose first);
            default 10.
        marker_wait_s: time [s] without a usable coil-marker frame while sampling after which
            the pose is SKIPPED, (0, 60]; default 2.
        min_samples: fewest samples the run must end with, [6, 1000]; default 6 (the
            multi-pose solver's minimum, control.calibration_poses.MIN_SAMPLES).
        force_abort_n: contact force [N] above the start's wrist force that means a collision,
            (0, safety.force_abort_n]; default 20 N. The UR removes the configured payload;
            what the start's baseline cannot remove is a sensor bias that turns with the tool
            (up to twice the bias across the poses), hence not lower by default.
        speed_abort_mps: measured TCP speed [m/s] above which the run FAILS,
            [speed_mps, safety.speed_free_mps]; default 0.1 (the calibration cap).
        stop_deceleration_mps2: ``stopL`` deceleration [m/s²] of every stop, (0, 2];
            default 0.5 (as the controller).
        coil_tool: the coil marker's tracker tool name; default "coil".
        workspace: the installation's workspace (as ``ControllerParams.workspace``), or None:
            unchecked. When set, every pose and every cycle's TCP must lie inside it.
        safety: the active safety limits (caps for the values above and the fit-error limit).

    Raises:
        InvalidInput: a value outside its interval (the message gives it).
    """

    speed_mps: float = 0.05
    angular_speed_rps: float = 0.25
    acceleration_mps2: float = 0.25
    angular_acceleration_rps2: float = 0.5
    position_gain: float = 5.0
    rotation_gain: float = 5.0
    settle_s: float = 0.5
    rest_speed_mps: float = 0.001
    frames_per_pose: int = 10
    position_tolerance_m: float = 0.5e-3
    angle_tolerance_rad: float = math.radians(0.1)
    pose_timeout_s: float = 10.0
    marker_wait_s: float = 2.0
    min_samples: int = MIN_SAMPLES
    force_abort_n: float = 20.0
    speed_abort_mps: float = 0.1
    stop_deceleration_mps2: float = 0.5
    coil_tool: str = "coil"
    workspace: Workspace | None = None
    safety: SafetyLimits = HARD_CAPS

    def __post_init__(self) -> None:
        if not isinstance(self.safety, SafetyLimits):
            raise InvalidInput("CalibrationRunParams.safety must be a SafetyLimits")
        if self.workspace is not None and not isinstance(self.workspace, Workspace):
            raise InvalidInput("CalibrationRunParams.workspace must be a Workspace or None")
        if not isinstance(self.coil_tool, str) or not self.coil_tool:
            raise InvalidInput("CalibrationRunParams.coil_tool must be a non-empty tool name")
        speed = _positive(self, "speed_mps", min(SPEED_CAP_MPS, self.safety.speed_free_mps))
        _positive(self, "angular_speed_rps", ANGULAR_SPEED_CAP_RPS)
        _positive(self, "acceleration_mps2", 1.0)
        _positive(self, "angular_acceleration_rps2", 2.0)
        _positive(self, "position_gain", 20.0)
        _positive(self, "rotation_gain", 20.0)
        settle = float_field(self, "settle_s", low=0.0, high=10.0)
        _positive(self, "rest_speed_mps", 0.01)
        int_field(self, "frames_per_pose", low=1, high=MAX_FRAMES_PER_POSE)
        _positive(self, "position_tolerance_m", 5e-3)
        _positive(self, "angle_tolerance_rad", math.radians(1.0))
        wait = _positive(self, "marker_wait_s", 60.0)
        timeout = _positive(self, "pose_timeout_s", 600.0)
        if not timeout > settle + wait:
            raise InvalidInput(
                "CalibrationRunParams.pose_timeout_s must exceed settle_s + marker_wait_s "
                f"({settle + wait:g} s) so that an unseen marker skips a pose before it times "
                f"out, got {timeout:g}"
            )
        int_field(self, "min_samples", low=MIN_SAMPLES, high=1000)
        _positive(self, "force_abort_n", self.safety.force_abort_n)
        float_field(self, "speed_abort_mps", low=speed, high=self.safety.speed_free_mps)
        _positive(self, "stop_deceleration_mps2", 2.0)


@dataclass(frozen=True)
class MarkerReading:
    """One tracker frame collected while sampling, with the robot's pose of that cycle.

    Attributes:
        frame_number: the tracker's frame number.
        T_cam_marker: (4, 4) the coil marker in the camera [m].
        T_base_tool: (4, 4) the measured TCP pose of the cycle the frame arrived in [m].
    """

    frame_number: int
    T_cam_marker: Transform
    T_base_tool: Transform


@dataclass(frozen=True)
class PoseSample:
    """One pose's sample and how it was made (:func:`combine_readings`).

    Attributes:
        pose_index: the calibration pose (0-based).
        sample: the flange and coil-marker poses.
        frame_numbers: the tracker frames combined, increasing (outliers included).
        frames_rejected: frames left out of the combination as outliers.
        spread_mm: RMS distance [mm] of the kept frames' marker positions from the sample's.
        spread_deg: RMS angle [deg] of the kept frames' marker rotations from the sample's.
    """

    pose_index: int
    sample: CalibrationSample
    frame_numbers: tuple[int, ...]
    frames_rejected: int
    spread_mm: float
    spread_deg: float


@dataclass(frozen=True)
class SkippedPose:
    """A calibration pose (0-based ``pose_index``) that gave no sample, and why."""

    pose_index: int
    reason: str


@dataclass(frozen=True)
class CalibrationRunState:
    """Everything the run remembers between cycles (frozen; every step returns a new one).

    Attributes:
        poses: (n, 4, 4) read-only TCP target poses ``T_base_tool`` [m].
        T_tool_flange: (4, 4) the flange in the TCP frame [m].
        stage: where the run is.
        pose_index: the pose being worked on (0-based; ``n`` once all are done).
        plan: the move to the current pose (plan time 0 at ``pose_t0_s``).
        pose_t0_s: time [s] the current pose began (its plan's time 0).
        baseline_force: (3,) wrist force [N] at the start (base axes).
        stop_deceleration_mps2: ``stopL`` deceleration [m/s²] (for :func:`cancel_calibration_run`).
        last_frame_number: the largest tracker frame number seen (-1: none yet).
        rest_since_s: time [s] the robot has been at rest since (SETTLING), or None.
        marker_seen_s: time [s] sampling began or the last usable frame arrived.
        marker_problem: why the latest new frame was not usable (for the skip reason).
        readings: the frames collected at the current pose.
        results: one entry per sampled pose, in order.
        skipped: the skipped poses, in order.
        cause: why the run FAILED or was CANCELLED (None otherwise).
    """

    poses: FloatArray
    T_tool_flange: Transform
    stage: CalibrationStage
    pose_index: int
    plan: MotionPlan
    pose_t0_s: float
    baseline_force: Vec3
    stop_deceleration_mps2: float
    last_frame_number: int = -1
    rest_since_s: float | None = None
    marker_seen_s: float = -math.inf
    marker_problem: str = ""
    readings: tuple[MarkerReading, ...] = ()
    results: tuple[PoseSample, ...] = ()
    skipped: tuple[SkippedPose, ...] = ()
    cause: str | None = None

    @property
    def pose_count(self) -> int:
        """Number of calibration poses."""
        return int(self.poses.shape[0])


@dataclass(frozen=True)
class CalibrationProgress:
    """What the operator sees of a run (:func:`calibration_progress`).

    Attributes:
        pose_index: the pose being worked on (0-based; ``pose_count`` once all are done).
        pose_count: number of calibration poses.
        stage: where the run is.
        samples_taken: poses sampled so far.
        skipped: poses skipped so far.
        message: one line for the operator.
        spread_mm, spread_deg: the last sampled pose's frame spread [mm, deg], None before
            the first sample.
    """

    pose_index: int
    pose_count: int
    stage: CalibrationStage
    samples_taken: int
    skipped: int
    message: str
    spread_mm: float | None
    spread_deg: float | None


@dataclass(frozen=True)
class CalibrationStep:
    """One cycle's result.

    Attributes:
        state: the state for the next cycle.
        commands: robot commands to send in order (empty: send nothing).
        events: human-readable stage changes of this cycle, e.g. "pose 3/15 reached".
        progress: the run's progress after this cycle.
    """

    state: CalibrationRunState
    commands: tuple[Command, ...]
    events: tuple[str, ...]
    progress: CalibrationProgress


# --------------------------------------------------------------------------- start


def start_calibration_run(
    poses_T_base_tool: ArrayLike,
    T_tool_flange: ArrayLike,
    params: CalibrationRunParams,
    measurement: Measurement,
) -> CalibrationRunState:
    """Validate the pose set and plan the move to the first pose from the robot's pose.

    Args:
        poses_T_base_tool: (n, 4, 4) TCP poses to sample at, n >= ``params.min_samples``.
        T_tool_flange: (4, 4) the flange in the TCP frame (the inverse of the coil's
            ``T_flange_tool``).
        params: the run's parameters.
        measurement: this cycle's readings (start pose, baseline force, latest frame).

    Raises:
        InvalidInput: a pose or ``T_tool_flange`` is not a rigid transform (InvalidTransform),
            too few poses, a pose or the robot's TCP outside the workspace, or ``params`` /
            ``measurement`` of the wrong type.
    """
    if not isinstance(params, CalibrationRunParams):
        raise InvalidInput("params must be a CalibrationRunParams")
    if not isinstance(measurement, Measurement):
        raise InvalidInput("measurement must be a control.controller.Measurement")
    poses = as_array(poses_T_base_tool, (None, 4, 4), "poses_T_base_tool")
    for i, pose in enumerate(poses):
        poses[i] = validate_transform(pose, f"poses_T_base_tool[{i}]")
    if poses.shape[0] < params.min_samples:
        raise InvalidInput(
            f"poses_T_base_tool needs at least min_samples = {params.min_samples} poses, got "
            f"{poses.shape[0]}"
        )
    tool_flange = validate_transform(T_tool_flange, "T_tool_flange")
    if params.workspace is not None:
        for i, pose in enumerate(poses):
            outside = check_workspace(params.workspace, pose[:3, 3])
            if outside:
                raise InvalidInput(
                    f"calibration pose {i + 1}/{poses.shape[0]} is outside the workspace: "
                    f"{outside[0].message}"
                )
        outside = check_workspace(params.workspace, measurement.T_base_tool[:3, 3])
        if outside:
            raise InvalidInput(
                f"cannot start calibration: the robot is outside the workspace: "
                f"{outside[0].message}"
            )
    poses.setflags(write=False)
    tool_flange.setflags(write=False)
    baseline = measurement.wrench_base[:3].copy()
    baseline.setflags(write=False)
    frame = measurement.frame
    return CalibrationRunState(
        poses=poses,
        T_tool_flange=tool_flange,
        stage=CalibrationStage.MOVING,
        pose_index=0,
        plan=_plan_move(measurement.T_base_tool, poses[0], params),
        pose_t0_s=measurement.t_s,
        baseline_force=baseline,
        stop_deceleration_mps2=params.stop_deceleration_mps2,
        last_frame_number=-1 if frame is None else frame.frame_number,
    )


def _plan_move(T_from: Transform, T_to: Transform, params: CalibrationRunParams) -> MotionPlan:
    """Line + slerp from ``T_from`` to ``T_to`` (base frame), synchronised trapezoids cruising
    at PLAN_SPEED_FRACTION of the caps."""
    p_start, p_end = T_from[:3, 3].copy(), T_to[:3, 3].copy()
    rotation = plan_rotation(
        T_from[:3, :3],
        T_to[:3, :3],
        PLAN_SPEED_FRACTION * params.angular_speed_rps,
        params.angular_acceleration_rps2,
    )
    translation = trapezoid_profile(
        float(np.linalg.norm(p_end - p_start)),
        PLAN_SPEED_FRACTION * params.speed_mps,
        params.acceleration_mps2,
    )
    both = synchronise(translation, rotation.profile)
    segment = LineSegment(
        0,
        "calibration move",
        0.0,
        both.t_f,
        p_start,
        p_end,
        both.translation,
        replace(rotation, profile=both.rotation),
    )
    return MotionPlan((segment,), both.t_f)


# --------------------------------------------------------------------------- the step


_STILL = np.zeros(6)
_STILL.setflags(write=False)


def calibration_step(
    state: CalibrationRunState, measurement: Measurement, params: CalibrationRunParams
) -> CalibrationStep:
    """One control cycle of the run (module docstring). Pure: same inputs, same result."""
    if state.stage in FINAL_STAGES:
        return CalibrationStep(state, (), (), calibration_progress(state))
    fault = _check(state, measurement, params)
    if fault is not None:
        cause = f"calibration failed at {_pose(state)}: {fault}"
        return _end(state, CalibrationStage.FAILED, cause)
    frame = measurement.frame
    fresh: TrackerFrame | None = None
    if frame is not None and frame.frame_number > state.last_frame_number:
        fresh = frame
        state = replace(state, last_frame_number=frame.frame_number)
    if state.stage is CalibrationStage.MOVING:
        return _moving(state, measurement, params)
    at_rest = measurement.tcp_speed_mps <= params.rest_speed_mps
    if state.stage is CalibrationStage.SETTLING:
        return _settling(state, measurement.t_s, at_rest, params)
    return _sampling(state, measurement, fresh, at_rest, params)


def _check(
    state: CalibrationRunState, measurement: Measurement, params: CalibrationRunParams
) -> str | None:
    """The cause to stop for in this cycle (module docstring), or None. NaN trips."""
    force = measurement.wrench_base[:3] - state.baseline_force
    contact = math.sqrt(float(force @ force))
    if not contact <= params.force_abort_n:
        return (
            f"contact force {contact:.1f} N above the {params.force_abort_n:g} N calibration "
            "abort (a collision: nothing may touch the coil during calibration)"
        )
    speed = measurement.tcp_speed_mps
    if not speed <= params.speed_abort_mps:
        return (
            f"TCP speed {speed * 1e3:.1f} mm/s above the {params.speed_abort_mps * 1e3:g} mm/s "
            "calibration limit"
        )
    if params.workspace is not None:
        outside = check_workspace(params.workspace, measurement.T_base_tool[:3, 3])
        if outside:
            return outside[0].message
    allowed = state.plan.duration + params.pose_timeout_s
    if not measurement.t_s - state.pose_t0_s <= allowed:
        return (
            f"timed out: not finished {allowed:.1f} s after it began ({state.plan.duration:.1f} "
            f"s planned move + {params.pose_timeout_s:g} s), stage {state.stage.value}"
        )
    return None


def _moving(
    state: CalibrationRunState, measurement: Measurement, params: CalibrationRunParams
) -> CalibrationStep:
    """Follow the plan; arrived when its time is over and the pose is within tolerance."""
    plan = state.plan
    tau = min(max(measurement.t_s - state.pose_t0_s, 0.0), plan.duration)
    sample = plan.pose_at(tau)
    T, desired = measurement.T_base_tool, sample.T_base_tool
    position_error = desired[:3, 3] - T[:3, 3]
    rotation_error = matrix_to_rotvec(desired[:3, :3] @ T[:3, :3].T)
    if (
        tau >= plan.duration
        and math.sqrt(float(position_error @ position_error)) <= params.position_tolerance_m
        and math.sqrt(float(rotation_error @ rotation_error)) <= params.angle_tolerance_rad
    ):
        at_rest = measurement.tcp_speed_mps <= params.rest_speed_mps
        settling = replace(
            state,
            stage=CalibrationStage.SETTLING,
            rest_since_s=measurement.t_s if at_rest else None,
        )
        return _result(settling, _still(params), (f"{_pose(state)} reached",))
    v = _clamp(sample.velocity + params.position_gain * position_error, params.speed_mps)
    w = _clamp(
        sample.angular_velocity + params.rotation_gain * rotation_error, params.angular_speed_rps
    )
    return _result(state, (SpeedL(np.concatenate((v, w)), params.acceleration_mps2),), ())


def _clamp(vector: Vec3, cap: float) -> Vec3:
    """``vector`` scaled down to norm ``cap`` if longer (direction kept)."""
    norm = math.sqrt(float(vector @ vector))
    return vector * (cap / norm) if norm > cap else vector


def _settling(
    state: CalibrationRunState, t_s: float, at_rest: bool, params: CalibrationRunParams
) -> CalibrationStep:
    """Zero twist until the robot has been at rest for ``settle_s``."""
    if not at_rest:
        if state.rest_since_s is not None:
            state = replace(state, rest_since_s=None)
        return _result(state, _still(params), ())
    rest_since = t_s if state.rest_since_s is None else state.rest_since_s
    if t_s - rest_since < params.settle_s:
        if state.rest_since_s is None:
            state = replace(state, rest_since_s=rest_since)
        return _result(state, _still(params), ())
    sampling = replace(
        state,
        stage=CalibrationStage.SAMPLING,
        rest_since_s=rest_since,
        marker_seen_s=t_s,
        marker_problem="no new tracker frame arrived",
        readings=(),
    )
    return _result(sampling, _still(params), ())


def _sampling(
    state: CalibrationRunState,
    measurement: Measurement,
    fresh: TrackerFrame | None,
    at_rest: bool,
    params: CalibrationRunParams,
) -> CalibrationStep:
    """Collect usable fresh frames; combine them, or skip the pose when the marker stays
    unusable for ``marker_wait_s``."""
    t_s = measurement.t_s
    if not at_rest:
        moved = replace(state, stage=CalibrationStage.SETTLING, rest_since_s=None, readings=())
        return _result(
            moved,
            _still(params),
            (f"{_pose(state)}: the robot moved while sampling; settling again",),
        )
    if fresh is not None:
        tool = fresh.tools.get(params.coil_tool)
        problem = _unusable(tool, params)
        if problem is None and tool is not None:
            reading = MarkerReading(fresh.frame_number, tool.T_cam_tool, measurement.T_base_tool)
            state = replace(
                state,
                readings=(*state.readings, reading),
                marker_seen_s=t_s,
                marker_problem="no new tracker frame arrived",
            )
        else:
            state = replace(state, marker_problem=problem or "")
    if len(state.readings) >= params.frames_per_pose:
        result = combine_readings(state.readings, state.T_tool_flange, state.pose_index)
        done = replace(state, results=(*state.results, result), readings=())
        event = (
            f"{_pose(state)} sampled: {len(result.frame_numbers)} frames, spread "
            f"{result.spread_mm:.3f} mm / {result.spread_deg:.3f}°"
        )
        return _next_pose(done, measurement, params, event)
    if t_s - state.marker_seen_s > params.marker_wait_s:
        reason = f"{state.marker_problem} for {params.marker_wait_s:.1f} s"
        skipped = replace(
            state, skipped=(*state.skipped, SkippedPose(state.pose_index, reason)), readings=()
        )
        return _next_pose(skipped, measurement, params, f"{_pose(state)} skipped: {reason}")
    return _result(state, _still(params), ())


def _unusable(tool: ToolPose | None, params: CalibrationRunParams) -> str | None:
    """Why a coil-marker pose may not enter a sample, or None when it may."""
    if tool is None:
        return f"the tracker has no tool {params.coil_tool!r}"
    if tool.status is ToolStatus.OUT_OF_VOLUME:
        return "coil marker outside the tracker's measurement volume"
    if not tool.visible:
        return "coil marker not visible"
    limit = params.safety.fit_error_max_m
    if not tool.fit_error_m <= limit:
        return (
            f"coil marker fit error {tool.fit_error_m * 1e3:.2f} mm above the "
            f"{limit * 1e3:g} mm limit"
        )
    return None


def _next_pose(
    state: CalibrationRunState,
    measurement: Measurement,
    params: CalibrationRunParams,
    event: str,
) -> CalibrationStep:
    """After a sample or a skip: FAIL if ``min_samples`` is out of reach, DONE after the last
    pose, else plan the move to the next pose from the robot's pose."""
    index = state.pose_index + 1
    count = state.pose_count
    taken, left = len(state.results), count - index
    moved_on = replace(state, pose_index=index, rest_since_s=None)
    if taken + left < params.min_samples:
        cause = (
            f"calibration failed: {taken} usable pose(s) of {count} "
            f"({len(state.skipped)} skipped) and {left} left, at least {params.min_samples} "
            "samples are needed; make the coil marker visible from the poses"
        )
        return _end(moved_on, CalibrationStage.FAILED, cause, (event,))
    if left == 0:
        done = f"calibration run done: {taken} samples, {len(state.skipped)} pose(s) skipped"
        return _end(moved_on, CalibrationStage.DONE, None, (event, done))
    moving = replace(
        moved_on,
        stage=CalibrationStage.MOVING,
        plan=_plan_move(measurement.T_base_tool, state.poses[index], params),
        pose_t0_s=measurement.t_s,
    )
    return _result(moving, _still(params), (event, f"moving to {_pose(moving)}"))


def _still(params: CalibrationRunParams) -> tuple[Command, ...]:
    return (SpeedL(_STILL, params.acceleration_mps2),)


def _pose(state: CalibrationRunState) -> str:
    """'pose k/n', 1-based for the operator."""
    return f"pose {min(state.pose_index + 1, state.pose_count)}/{state.pose_count}"


def _result(
    state: CalibrationRunState, commands: tuple[Command, ...], events: tuple[str, ...]
) -> CalibrationStep:
    return CalibrationStep(state, commands, events, calibration_progress(state))


def _end(
    state: CalibrationRunState,
    stage: CalibrationStage,
    cause: str | None,
    events: tuple[str, ...] = (),
) -> CalibrationStep:
    """Enter a final stage with one ``stopL``."""
    ended = replace(state, stage=stage, cause=cause, readings=(), rest_since_s=None)
    stop: tuple[Command, ...] = (StopL(state.stop_deceleration_mps2),)
    return _result(ended, stop, events if cause is None else (*events, cause))


# --------------------------------------------------------------------------- operator, results


def cancel_calibration_run(state: CalibrationRunState, why: str) -> CalibrationStep:
    """The operator's Stop: ``stopL`` and CANCELLED with ``why``. A run already DONE, FAILED
    or CANCELLED is returned unchanged with no command (its first cause is kept)."""
    if state.stage in FINAL_STAGES:
        return CalibrationStep(state, (), (), calibration_progress(state))
    cause = f"calibration cancelled at {_pose(state)}: {why}"
    return _end(state, CalibrationStage.CANCELLED, cause)


def calibration_progress(state: CalibrationRunState) -> CalibrationProgress:
    """The run's progress for the operator (also in every :class:`CalibrationStep`)."""
    stage = state.stage
    if stage is CalibrationStage.MOVING:
        message = f"moving to {_pose(state)}"
    elif stage is CalibrationStage.SETTLING:
        message = f"settling at {_pose(state)}"
    elif stage is CalibrationStage.SAMPLING:
        message = f"sampling at {_pose(state)}: {len(state.readings)} frame(s)"
    elif stage is CalibrationStage.DONE:
        message = f"done: {len(state.results)} samples, {len(state.skipped)} pose(s) skipped"
    else:
        message = state.cause or stage.value
    last = state.results[-1] if state.results else None
    return CalibrationProgress(
        pose_index=state.pose_index,
        pose_count=state.pose_count,
        stage=stage,
        samples_taken=len(state.results),
        skipped=len(state.skipped),
        message=message,
        spread_mm=None if last is None else last.spread_mm,
        spread_deg=None if last is None else last.spread_deg,
    )


def samples(state: CalibrationRunState) -> tuple[CalibrationSample, ...]:
    """The run's samples, in pose order, for ``calibrate_robot_world_hand_eye``.

    Raises:
        InvalidInput: the run is not DONE (the message says its stage).
    """
    if state.stage is not CalibrationStage.DONE:
        raise InvalidInput(
            f"the calibration run is {state.stage.value}; samples are available once it is done"
        )
    return tuple(result.sample for result in state.results)


def combine_readings(
    readings: tuple[MarkerReading, ...], T_tool_flange: Transform, pose_index: int
) -> PoseSample:
    """Combine one pose's frames into one sample: a robust mean of the marker poses.

    The mean pose is the arithmetic mean of the translations and the chordal L2 mean of the
    rotations (the rotation nearest, in the Frobenius norm, to the mean rotation matrix; for
    the tracker's sub-degree scatter it equals the geodesic mean to second order). Frames
    whose position or rotation deviation from it exceeds ``OUTLIER_FACTOR`` × the median
    deviation (and ``OUTLIER_FLOOR_M`` / ``OUTLIER_FLOOR_RAD``) are left out and the mean is
    taken again over the rest; at least half the frames always stay. The robot's TCP poses of
    the kept frames are averaged the same way, and ``T_base_flange = T_base_tool ·
    T_tool_flange``. The spread is the RMS deviation of the kept frames from the result.

    Args:
        readings: at least one reading of one pose.
        T_tool_flange: (4, 4) the flange in the TCP frame [m].
        pose_index: the calibration pose the readings belong to.

    Raises:
        InvalidInput: no readings.
    """
    if not readings:
        raise InvalidInput("combine_readings needs at least one reading")
    markers = np.array([r.T_cam_marker for r in readings])
    tools = np.array([r.T_base_tool for r in readings])
    T_cam_marker = _mean_pose(markers)
    distance, angle = _deviations(markers, T_cam_marker)
    keep = (distance <= max(OUTLIER_FACTOR * float(np.median(distance)), OUTLIER_FLOOR_M)) & (
        angle <= max(OUTLIER_FACTOR * float(np.median(angle)), OUTLIER_FLOOR_RAD)
    )
    if not keep.all():
        T_cam_marker = _mean_pose(markers[keep])
        distance, angle = _deviations(markers[keep], T_cam_marker)
        tools = tools[keep]
    T_base_flange = _mean_pose(tools) @ T_tool_flange
    return PoseSample(
        pose_index=pose_index,
        sample=CalibrationSample(T_base_flange, T_cam_marker),
        frame_numbers=tuple(r.frame_number for r in readings),
        frames_rejected=int(np.count_nonzero(~keep)),
        spread_mm=float(np.sqrt(np.mean(distance**2))) * 1e3,
        spread_deg=math.degrees(float(np.sqrt(np.mean(angle**2)))),
    )


def _mean_pose(poses: FloatArray) -> Transform:
    """(4, 4) mean of (N, 4, 4) poses: mean translation, chordal L2 mean rotation."""
    return make_transform(
        orthonormalize(poses[:, :3, :3].mean(axis=0), "mean rotation"),
        poses[:, :3, 3].mean(axis=0),
    )


def _deviations(poses: FloatArray, mean: Transform) -> tuple[FloatArray, FloatArray]:
    """Distances [m] and angles [rad], (N,) each, of (N, 4, 4) poses from ``mean``.

    The angle comes from the chordal distance ``‖R_i − R‖_F = 2√2 sin(θ/2)``, accurate at the
    small angles of tracker noise (an arccos of the trace is not)."""
    distance = np.linalg.norm(poses[:, :3, 3] - mean[:3, 3], axis=1)
    chordal = np.linalg.norm(poses[:, :3, :3] - mean[:3, :3], axis=(1, 2))
    angle = 2.0 * np.arcsin(np.minimum(chordal / (2.0 * math.sqrt(2.0)), 1.0))
    return distance, angle


# --------------------------------------------------------------------------- pose sets

_SHELL = ShellPoseParams()
_DIVERSITY = PoseDiversityParams()


def calibration_poses_ahead(
    T_base_tool: ArrayLike,
    count: int,
    rng: np.random.Generator,
    distance_m: float = 0.3,
    *,
    T_tool_flange: ArrayLike,
    radius_spread_m: float = 0.05,
    cone_half_angle_rad: float = _SHELL.cone_half_angle_rad,
    tilt_max_rad: float = _SHELL.tilt_max_rad,
    roll_max_rad: float = _SHELL.roll_max_rad,
    diversity: PoseDiversityParams = _DIVERSITY,
) -> FloatArray:
    """Shell calibration poses (as TCP poses) around the point ``distance_m`` ahead of the TCP.

    What the worker uses when the operator starts a calibration from where the robot is (the
    coil in front of the tracker, pointing at the space where the head will be). The centre is
    ``x_c = p_tool + distance_m · z_tool``. The shell
    (control.calibration_poses.shell_calibration_poses) is built in a frame at ``x_c`` with the
    present flange's axes, its approach direction toward the present flange, and flange radii
    ``r₀ ± radius_spread_m`` with ``r₀ = |p_flange − x_c|``: the shell's nominal pose is the
    present one (same roll, so the marker keeps facing the tracker), and every pose points the
    coil at ``x_c`` within ``tilt_max_rad``. Reachability and visibility are not checked: a
    pose the camera cannot see is skipped by the run.

    Args:
        T_base_tool: (4, 4) the present TCP pose [m].
        count: number of poses, >= 6.
        rng: seeded numpy Generator.
        distance_m: distance [m] of the centre ahead of the TCP along tool +z, (0, 1].
        T_tool_flange: (4, 4) the flange in the TCP frame [m].
        radius_spread_m: half-width [m] of the radius band, >= 0 and below ``r₀``.
        cone_half_angle_rad, tilt_max_rad, roll_max_rad: as in ShellPoseParams.
        diversity: the pose set's diversity thresholds (checked on the flange poses).

    Returns:
        (count, 4, 4) TCP poses ``T_base_tool`` [m].

    Raises:
        InvalidInput: a bad transform, distance, spread or shell parameter.
        DegenerateGeometry: the parameters give a set that fails the diversity check.
    """
    T = validate_transform(T_base_tool, "T_base_tool")
    tool_flange = validate_transform(T_tool_flange, "T_tool_flange")
    distance = as_float(distance_m, "distance_m", low=0.0, low_open=True, high=1.0)
    T_base_flange = T @ tool_flange
    centre = T[:3, 3] + distance * T[:3, 2]
    R_local = T_base_flange[:3, :3]
    offset_local = R_local.T @ (T_base_flange[:3, 3] - centre)
    radius = float(np.linalg.norm(offset_local))
    spread = as_float(radius_spread_m, "radius_spread_m", low=0.0, high=radius, high_open=True)
    shell = ShellPoseParams(
        radius_min_m=radius - spread,
        radius_max_m=radius + spread,
        approach_base=(
            float(offset_local[0] / radius),
            float(offset_local[1] / radius),
            float(offset_local[2] / radius),
        ),
        cone_half_angle_rad=cone_half_angle_rad,
        tilt_max_rad=tilt_max_rad,
        roll_max_rad=roll_max_rad,
    )
    flange_local = shell_calibration_poses(np.zeros(3), count, rng, shell, diversity)
    result: FloatArray = make_transform(R_local, centre) @ flange_local @ invert(tool_flange)
    return result
