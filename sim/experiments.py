"""Running the controller against the twin: the pieces every experiment shares.

This is the part of ``sim/`` that may import the controller's decisions
(docs/architecture.md): it sets the controller up on the twin, so the twin itself
(``sim.twin`` and below) stays ignorant of them. One experiment run is the whole pipeline a
session runs on hardware, with the twin in place of the robot, the tracker and the head:

1. :func:`prepare`: multi-pose calibration with the robot moving the coil marker through shell
   poses in front of the twin's tracker (control.calibration), landmark and scalp
   digitization with the twin's stylus (FLE included), the head fit and the target
   (control.navigation). ``pipeline="ground_truth"`` skips both and uses the true camera
   pose and the true landmarks instead.
2. :func:`run`: the control loop (control.loop.run, the same loop and controller step the
   worker runs) from the approach (phases 1-4) or from a coil resting on the head at an
   offset, for ``duration_s`` of force control, with an optional head-stage move, recording
   the SPEC §6 metrics of every force-control cycle.
3. :func:`metrics`: the figures of one run (issue 3's ``M``: errors, times, forces, safety
   trips), computed from the record, never fixed text.

Experiments that share everything up to the start of force control (the paper's E1-E5) run the
approach once and branch from a copy of the twin and of the controller state at that moment
(:func:`approach_to_contact`, :func:`run_from`): every branch starts from the same contact, the
same e0 and the same sensor zero, and draws the same noise afterwards, so the runs differ only
in what the experiment varies.

Units: SI inside; the metrics' keys carry their units (``_mm``, ``_s``, ``_n``).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from types import MappingProxyType
from typing import Any, Literal, Protocol

import numpy as np

from control import calibration as cal
from control import calibration_poses as cal_poses
from control import controller as ctl
from control import frames, loop, navigation
from control.arrays import FloatArray, Transform, Vec3, as_vec3, float_field
from control.errors import InvalidInput
from control.landmarks import Landmarks, head_frame
from control.robot.protocol import Robot
from control.safety import Reaction
from control.tracker.protocol import ToolPose, Tracker, TrackerFrame, stylus_tip_in
from sim.twin import StageProfile, Twin, TwinParams

Pipeline = Literal["full", "ground_truth"]
LANDMARK_NAMES = ("nasion", "lpa", "rpa", "forehead", "inion", "vertex")
CONTACT_FORCE_KEPT_N = 1.0
"""E5: a cycle keeps contact when the (20 ms averaged) contact force is at least this [N]."""
FORCE_FILTER_S = 0.02
"""Moving average [s] applied to F_c before its minimum is taken (one sample's 0.5 N sensor
noise is not a loss of contact)."""
TORQUE_FILTER_S = 0.1
"""Moving average [s] of the tool-frame torque and of F_c before ‖τ_c‖/F_c is formed: the
UR5e's torque noise (σ 0.02 N·m in the twin) over a 3-5 N contact would otherwise read as a
contact centroid 10-25 mm off centre whatever the coil does."""
FINAL_WINDOW_S = 2.0
"""The "final" figures are means over the last 2 s of force control (issue 3)."""


# --------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class TargetSpec:
    """Which target navigation computes on the registered head.

    Attributes:
        kind: ``"ten_twenty"`` (a 10-20 position by ``name``), ``"beam_f3"`` (Beam F3 from
            the tape measures ``tape_m`` = (TT, NI, HC) [m], or from the fitted surface when
            None), or ``"manual"`` (``point_head_m`` (3,) [m] in the head frame built from
            the landmarks, projected onto the fitted scalp).
        name: the 10-20 name for ``ten_twenty`` (default F3, the left DLPFC).
        tape_m: Beam F3 tape measures [m], or None.
        point_head_m: manual point [m] in the head (ear-line) frame, or None.
    """

    kind: Literal["ten_twenty", "beam_f3", "manual"] = "ten_twenty"
    name: str = "F3"
    tape_m: tuple[float, float, float] | None = None
    point_head_m: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("ten_twenty", "beam_f3", "manual"):
            raise InvalidInput(
                f"target kind must be ten_twenty, beam_f3 or manual, got {self.kind!r}"
            )
        if self.kind == "manual" and self.point_head_m is None:
            raise InvalidInput("a manual target needs point_head_m (3 numbers, head frame, m)")
        if self.point_head_m is not None:
            point = as_vec3(self.point_head_m, "target point_head_m")
            object.__setattr__(self, "point_head_m", tuple(float(v) for v in point))
        if self.tape_m is not None:
            tape = np.asarray(self.tape_m, dtype=np.float64)
            if tape.shape != (3,) or not np.all(np.isfinite(tape)) or np.any(tape <= 0.0):
                raise InvalidInput(
                    f"target tape_m must be three tape measures > 0 m (TT, NI, HC), got "
                    f"{self.tape_m!r}"
                )
            object.__setattr__(self, "tape_m", tuple(float(v) for v in tape))

    def compute(self, model: navigation.HeadModel, landmarks: Landmarks) -> navigation.Target:
        """The target on ``model`` (head-marker frame)."""
        if self.kind == "ten_twenty":
            return navigation.ten_twenty_target(model, self.name)
        if self.kind == "beam_f3":
            if self.tape_m is None:
                return navigation.beam_f3_target(model)
            tt, ni, hc = self.tape_m
            return navigation.beam_f3_target(model, tt=tt, ni=ni, hc=hc)
        assert self.point_head_m is not None  # checked in __post_init__
        T_marker_head = head_frame(landmarks)
        point = frames.transform_point(T_marker_head, np.array(self.point_head_m))
        return navigation.manual_target(model, point)


@dataclass(frozen=True)
class InContactStart:
    """Start with the coil resting on the head instead of approaching from the start pose.

    The coil is placed, from the true geometry, with its axis along the target's axis, its
    centre ``offset_m`` from the target in the target's tangent plane, in the direction
    ``direction_rad`` from the target frame's +x (toward the coil handle), and
    ``clearance_m`` above the true scalp along its axis. The controller then starts at phase
    4 (control.controller.start_at_contact): retreat 5 mm, zero the F/T sensor, return, force
    control.

    Attributes:
        offset_m: [0, 0.04] m.
        direction_rad: angle in the tangent plane [rad].
        clearance_m: gap [0, 0.005] m between the floor centre and the scalp.
    """

    offset_m: float = 0.01
    direction_rad: float = 0.0
    clearance_m: float = 0.001

    def __post_init__(self) -> None:
        float_field(self, "offset_m", low=0.0, high=0.04)
        float_field(self, "direction_rad")
        float_field(self, "clearance_m", low=0.0, high=0.005)


@dataclass(frozen=True)
class StageMove:
    """A head-stage move during force control (paper §VII-D: the dummy moved 7 mm).

    Attributes:
        start_s: when the move begins [s] after force control started.
        displacement_m: (3,) stage travel [m] in base axes (each within the stage's travel).
        speed_mps: speed along the straight path [m/s] (> 0; a micrometer turned by hand is
            about 1 mm/s).
        retarget: navigation re-estimates the target from the tracked headband (the paper);
            False holds the headband pose seen when the move began, so the controller keeps
            pressing toward where the target was.
    """

    start_s: float = 10.0
    displacement_m: tuple[float, float, float] = (0.007, 0.007, 0.0)
    speed_mps: float = 0.001
    retarget: bool = True

    def __post_init__(self) -> None:
        float_field(self, "start_s", low=0.0)
        d = as_vec3(self.displacement_m, "stage displacement_m")
        object.__setattr__(self, "displacement_m", tuple(float(v) for v in d))
        float_field(self, "speed_mps", low=0.0, high=0.05, low_open=True)

    @property
    def duration_s(self) -> float:
        """How long the move lasts [s]."""
        return float(np.linalg.norm(self.displacement_m)) / self.speed_mps

    def profile(self, t_force_control_s: float) -> Callable[[float], Vec3]:
        """Stage offset (3,) [m] as a function of simulated time, force control having
        started at ``t_force_control_s``."""
        d = np.array(self.displacement_m)
        t_begin, length = t_force_control_s + self.start_s, self.duration_s

        def offset(t: float) -> Vec3:
            if length <= 0.0:
                return d.copy()
            fraction = min(max((t - t_begin) / length, 0.0), 1.0)
            return fraction * d

        return offset


@dataclass(frozen=True)
class ExperimentConfig:
    """One run on the twin.

    Attributes:
        twin: the twin (head, noise, F/T, scalp contact, seed).
        target: the target navigation computes.
        start: None for the full approach from the twin's start pose (phases 1-4), or an
            :class:`InContactStart`.
        controller: the controller's parameters (force law, force profile, k_p, limits).
        stage: a head-stage move during force control, or None (head fixed).
        duration_s: force control to run [s] (0, 600].
        pipeline: ``"full"`` (calibrate and register through the twin) or ``"ground_truth"``.
        calibration_poses: shell poses of the multi-pose calibration (>= 6).
        scalp_points: digitized scalp points besides the six landmarks.
    """

    twin: TwinParams = field(default_factory=TwinParams)
    target: TargetSpec = field(default_factory=TargetSpec)
    start: InContactStart | None = None
    controller: ctl.ControllerParams = field(default_factory=ctl.ControllerParams)
    stage: StageMove | None = None
    duration_s: float = 30.0
    pipeline: Pipeline = "full"
    calibration_poses: int = 15
    scalp_points: int = 20

    def __post_init__(self) -> None:
        float_field(self, "duration_s", low=0.0, high=600.0, low_open=True)
        if self.pipeline not in ("full", "ground_truth"):
            raise InvalidInput(f"pipeline must be full or ground_truth, got {self.pipeline!r}")
        for name, low in (("calibration_poses", 6), ("scalp_points", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise InvalidInput(f"{name} must be an integer >= {low}, got {value!r}")


# --------------------------------------------------------------------------- preparation


@dataclass(frozen=True)
class Prepared:
    """What calibration and registration produced, and how good it was against the truth.

    Attributes:
        setup: the controller's Setup.
        landmarks: the digitized landmarks (head-marker frame).
        report: JSON-ready figures (calibration residuals and error at the head, FRE-like
            landmark error, target error against the true target).
    """

    setup: ctl.Setup
    landmarks: Landmarks
    report: dict[str, Any]


def _truth_landmarks(twin: Twin) -> Landmarks:
    return _landmarks(twin.landmarks_in_head_marker())


def _landmarks(named: dict[str, Vec3], scalp: FloatArray | None = None) -> Landmarks:
    return Landmarks(
        nasion=named["nasion"],
        lpa=named["lpa"],
        rpa=named["rpa"],
        forehead=named["forehead"],
        inion=named["inion"],
        vertex=named["vertex"],
        scalp_points=np.empty((0, 3)) if scalp is None else scalp,
    )


def _setup(
    T_base_cam: Transform,
    model: navigation.HeadModel,
    target: navigation.Target,
    T_tool_marker: Transform,
) -> ctl.Setup:
    sphere = navigation.keep_out_sphere(model)
    return ctl.Setup(
        T_base_cam,
        navigation.target_pose(target, model),
        sphere.centre,
        sphere.radius,
        model.up,
        T_tool_marker=T_tool_marker,
    )


def _tool_marker(twin: Twin, T_flange_marker: Transform) -> Transform:
    """The coil marker in the tool (TCP) frame from a flange-frame one (4, 4)."""
    return frames.invert(twin.params.scene.coil.T_flange_tool) @ T_flange_marker


def ground_truth_setup(twin: Twin, target_name: str = "F3") -> ctl.Setup:
    """The controller's Setup from the twin's true camera pose and true landmarks.

    Calibration and registration are skipped (they are tested on their own): the target is
    the 10-20 position ``target_name`` on an ellipsoid fitted to the exact NAS, LPA, RPA,
    forehead, inion and vertex, the keep-out sphere is the one of that head model, and the
    coil marker's true mounting feeds the calibration-consistency check.
    """
    landmarks = _truth_landmarks(twin)
    model = navigation.head_model(landmarks, "ellipsoid")
    target = navigation.ten_twenty_target(model, target_name)
    return _setup(twin.T_base_cam, model, target, _tool_marker(twin, twin.params.T_flange_marker))


def _calibrate(twin: Twin, count: int, rng: np.random.Generator) -> cal.MultiPoseCalibration:
    """Move the coil through shell poses above the head and solve AX = ZB (SPEC §1).

    At each pose the arm settles (move_l returns once within 0.01 mm), five periods pass so
    that the tracker's frame is measured at rest, and the robot's flange pose and the coil
    marker's tracked pose form one sample.

    Raises:
        InvalidInput: the robot refused a move (unreachable pose) or the marker was not seen.
    """
    robot, T_tool_flange = twin.robot, frames.invert(twin.params.scene.coil.T_flange_tool)
    centre = twin.T_base_head() @ np.append(twin.params.scene.head.geometry.centre_head, 1.0)
    poses = cal_poses.shell_calibration_poses(centre[:3], count, rng)
    T_flange_tool = twin.params.scene.coil.T_flange_tool
    samples = []
    for T_flange in poses:
        tcp = frames.matrix_to_ur_pose(T_flange @ T_flange_tool)
        if not robot.move_l(tcp, 0.1, 0.5):
            raise InvalidInput(f"calibration pose not reached: {robot.last_error}")
        twin.run_periods(25)  # > one tracker frame plus its latency at rest
        frame = twin.tracker.latest_frame()
        if frame is None or not frame.tool("coil").visible:
            raise InvalidInput("calibration: the coil marker is not visible at a shell pose")
        T_base_flange = frames.ur_pose_to_matrix(robot.tcp_pose(), "tcp_pose") @ T_tool_flange
        samples.append(cal.CalibrationSample(T_base_flange, frame.tool("coil").T_cam_tool))
    return cal.calibrate_robot_world_hand_eye(samples)


def _digitize(twin: Twin, count: int, rng: np.random.Generator) -> Landmarks:
    """Touch the six landmarks and ``count`` scalp points with the twin's stylus."""
    T_marker_head = frames.invert(twin.params.T_head_marker)
    geometry = twin.params.scene.head.geometry

    def touch(point_head: FloatArray) -> Vec3:
        point = frames.transform_point(T_marker_head, point_head)
        frame = twin.digitize(point)
        return stylus_tip_in(frame, "stylus", "head", twin.tracker.tip_stylus)

    truth = geometry.landmarks_head()
    named = {name: touch(truth[name]) for name in LANDMARK_NAMES}
    scalp = [touch(p) for p in geometry.scalp_points_head(rng, count)]
    return _landmarks(named, np.array(scalp).reshape(-1, 3))


def prepare(config: ExperimentConfig) -> Prepared:
    """Calibration, registration and target for ``config`` (module docstring, step 1).

    The preparation runs on its own twin (same bench, its own noise stream), as a session's
    calibration and registration come before its treatment runs.

    Raises:
        InvalidInput: a calibration pose is unreachable, the calibration is rejected, or the
            target cannot be computed.
    """
    seed = np.random.SeedSequence([config.twin.seed, 1])
    twin = Twin(replace(config.twin, seed=int(seed.generate_state(1)[0])))
    twin.run_periods(20)
    rng = np.random.default_rng(seed.spawn(1)[0])
    truth_landmarks = _truth_landmarks(twin)
    truth_model = navigation.head_model(truth_landmarks, "ellipsoid")
    true_target = config.target.compute(truth_model, truth_landmarks)
    report: dict[str, Any] = {"pipeline": config.pipeline}
    if config.pipeline == "ground_truth":
        truth = _tool_marker(twin, twin.params.T_flange_marker)
        setup = _setup(twin.T_base_cam, truth_model, true_target, truth)
        return Prepared(setup, truth_landmarks, report)

    calibration = _calibrate(twin, config.calibration_poses, rng)
    verdict = cal.check_calibration(calibration)
    if not verdict.accepted:
        raise InvalidInput("calibration rejected: " + "; ".join(verdict.reasons))
    landmarks = _digitize(twin, config.scalp_points, rng)
    model = navigation.head_model(landmarks, "ellipsoid")
    target = config.target.compute(model, landmarks)
    setup = _setup(
        calibration.T_base_cam, model, target, _tool_marker(twin, calibration.T_flange_marker)
    )
    # Errors against the truth, where the target sits (the head).
    T_base_marker = twin.T_base_head() @ twin.params.T_head_marker
    x_true = frames.transform_point(T_base_marker, true_target.point)
    x_cam = frames.transform_point(twin.T_cam_base, x_true)
    calibration_error = frames.transform_point(calibration.T_base_cam, x_cam) - x_true
    true_landmarks = twin.landmarks_in_head_marker()
    landmark_errors = [
        float(np.linalg.norm(getattr(landmarks, name) - true_landmarks[name]))
        for name in LANDMARK_NAMES
    ]
    report.update(
        {
            "calibration_poses": calibration.sample_count,
            "calibration_rms_mm": round(calibration.rms_mm, 3),
            "calibration_rms_deg": round(calibration.rms_deg, 3),
            "calibration_outliers": int(calibration.outliers.sum()),
            "calibration_error_at_target_mm": _mm(float(np.linalg.norm(calibration_error))),
            "landmark_error_rms_mm": _mm(float(np.sqrt(np.mean(np.square(landmark_errors))))),
            "head_fit_rms_mm": _mm(model.fit_rms),
            "target_error_mm": _mm(float(np.linalg.norm(target.point - true_target.point))),
        }
    )
    return Prepared(setup, landmarks, report)


# --------------------------------------------------------------------------- running


class HeldHeadTracker:
    """A Tracker that passes frames through but, once :meth:`hold` is called, reports the
    headband pose seen at that moment: navigation no longer follows the head (the
    no-retargeting control of a head-move experiment)."""

    def __init__(self, tracker: Tracker, head_tool: str = "head") -> None:
        self._tracker, self._tool = tracker, head_tool
        self._held: ToolPose | None = None

    def hold(self) -> None:
        """Freeze the headband pose at the latest frame's."""
        frame = self._tracker.latest_frame()
        self._held = None if frame is None else frame.tool(self._tool)

    def tool_names(self) -> tuple[str, ...]:
        """The wrapped tracker's tools."""
        return self._tracker.tool_names()

    def latest_frame(self) -> TrackerFrame | None:
        """The wrapped tracker's frame, with the headband held once :meth:`hold` was called."""
        frame = self._tracker.latest_frame()
        if frame is None or self._held is None:
            return frame
        return replace(frame, tools=MappingProxyType({**frame.tools, self._tool: self._held}))

    def close(self) -> None:
        """Close the wrapped tracker."""
        self._tracker.close()


class ExplainingRobot(Robot, Protocol):
    """A Robot that says why it refused a command (the run's ``end``)."""

    @property
    def last_error(self) -> str:
        """Why the last command was refused ("" when none was)."""
        ...


class Rig(Protocol):
    """What :func:`run` drives: the twin itself (the default), or a robot and tracker on other
    backends with a truth source (``sim.ur_emulator.rig.RTDERig``: ur_rtde and OpenIGTLink
    against the UR emulator)."""

    @property
    def robot(self) -> ExplainingRobot:
        """The robot behind the Robot Protocol."""
        ...

    @property
    def tracker(self) -> Tracker:
        """The tracker behind the Tracker Protocol."""
        ...

    def set_stage_motion(self, profile: StageProfile | None) -> None:
        """Move the head stage along ``profile(t)`` (robot clock), or stop it."""
        ...

    def stage_offset(self) -> Vec3:
        """The head stage's offset (3,) [m] from rest, base axes (ground truth)."""
        ...


@dataclass
class Record:
    """What a run recorded, one row per force-control cycle (arrays filled by :func:`run`).

    ``t_s`` is time since force control started. ``safety`` lists every safety verdict with
    a reaction (time, reaction name, violation kind, message), whatever the phase; ``events``
    the controller's events; ``end`` the last phase or the fault's cause.
    """

    t_s: list[float] = field(default_factory=list)
    e: list[float] = field(default_factory=list)
    e_n: list[float] = field(default_factory=list)
    e_p: list[float] = field(default_factory=list)
    theta: list[float] = field(default_factory=list)
    force: list[float] = field(default_factory=list)
    contact_force: list[float] = field(default_factory=list)
    torque_tool: list[FloatArray] = field(default_factory=list)
    stage_m: list[FloatArray] = field(default_factory=list)
    safety: list[tuple[float, str, str, str]] = field(default_factory=list)
    events: list[tuple[float, str]] = field(default_factory=list)
    t_force_control_s: float | None = None
    end: str = ""
    move: tuple[float, float] | None = None  # (start, end) [s] of a stage move, force-control time

    def arrays(self) -> dict[str, FloatArray]:
        """The per-cycle series as arrays (torque (N, 3), stage (N, 3), others (N,))."""
        out = {
            name: np.array(getattr(self, name), dtype=np.float64)
            for name in ("t_s", "e", "e_n", "e_p", "theta", "force", "contact_force")
        }
        out["torque_tool"] = np.array(self.torque_tool, dtype=np.float64).reshape(-1, 3)
        out["stage_m"] = np.array(self.stage_m, dtype=np.float64).reshape(-1, 3)
        return out


@dataclass
class Branch:
    """A twin and controller state to continue from (see :func:`approach_to_contact`)."""

    twin: Twin
    state: ctl.ControllerState
    setup: ctl.Setup
    record: Record


def _note_safety(record: Record, t: float, step: ctl.Step) -> None:
    cause = step.verdict.cause
    if cause is not None and step.verdict.reaction > Reaction.NONE:
        record.safety.append((t, step.verdict.reaction.name, str(cause.kind), cause.message))


def _recorder(
    twin: Rig, config: ExperimentConfig, record: Record, tracker: HeldHeadTracker | None
) -> Callable[[float, ctl.Step], None]:
    robot, cycles = twin.robot, round(config.duration_s / config.controller.period_s)
    stage, moved = config.stage, [False]

    def on_step(t: float, step: ctl.Step) -> None:
        for event in step.events:
            record.events.append((t, event))
        _note_safety(record, t, step)
        m = step.metrics
        if m is None or len(record.t_s) >= cycles:
            return
        if record.t_force_control_s is None:
            record.t_force_control_s = t
            if stage is not None:
                twin.set_stage_motion(stage.profile(t))
                record.move = (stage.start_s, stage.start_s + stage.duration_s)
        t_fc = t - record.t_force_control_s
        if stage is not None and tracker is not None and not moved[0] and t_fc >= stage.start_s:
            tracker.hold()
            moved[0] = True
        R = frames.rotvec_to_matrix(robot.tcp_pose()[3:])
        record.t_s.append(t_fc)
        record.e.append(m.e)
        record.e_n.append(m.e_n)
        record.e_p.append(m.e_p)
        record.theta.append(m.theta)
        record.force.append(m.commanded_force)
        record.contact_force.append(m.contact_force)
        record.torque_tool.append(R.T @ robot.tcp_force()[3:])
        record.stage_m.append(twin.stage_offset())

    return on_step


def in_contact_pose(config: ExperimentConfig, start: InContactStart) -> Transform:
    """The true TCP pose of an :class:`InContactStart` (from the bench's geometry)."""
    head = config.twin.scene.head
    T_marker_head = frames.invert(config.twin.T_head_marker)
    landmarks = _landmarks(
        {
            name: frames.transform_point(T_marker_head, point)
            for name, point in head.geometry.landmarks_head().items()
        }
    )
    model = navigation.head_model(landmarks, "ellipsoid")
    T_marker_target = navigation.target_pose(config.target.compute(model, landmarks), model)
    T_base_target = head.T_base_head @ config.twin.T_head_marker @ T_marker_target
    R, x = T_base_target[:3, :3], T_base_target[:3, 3]
    tangent = math.cos(start.direction_rad) * R[:, 0] + math.sin(start.direction_rad) * R[:, 1]
    axis = R[:, 2]
    outside = x + start.offset_m * tangent - 0.05 * axis
    T_head_base = frames.invert(head.T_base_head)
    hit = head.geometry.ray_exit_head(
        frames.transform_point(T_head_base, outside), T_head_base[:3, :3] @ axis
    )
    if hit is None:
        raise InvalidInput("in-contact start: the offset point is not over the head")
    return frames.make_transform(R, outside + (hit - start.clearance_m) * axis)


def _held_tracker(twin: Rig, config: ExperimentConfig) -> HeldHeadTracker | None:
    """The headband-holding wrapper when a stage move is run without retargeting."""
    if config.stage is None or config.stage.retarget:
        return None
    return HeldHeadTracker(twin.tracker)


def _twin_for(config: ExperimentConfig) -> Twin:
    params = config.twin
    if config.start is not None:
        params = replace(params, start_tool_pose=in_contact_pose(config, config.start))
    twin = Twin(params)
    twin.run_periods(20)  # the tracker's first frames (60 Hz, ~14 ms latency)
    return twin


def run(
    config: ExperimentConfig, prepared: Prepared | None = None, *, rig: Rig | None = None
) -> Record:
    """One run (module docstring, step 2); ``prepared`` defaults to :func:`prepare`'s.

    ``rig``: run on this robot/tracker pair instead of a twin built from ``config`` (its
    twin parameters are then the rig's business, e.g. an emulator built from them).
    """
    prepared = prepare(config) if prepared is None else prepared
    twin: Rig = _twin_for(config) if rig is None else rig
    record = Record()
    tracker = _held_tracker(twin, config)
    begin = ctl.start if config.start is None else ctl.start_at_contact
    return _finish(twin, config, prepared.setup, record, tracker, begin=begin)


def _finish(
    twin: Rig,
    config: ExperimentConfig,
    setup: ctl.Setup,
    record: Record,
    tracker: HeldHeadTracker | None,
    *,
    state: ctl.ControllerState | None = None,
    begin: Callable[[ctl.Setup, ctl.ControllerParams, ctl.Measurement], ctl.ControllerState] = (
        ctl.start
    ),
) -> Record:
    cycles = round(config.duration_s / config.controller.period_s)
    on_step = _recorder(twin, config, record, tracker)
    result = loop.run(
        twin.robot,
        twin.tracker if tracker is None else tracker,
        setup,
        config.controller,
        duration_s=config.duration_s + 300.0,
        on_step=on_step,
        stop_when=lambda step: len(record.t_s) >= cycles,
        state=state,
        begin=begin,
    )
    record.end = result.state.cause or result.state.phase.value
    if result.refused is not None:
        record.end = f"robot refused {result.refused}: {twin.robot.last_error}"
    if result.unusable is not None:
        record.end = f"robot readings unusable ({result.unusable}): {twin.robot.last_error}"
    return record


def approach_to_contact(config: ExperimentConfig, prepared: Prepared) -> Branch:
    """Run the approach and phase 4 of ``config`` up to the cycle in which force control
    starts, and return copies of the twin and the controller state there.

    Raises:
        InvalidInput: the run ended (fault, refusal) before force control started.
    """
    twin = _twin_for(config)
    record = Record()
    snapshot: list[tuple[Twin, ctl.ControllerState, Record]] = []

    def on_step(t: float, step: ctl.Step) -> None:
        for event in step.events:
            record.events.append((t, event))
        _note_safety(record, t, step)
        if step.state.phase is ctl.Phase.CONTACT and not snapshot:
            snapshot.append(copy.deepcopy((twin, step.state, record)))

    begin = ctl.start if config.start is None else ctl.start_at_contact
    result = loop.run(
        twin.robot,
        twin.tracker,
        prepared.setup,
        config.controller,
        duration_s=300.0,
        on_step=on_step,
        stop_when=lambda step: bool(snapshot),
        begin=begin,
    )
    if not snapshot:
        raise InvalidInput(
            f"force control never started: {result.state.cause or result.state.phase.value}"
        )
    branch_twin, state, branch_record = snapshot[0]
    return Branch(branch_twin, state, prepared.setup, branch_record)


def run_from(branch: Branch, config: ExperimentConfig) -> Record:
    """Continue a copy of ``branch`` with ``config``'s controller parameters, stage move and
    duration (its twin, target and start are the branch's)."""
    twin, state, record = copy.deepcopy((branch.twin, branch.state, branch.record))
    tracker = _held_tracker(twin, config)
    # The branch's cycle sent its commands; the next cycle is one period later.
    twin.robot.wait_period(twin.robot.init_period())
    return _finish(twin, config, branch.setup, record, tracker, state=state)


# --------------------------------------------------------------------------- metrics


def _mm(value: float) -> float:
    return round(value * 1e3, 3) + 0.0


def _moving_average(values: FloatArray, window: int) -> FloatArray:
    """Trailing moving average over ``window`` samples (shorter at the start), along axis 0."""
    if window <= 1 or len(values) == 0:
        return values
    cumulative = np.cumsum(values, axis=0)
    out = cumulative.copy()
    out[window:] = cumulative[window:] - cumulative[:-window]
    counts = np.minimum(np.arange(1, len(values) + 1), window)
    shape = (-1,) + (1,) * (values.ndim - 1)
    result: FloatArray = out / counts.reshape(shape)
    return result


def _first_time(t: FloatArray, mask: np.ndarray, after: float = 0.0) -> float | None:
    index = np.flatnonzero(mask & (t >= after))
    return None if len(index) == 0 else round(float(t[index[0]]), 3)


def torque_ratio_series(series: dict[str, FloatArray], period_s: float) -> FloatArray:
    """‖τ_c‖/F_c [m] per cycle after :data:`TORQUE_FILTER_S` moving averages of the tool-frame
    torque vector and of F_c; NaN where the averaged F_c is under 1 N."""
    window = max(1, round(TORQUE_FILTER_S / period_s))
    torque = _moving_average(series["torque_tool"], window)
    force = _moving_average(series["contact_force"], window)
    ratio = np.full(len(force), np.nan)
    ok = force >= CONTACT_FORCE_KEPT_N
    ratio[ok] = np.linalg.norm(torque[ok], axis=1) / force[ok]
    return ratio


def metrics(record: Record, period_s: float = 0.002) -> dict[str, Any]:
    """Issue 3's ``M`` for one run (keys carry units; None where a figure does not exist)."""
    s = record.arrays()
    t, e = s["t_s"], s["e"]
    if len(t) == 0:
        return {
            "end": record.end,
            "duration_s": 0.0,
            "safety_trips": _trips(record),
            "e0_mm": None,
        }
    final = t >= t[-1] - FINAL_WINDOW_S
    ratio = torque_ratio_series(s, period_s)
    late = (t >= 20.0) & np.isfinite(ratio)
    fc = s["contact_force"]
    out: dict[str, Any] = {
        "end": record.end,
        "e0_mm": _mm(float(e[0])),
        "e_final_mm": _mm(float(e[final].mean())),
        "en_final_mm": _mm(float(s["e_n"][final].mean())),
        "ep_final_mm": _mm(float(s["e_p"][final].mean())),
        "en_mean_abs_mm": _mm(float(np.abs(s["e_n"]).mean())),
        "ep_mean_mm": _mm(float(s["e_p"].mean())),
        "t_to_5mm_s": _first_time(t, e < 0.005),
        "t_to_3mm_s": _first_time(t, e < 0.003),
        "e_at_10s_mm": _mm(float(e[np.searchsorted(t, 10.0)])) if t[-1] >= 10.0 else None,
        "t_above_20n_s": round(float(np.count_nonzero(s["force"] > 20.0)) * period_s, 3),
        "fc_final_n": round(float(fc[final].mean()), 3),
        "fc_std_final_n": round(float(fc[final].std()), 3),
        "max_fc_n": round(float(fc.max()), 3),
        "tau_over_fc_mm_after_20s": _mm(float(ratio[late].mean())) if late.any() else None,
        "tau_over_fc_std_mm_after_20s": _mm(float(ratio[late].std())) if late.any() else None,
        "safety_trips": _trips(record),
        "duration_s": round(float(t[-1] + period_s), 3),
    }
    if record.move is not None:
        out.update(_move_metrics(record, s, period_s))
    return out


def _trips(record: Record) -> list[dict[str, Any]]:
    """Each kind of safety violation once, at its first occurrence (time since force control
    started when it had, else run time), with its reaction and message."""
    seen: dict[str, dict[str, Any]] = {}
    t0 = record.t_force_control_s
    for t, reaction, kind, message in record.safety:
        if kind not in seen:
            seen[kind] = {
                "t_s": round(t - t0, 3) if t0 is not None else round(t, 3),
                "kind": kind,
                "reaction": reaction,
                "message": message,
            }
    return list(seen.values())


def _move_metrics(record: Record, s: dict[str, FloatArray], period_s: float) -> dict[str, Any]:
    assert record.move is not None
    t, e = s["t_s"], s["e"]
    begin, end = record.move
    during = (t >= begin) & (t <= end)
    fc = _moving_average(s["contact_force"], max(1, round(FORCE_FILTER_S / period_s)))
    final = t >= t[-1] - FINAL_WINDOW_S
    after = t > end
    t_3mm = _first_time(t, e < 0.003, after=end)
    return {
        "move_start_s": round(begin, 3),
        "move_end_s": round(end, 3),
        "contact_kept_fraction": round(float(np.mean(fc[during] >= CONTACT_FORCE_KEPT_N)), 4)
        if during.any()
        else None,
        "min_fc_during_move_n": round(float(fc[during].min()), 3) if during.any() else None,
        "max_e_during_move_mm": _mm(float(e[during].max())) if during.any() else None,
        "t_to_3mm_after_retarget_s": None if t_3mm is None else round(t_3mm - end, 3),
        "e_after_move_final_mm": _mm(float(e[final].mean())) if after.any() else None,
    }
