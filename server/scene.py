"""The view-only 3D scene (viser): robot base, coil, head, target, keep-out sphere, the plan,
the force arrows and the error vector, moved from the worker's telemetry.

Safety of the view itself: viser is bound to 127.0.0.1 only (the browser reaches it through
the server's origin, which authenticates first), and its share-URL feature is removed, not
just hidden: any viser client may ask the server for a public tunnel (``ShareUrlRequest``),
so the handler is unregistered and ``request_share_url`` refuses. The scene has no controls.

Frames: everything is drawn in the robot base frame [m]. The head group hangs from the
headband marker (``T_base_cam · T_cam_marker`` from the telemetry), so the head, landmarks,
target and sphere move with the tracked head. Forces are drawn at ``FORCE_SCALE_M_PER_N``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import viser
from viser import _messages

from control.arrays import FloatArray, Points, Transform, Vec3
from control.errors import CoilPilotError
from control.frames import quat_from_matrix, quat_to_matrix, rotvec_to_matrix

FORCE_SCALE_M_PER_N = 0.004
"""Arrow length per newton: 10 N is drawn 4 cm long."""


class ShareRefused(CoilPilotError):
    """The 3D view never opens a public share tunnel."""


@dataclass(frozen=True)
class SceneGeometry:
    """What the scene draws besides the telemetry, in the headband-marker frame [m].

    Attributes:
        T_base_cam: (4, 4) the calibration.
        head_centre, head_semi_axes: the fitted head ellipsoid's centre (3,) and semi-axes (3,)
            (axes of the head-marker frame rotated by ``head_rotation``).
        head_rotation: (3, 3) the ellipsoid's axes in the head-marker frame.
        sphere_centre, sphere_radius: the keep-out sphere.
        landmarks: (N, 3) digitized landmarks.
    """

    T_base_cam: Transform
    head_centre: Vec3
    head_semi_axes: Vec3
    head_rotation: FloatArray
    sphere_centre: Vec3
    sphere_radius: float
    landmarks: Points


def _wxyz(R: FloatArray) -> tuple[float, float, float, float]:
    w, x, y, z = quat_from_matrix(R).tolist()
    return (w, x, y, z)


class Scene3D:
    """The console's viser server and its scene (module docstring)."""

    def __init__(self, port: int) -> None:
        self.server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
        self._refuse_sharing()
        self.server.gui.configure_theme(show_share_button=False)
        # The control panel covers half of the console's small view and shows viser's
        # websocket URL, the view key in it: minimized (the operator can still open it).
        self.server.gui.main_panel.minimize()
        scene = self.server.scene
        scene.set_up_direction("+z")
        scene.add_grid("/floor", width=1.5, height=1.5, cell_size=0.1)
        scene.add_frame("/base", axes_length=0.15, axes_radius=0.006)
        self._tcp = scene.add_frame("/tcp", axes_length=0.06, axes_radius=0.003)
        scene.add_box(
            "/tcp/coil", color=(60, 60, 70), dimensions=(0.148, 0.088, 0.02), position=(0, 0, -0.01)
        )
        self._marker = scene.add_frame("/head_marker", axes_length=0.04, axes_radius=0.002)
        self._target = scene.add_frame("/target", axes_length=0.05, axes_radius=0.003)
        self._target.visible = False
        self._arrows: dict[str, viser.ArrowsHandle] = {}
        self._error: viser.LineSegmentsHandle | None = None
        self._plan: viser.LineSegmentsHandle | None = None
        self._T_base_cam: Transform | None = None
        self._digitized: viser.PointCloudHandle | None = None

    def _refuse_sharing(self) -> None:
        websock = self.server._websock_server
        for message in (_messages.ShareUrlRequest, _messages.ShareUrlDisconnect):
            if message in websock._incoming_handlers:
                websock.unregister_handler(message)

        def refuse(verbose: bool = True) -> str | None:
            raise ShareRefused("the 3D view is never shared through a public URL")

        self.server.request_share_url = refuse  # type: ignore[method-assign]

    @property
    def port(self) -> int:
        """The port viser really listens on (it moves on if the asked one is taken)."""
        return self.server.get_port()

    def set_geometry(self, geometry: SceneGeometry) -> None:
        """Draw the head, landmarks and keep-out sphere under the headband marker."""
        self._geometry = geometry
        self._T_base_cam = geometry.T_base_cam
        scene = self.server.scene
        scene.add_icosphere(
            "/head_marker/head",
            radius=1.0,
            color=(230, 200, 180),
            subdivisions=3,
            scale=tuple(float(v) for v in geometry.head_semi_axes),  # type: ignore[arg-type]
            wxyz=_wxyz(geometry.head_rotation),
            position=tuple(float(v) for v in geometry.head_centre),  # type: ignore[arg-type]
        )
        scene.add_icosphere(
            "/head_marker/keep_out",
            radius=geometry.sphere_radius,
            color=(255, 80, 80),
            subdivisions=2,
            position=tuple(float(v) for v in geometry.sphere_centre),  # type: ignore[arg-type]
        )
        scene.add_point_cloud(
            "/head_marker/landmarks",
            points=np.asarray(geometry.landmarks, dtype=np.float32),
            colors=(20, 120, 255),
            point_size=0.006,
        )

    def set_calibration(self, T_base_cam: Transform) -> None:
        """Place the headband marker (and what hangs from it) with this calibration before a
        session's geometry is known (digitizing)."""
        self._T_base_cam = np.array(T_base_cam, dtype=float)

    def show_digitized(self, points_marker: Points) -> None:
        """Draw the points digitized so far (N, 3) [m], headband-marker frame (N = 0 clears)."""
        if self._digitized is not None:
            self._digitized.remove()
            self._digitized = None
        points = np.asarray(points_marker, dtype=np.float32).reshape(-1, 3)
        if len(points):
            self._digitized = self.server.scene.add_point_cloud(
                "/head_marker/digitized", points=points, colors=(0, 200, 120), point_size=0.008
            )

    def show_plan(self, path_base: Points | None) -> None:
        """Draw the planned path (N, 3) [m] in the base, or remove it (None)."""
        if self._plan is not None:
            self._plan.remove()
            self._plan = None
        if path_base is None or len(path_base) < 2:
            return
        points = np.asarray(path_base, dtype=np.float32)
        segments = np.stack((points[:-1], points[1:]), axis=1)
        self._plan = self.server.scene.add_line_segments(
            "/plan", points=segments, colors=(255, 170, 0), thickness=0.002
        )

    def update(self, row: np.void) -> None:
        """Move the scene to one telemetry row (control.telemetry)."""
        with self.server.atomic():
            tcp = row["tcp_pose"]
            if np.all(np.isfinite(tcp)):
                R = rotvec_to_matrix(tcp[3:])
                self._tcp.position, self._tcp.wxyz = tuple(tcp[:3].tolist()), _wxyz(R)
                self._force("measured", tcp[:3], row["wrench_meas"][:3], (220, 40, 40))
                cmd = row["wrench_cmd"]
                self._force("commanded", tcp[:3], R @ cmd[:3], (40, 180, 60))
            head = row["head_marker"]
            T_base_cam = self._T_base_cam
            if T_base_cam is not None and np.all(np.isfinite(head)):
                T_cam = np.eye(4)
                T_cam[:3, :3], T_cam[:3, 3] = quat_to_matrix(head[3:]), head[:3]
                T = T_base_cam @ T_cam
                self._marker.position, self._marker.wxyz = (
                    tuple(T[:3, 3].tolist()),
                    _wxyz(T[:3, :3]),
                )
            target = row["target_pose"]
            self._target.visible = bool(np.all(np.isfinite(target)))
            if self._target.visible:
                self._target.position = tuple(target[:3].tolist())
                self._target.wxyz = _wxyz(rotvec_to_matrix(target[3:]))
                self._error_vector(tcp[:3], target[:3])

    def _force(self, name: str, at: Vec3, force: Vec3, color: tuple[int, int, int]) -> None:
        """Show the arrow ``name`` (updated in place: re-adding nodes at 30 Hz makes the
        browser rebuild them), hidden when the force is unknown or under 0.5 N."""
        handle = self._arrows.get(name)
        shown = bool(np.all(np.isfinite(force)) and np.all(np.isfinite(at)))
        shown = shown and math.sqrt(float(force @ force)) >= 0.5
        if not shown:
            if handle is not None:
                handle.visible = False
            return
        points = np.array([[at, at + FORCE_SCALE_M_PER_N * force]], dtype=np.float32)
        if handle is None:
            self._arrows[name] = self.server.scene.add_arrows(
                f"/force_{name}", points=points, colors=color, shaft_radius=0.002,
                head_radius=0.005, head_length=0.01,
            )  # fmt: skip
        else:
            handle.points = points
            handle.visible = True

    def _error_vector(self, tcp: Vec3, target: Vec3) -> None:
        handle = self._error
        if not np.all(np.isfinite(tcp)):
            if handle is not None:
                handle.visible = False
            return
        points = np.array([[tcp, target]], dtype=np.float32)
        if handle is None:
            self._error = self.server.scene.add_line_segments(
                "/error", points=points, colors=(255, 255, 0), thickness=0.0015
            )
        else:
            handle.points = points
            handle.visible = True

    def close(self) -> None:
        """Stop the viser server."""
        self.server.stop()
