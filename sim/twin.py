"""The digital twin assembled: MuJoCo scene, UR controller, Polaris tracker, head stage, stylus.

:class:`Twin` wires the pieces the way the bench is wired: the robot (``sim.ur.TwinRobot``,
behind the Robot Protocol) owns the physics clock; after every physics step the twin moves
the head stage along its motion profile and hands the tracker emulation
(``sim.polaris.PolarisEmulator``, behind the Tracker Protocol) the true camera-frame poses of
the coil marker, the headband marker and, while digitizing, the stylus. The controller sees
only ``twin.robot`` and ``twin.tracker``.

Geometry (SI units, base = MuJoCo world = UR base): the camera stands ``camera_distance_m``
from the robot base (the paper's 2.3-2.5 m), at an elevation and azimuth, looking at the head
(camera +z along the line of sight, as sim.rig and sim.polaris use); the coil marker and the
headband marker sit at fixed offsets from the flange and from the head frame. Those offsets
and ``T_base_cam`` are the ground truth the calibration and registration must recover.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import mujoco
import numpy as np

from control import frames
from control.arrays import FloatArray, Transform, Vec3
from control.errors import InvalidInput
from control.tracker.protocol import Tracker, TrackerFrame
from sim import model
from sim.model_params import HeadParams, TwinModelParams
from sim.polaris import PolarisEmulator, PolarisParams
from sim.ur import TwinRobot
from sim.ur_params import URControllerParams

StageProfile = Callable[[float], Vec3]
"""Head-stage offset (3,) [m], base axes, as a function of simulated time [s]."""

_SEED_OVER_HEAD = np.array([math.pi, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0])
"""IK seed for start poses over the head (the arm turned toward base +x)."""


def _default_flange_marker() -> Transform:
    """The coil marker: 6 cm to the side of the flange, tilted toward the camera side."""
    rotation = frames.axis_angle_to_matrix(np.array([1.0, 0.3, 0.0]), math.radians(35.0))
    return frames.make_transform(rotation, np.array([0.0, 0.06, 0.04]))


def _default_head_marker() -> Transform:
    """The headband marker on the left-posterior side of the head (as in sim.rig)."""
    return frames.make_transform(
        frames.axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), math.radians(-120.0)),
        np.array([-0.06, 0.07, 0.07]),
    )


def _left_side_to_robot() -> TwinModelParams:
    """The scene with the subject's left side toward the robot (head yawed +90°: head +y,
    left, points to base −x), so that the left DLPFC (10-20 F3) is within the arm's reach from
    above, as in the paper's setup (Fig. 10). Facing away from the robot, F3 lies beyond reach
    and the elbow stretches into its singularity."""
    return TwinModelParams(head=HeadParams(rotvec_base=(0.0, 0.0, math.pi / 2)))


@dataclass(frozen=True)
class TwinParams:
    """Everything the twin is built from.

    Attributes:
        scene: the MuJoCo scene's parameters (arm, coil, head, stage, physics); by default
            the head's left side faces the robot (``_left_side_to_robot``).
        ur: the UR controller emulation's constants.
        polaris: the tracker emulation's parameters (tools ``coil``, ``head``, ``stylus``).
        camera_distance_m: robot base to camera [m] (paper §VI-A: 2.3-2.5 m).
        camera_azimuth_rad, camera_elevation_rad: direction from the base to the camera.
        T_flange_marker: (4, 4) coil marker in the flange frame (the hand-eye unknown).
        T_head_marker: (4, 4) headband marker in the head frame.
        start_tool_pose: (4, 4) TCP pose the arm starts at (set by inverse kinematics), or
            None for the ``home`` keyframe. Default: 0.3 m above the head, coil axis down.
        seed: seed of every random draw (F/T errors, tracker noise, stylus placement).
        paced: pace the simulation to the wall clock (otherwise as fast as possible).
    """

    scene: TwinModelParams = field(default_factory=_left_side_to_robot)
    ur: URControllerParams = field(default_factory=URControllerParams)
    polaris: PolarisParams = field(default_factory=PolarisParams)
    camera_distance_m: float = 2.4
    camera_azimuth_rad: float = 0.0
    camera_elevation_rad: float = 0.45
    T_flange_marker: Transform = field(default_factory=_default_flange_marker)
    T_head_marker: Transform = field(default_factory=_default_head_marker)
    start_tool_pose: Transform | None = field(
        default_factory=lambda: frames.make_transform(
            np.diag([1.0, -1.0, -1.0]), np.array([0.40, 0.05, 0.60])
        )
    )
    seed: int = 0
    paced: bool = False

    def __post_init__(self) -> None:
        if not 0.5 <= self.camera_distance_m <= 5.0:
            raise InvalidInput(
                f"camera_distance_m must be in [0.5, 5] m, got {self.camera_distance_m}"
            )
        for name in ("T_flange_marker", "T_head_marker"):
            object.__setattr__(self, name, frames.validate_transform(getattr(self, name), name))
        if self.start_tool_pose is not None:
            object.__setattr__(
                self,
                "start_tool_pose",
                frames.validate_transform(self.start_tool_pose, "start_tool_pose"),
            )


class Twin:
    """The assembled twin (module docstring). ``twin.robot`` and ``twin.tracker`` are the
    hardware stand-ins; the other members are ground truth for tests and experiments."""

    def __init__(self, params: TwinParams | None = None) -> None:
        self.params = params = TwinParams() if params is None else params
        self.model = model.load_model(params.scene)
        self.data = mujoco.MjData(self.model)
        self.handles = handles = model.TwinHandles.of(self.model)
        key = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_KEY, model.HOME_KEY)
        mujoco.mj_resetDataKeyframe(self.model, self.data, key)
        if params.start_tool_pose is not None:
            T_flange = params.start_tool_pose @ frames.invert(params.scene.coil.T_flange_tool)
            q = model.inverse_kinematics(T_flange, _SEED_OVER_HEAD, params.scene.ur5e)
            self.data.qpos[handles.arm_qpos] = q
            self.data.ctrl[handles.arm_ctrl] = q
        mujoco.mj_forward(self.model, self.data)
        rng = np.random.default_rng(params.seed)
        self.robot = TwinRobot(
            self.model, self.data, params.ur, seed=rng, paced=params.paced, handles=handles
        )
        self.tracker = PolarisEmulator(rng, params.polaris)
        self.T_base_cam = self._camera_pose()
        self.T_cam_base = frames.invert(self.T_base_cam)
        self._stage_rest = self.data.ctrl[handles.stage_ctrl].copy()
        self._stage_profile: StageProfile | None = None
        self._T_cam_stylus: Transform | None = None
        # Its own stream: drawing from ``rng`` would shift every later tracker and F/T draw.
        self._stylus_rng = np.random.default_rng([params.seed, 0x57])
        self.robot.add_physics_listener(self._on_physics_step)
        self._on_physics_step(float(self.data.time), self.data)

    # ------------------------------------------------------------------ ground truth

    def _camera_pose(self) -> Transform:
        p = self.params
        direction = np.array(
            [
                math.cos(p.camera_elevation_rad) * math.cos(p.camera_azimuth_rad),
                math.cos(p.camera_elevation_rad) * math.sin(p.camera_azimuth_rad),
                math.sin(p.camera_elevation_rad),
            ]
        )
        x_cam = p.camera_distance_m * direction
        look = self.T_base_head()[:3, 3] - x_cam
        return frames.make_transform(
            frames.rotation_with_z_axis(look, np.array([0.0, 0.0, 1.0])), x_cam
        )

    def T_base_head(self) -> Transform:  # noqa: N802 (frame names read like the math)
        """True head (ear-line) frame in the base, from the simulation (4, 4)."""
        body = self.handles.head_body
        return frames.make_transform(
            self.data.xmat[body].reshape(3, 3).copy(), self.data.xpos[body].copy()
        )

    def T_base_flange(self) -> Transform:  # noqa: N802
        """True flange pose in the base (4, 4)."""
        site = self.handles.flange_site
        return frames.make_transform(
            self.data.site_xmat[site].reshape(3, 3).copy(), self.data.site_xpos[site].copy()
        )

    def landmarks_in_head_marker(self) -> dict[str, FloatArray]:
        """True NAS, LPA, RPA, forehead, inion, vertex (3,) [m] in the headband-marker frame."""
        T_marker_head = frames.invert(self.params.T_head_marker)
        geometry = self.params.scene.head.geometry
        return {
            name: frames.transform_point(T_marker_head, point)
            for name, point in geometry.landmarks_head().items()
        }

    # ------------------------------------------------------------------ the bench

    def set_stage_motion(self, profile: StageProfile | None) -> None:
        """Move the head stage along ``profile(t)`` (offset from its rest position), or stop."""
        self._stage_profile = profile

    def digitize(self, point_head_marker: Vec3, max_periods: int = 100) -> TrackerFrame:
        """Touch a point (3,) given in the headband-marker frame with the stylus and return the
        first tracker frame measured while it is held there (the stylus placement has the
        tracker's FLE). The robot is not commanded meanwhile.

        Raises:
            InvalidInput: no frame with the stylus arrived within ``max_periods``.
        """
        T_cam_marker = self.T_cam_base @ self.T_base_head() @ self.params.T_head_marker
        placement = self.tracker.place_stylus(
            frames.transform_point(T_cam_marker, point_head_marker)
        )
        self._T_cam_stylus = placement.T_cam_stylus
        start = self.tracker.latest_frame()
        first = -1 if start is None else start.frame_number
        try:
            for _ in range(max_periods):
                self.run_periods(1)
                frame = self.tracker.latest_frame()
                if frame is not None and frame.frame_number > first + 1:
                    # Measured after the stylus was placed (one frame may predate it).
                    return frame
        finally:
            self._T_cam_stylus = None
        raise InvalidInput(f"no tracker frame with the stylus within {max_periods} periods")

    def hold_stylus(self, point: str) -> None:
        """Put the stylus tip on the true landmark ``point`` (``"scalp"``: a random point of the
        upper scalp) within the FLE, and hold it there (camera frame) until
        :meth:`release_stylus`; the tracker measures it from its next frame on.

        Raises:
            InvalidInput: an unknown point (the message lists the names).
        """
        geometry = self.params.scene.head.geometry
        truth = geometry.landmarks_head()
        if point == "scalp":
            point_head = geometry.scalp_points_head(self._stylus_rng, 1)[0]
        elif point in truth:
            point_head = truth[point]
        else:
            names = ", ".join([*truth, "scalp"])
            raise InvalidInput(f"unknown point {point!r} to digitize; allowed: {names}")
        T_cam_head = self.T_cam_base @ self.T_base_head()
        placement = self.tracker.place_stylus(frames.transform_point(T_cam_head, point_head))
        self._T_cam_stylus = placement.T_cam_stylus

    def release_stylus(self) -> None:
        """Take the stylus out of view."""
        self._T_cam_stylus = None

    def stage_offset(self) -> Vec3:
        """The head stage's commanded offset (3,) [m] from its rest position, base axes."""
        offset: Vec3 = self.data.ctrl[self.handles.stage_ctrl] - self._stage_rest
        return offset

    def run_periods(self, count: int) -> None:
        """Let ``count`` control periods pass with no new command (the robot keeps its mode)."""
        for _ in range(count):
            t = self.robot.init_period()
            self.robot.wait_period(t)

    def _on_physics_step(self, t: float, data: mujoco.MjData) -> None:
        if self._stage_profile is not None:
            data.ctrl[self.handles.stage_ctrl] = self._stage_rest + self._stage_profile(t)
        # The true poses are only read when a frame is measured (60 Hz, not at every 1 ms step).
        truth: dict[str, Transform] = {}
        if t >= self.tracker.next_measurement_s:
            truth["coil"] = self.T_cam_base @ self.T_base_flange() @ self.params.T_flange_marker
            truth["head"] = self.T_cam_base @ self.T_base_head() @ self.params.T_head_marker
            if self._T_cam_stylus is not None:
                truth["stylus"] = self._T_cam_stylus
        self.tracker.advance(t, truth)


class GuidedTracker:
    """The twin's tracker with the simulated assistant's hand (control.tracker.protocol
    StylusGuide): ``tracker`` (the Polaris emulation, or it with faults) plus ``twin`` to place
    the stylus."""

    def __init__(self, tracker: Tracker, twin: Twin) -> None:
        self._tracker, self._twin = tracker, twin

    def tool_names(self) -> tuple[str, ...]:
        """The tracker's tools."""
        return self._tracker.tool_names()

    def latest_frame(self) -> TrackerFrame | None:
        """The tracker's newest frame."""
        return self._tracker.latest_frame()

    def close(self) -> None:
        """Close the tracker."""
        self._tracker.close()

    def guide_stylus(self, point: str) -> None:
        """Hold the stylus on ``point`` (Twin.hold_stylus)."""
        self._twin.hold_stylus(point)

    def release_stylus(self) -> None:
        """Take the stylus away."""
        self._twin.release_stylus()
