"""The optical tracker as the controller sees it: frames of tool poses, timed by frame number.

One :class:`Tracker` Protocol, satisfied by the twin's Polaris emulation (``sim/polaris.py``)
and by the OpenIGTLink and NDI backends (``control/tracker/``). Facts it encodes (SAFETY.md,
NAVIGATION.md):

* frames are timed by the tracker's own **frame number** (NDI Polaris Vega: 60 Hz), not the
  host clock; a frame whose number did not advance is not new data;
* a tool that is not seen comes back with a NaN pose and status :attr:`ToolStatus.MISSING`
  (as scikit-surgerynditracker does), never as the last good pose;
* every tool pose carries its marker fit error (NDI "quality": RMS fit of the sphere
  positions) and a status, so the safety layer can reject it.

Poses are ``T_cam_<tool>`` (4, 4) in metres: the tool's frame in the camera frame.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from control.arrays import FloatArray, Transform, Vec3, all_finite
from control.errors import InvalidInput
from control.frames import invert, orthonormalize, transform_point, validate_transform

NAN_POSE: Transform = np.full((4, 4), np.nan)
"""The pose of a tool that is not seen (shared, read-only)."""
NAN_POSE.setflags(write=False)


class ToolStatus(enum.StrEnum):
    """Why a tool pose is or is not usable."""

    OK = "ok"
    MISSING = "missing"
    """Not seen in this frame (occluded, out of the line of sight); pose is NaN."""
    OUT_OF_VOLUME = "out_of_volume"
    """Seen, but outside the calibrated measurement volume: pose reported, accuracy not."""


@dataclass(frozen=True)
class ToolPose:
    """One tool in one frame.

    Attributes:
        T_cam_tool: (4, 4) tool pose in the camera frame [m]; all NaN when MISSING.
        fit_error_m: RMS marker fit error [m]; NaN when MISSING.
        status: usable or why not.
    """

    T_cam_tool: Transform
    fit_error_m: float
    status: ToolStatus

    @property
    def visible(self) -> bool:
        """Pose present and finite (it may still be out of volume or fit badly)."""
        return self.status is not ToolStatus.MISSING and all_finite(self.T_cam_tool)


MISSING_TOOL = ToolPose(NAN_POSE, math.nan, ToolStatus.MISSING)


@dataclass(frozen=True)
class TrackerFrame:
    """All tools at one tracker frame.

    Attributes:
        frame_number: the tracker's frame counter (increases by one per frame at 60 Hz; a
            backend that cannot read it synthesises it from the tracker timestamp).
        t_tracker_s: the tracker's own timestamp of the frame [s] (measurement time).
        t_received_ns: host monotonic time [ns] (``time.monotonic_ns``) when the frame arrived.
        tools: tool name -> pose; every configured tool is present, MISSING when not seen.
    """

    frame_number: int
    t_tracker_s: float
    t_received_ns: int
    tools: Mapping[str, ToolPose]

    def __deepcopy__(self, memo: dict[int, object]) -> TrackerFrame:
        """A frame is an immutable measurement: a copy of a tracker (a twin forked for an
        experiment) shares its frames instead of copying their read-only mapping."""
        return self

    def tool(self, name: str) -> ToolPose:
        """The pose of tool ``name``.

        Raises:
            InvalidInput: ``name`` is not a configured tool (the message lists them).
        """
        try:
            return self.tools[name]
        except KeyError:
            known = ", ".join(sorted(self.tools)) or "none"
            raise InvalidInput(f"unknown tracker tool {name!r}; configured: {known}") from None


@runtime_checkable
class Tracker(Protocol):
    """A source of tracker frames (module docstring)."""

    def tool_names(self) -> tuple[str, ...]:
        """The configured tools, e.g. ``("coil", "head", "stylus")``."""
        ...

    def latest_frame(self) -> TrackerFrame | None:
        """The newest frame received so far, or ``None`` before the first; never blocks."""
        ...

    def close(self) -> None:
        """Release the connection; safe to call twice."""
        ...


@runtime_checkable
class StylusGuide(Protocol):
    """Simulators only: a simulated assistant's hand that puts the stylus tip on a named point.

    With real hardware the operator holds the stylus on the landmark and the console only
    reads frames; a tracker that also implements this Protocol (the twin's) is asked to place
    the stylus first, so that digitizing works the same way on the twin.
    """

    def guide_stylus(self, point: str) -> None:
        """Hold the stylus tip on ``point`` (a landmark name, or ``"scalp"``: anywhere on the
        upper scalp) until :meth:`release_stylus`.

        Raises:
            InvalidInput: an unknown point name.
        """
        ...

    def release_stylus(self) -> None:
        """Take the stylus away (out of view)."""
        ...


def stylus_tip_in(frame: TrackerFrame, stylus: str, reference: str, tip_stylus: Vec3) -> Vec3:
    """The stylus tip (3,) [m] in the frame of the ``reference`` tool (the headband marker).

    ``p_reference = T_cam_reference⁻¹ · T_cam_stylus · tip_stylus``: digitized landmarks are
    stored in the head-marker frame so they move with the head (NAVIGATION.md).

    Args:
        frame: one tracker frame.
        stylus: name of the stylus tool.
        reference: name of the reference tool (the headband marker).
        tip_stylus: (3,) the tip in the stylus tool frame [m] (from the stylus calibration).

    Raises:
        InvalidInput: a tool is unknown, not visible, or out of the measurement volume (a
            landmark must not be digitized from an unreliable pose).
    """
    for name in (stylus, reference):
        pose = frame.tool(name)
        if pose.status is not ToolStatus.OK or not pose.visible:
            raise InvalidInput(
                f"cannot digitize: tool {name!r} is {pose.status.value} in frame "
                f"{frame.frame_number}; make both the stylus and the headband visible"
            )
    T_reference_stylus = invert(frame.tool(reference).T_cam_tool) @ frame.tool(stylus).T_cam_tool
    return transform_point(T_reference_stylus, tip_stylus)


def validate_tool_pose(pose: ToolPose, name: str) -> ToolPose:
    """Check a backend's tool pose at the boundary: a visible pose must be a rigid transform
    and its fit error finite and non-negative; a MISSING one must be all NaN.

    Raises:
        InvalidInput: the pose contradicts its status (names the tool and what is wrong).
    """
    if pose.status is ToolStatus.MISSING:
        if np.any(np.isfinite(pose.T_cam_tool)):
            raise InvalidInput(f"tool {name!r} is MISSING but has a finite pose")
        return pose
    validate_transform(pose.T_cam_tool, f"tool {name!r} pose")
    if not (math.isfinite(pose.fit_error_m) and pose.fit_error_m >= 0.0):
        raise InvalidInput(
            f"tool {name!r} fit error must be finite and >= 0, got {pose.fit_error_m}"
        )
    return pose


def measured_tool_pose(
    matrix: FloatArray, to_metres: float, fit_error_m: float, tool: str, tolerance: float
) -> ToolPose:
    """A backend's finite (4, 4) tool matrix as a validated, read-only OK :class:`ToolPose`:
    the translation scaled to metres (``to_metres``: 1e-3 for mm), the rotation accepted if
    rigid within ``tolerance`` (``|RᵀR − I|`` and ``|det R − 1|``) and then projected onto the
    nearest rotation (float32 transport and rounded calibration matrices), then
    :func:`validate_tool_pose`. ``matrix`` is modified in place.

    Raises:
        InvalidInput: the matrix is not a rigid transform within ``tolerance``, or the fit
            error is not finite and non-negative (the message names the tool).
    """
    matrix[:3, 3] *= to_metres
    name = f"tool {tool!r} pose"
    T = validate_transform(matrix, name, tol=tolerance)
    T[:3, :3] = orthonormalize(T[:3, :3], name)
    pose = validate_tool_pose(ToolPose(T, fit_error_m, ToolStatus.OK), tool)
    T.setflags(write=False)
    return pose
