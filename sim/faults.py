"""Faults injected into the twin on a schedule of simulated time (issue 4 fault tests).

A :class:`TwinFaults` travels (pickled) with the worker's backend spec and is installed when
the twin is built inside the worker process (server.backends.build), so the worker sees the
faults exactly as it would see them from hardware, through the Robot and Tracker Protocols:

* ``occlusions``: a tool is MISSING in windows ``[start, end)`` (the Polaris emulation's own
  occlusion windows);
* ``frozen``: windows in which the tracker keeps returning the frame it had when the window
  began (a stalled tracker connection: the frame number stops advancing);
* ``stage``: the head stage moves by ``offset`` starting at ``at_s``, over ``duration_s`` (0:
  a jump within one physics step; along the coil axis: an obstacle pushing the head into the
  coil);
* ``protective_stop_at_s``: the UR emulation protective-stops at that time;
* ``marker_shift``: from ``at_s`` on, a tool's reported pose is shifted by ``offset`` in the
  camera frame (a marker slipping on the headband: a head "jump" the tracker sees while the
  head itself did not move);
* ``ft_drift``: from ``at_s`` on, the wrist F/T sensor's force reading drifts by ``force``
  (sensor axes, which are the tool's on the twin) over ``duration_s`` (a bias that grows
  after zeroing; UR's force mode and the controller both read the drifted value).

Times are the twin's simulated seconds since it was built (the worker's robot clock).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from types import MappingProxyType

import mujoco
import numpy as np

from control.arrays import Vec3, as_vec3, float_field
from control.errors import InvalidInput
from control.tracker.protocol import Tracker, TrackerFrame
from sim.polaris import Window
from sim.ramp import ramp_fraction
from sim.twin import Twin, TwinParams


@dataclass(frozen=True)
class StageShift:
    """Move the head stage by ``offset`` (3,) [m], base axes, from ``at_s`` over ``duration_s``
    (linear; 0 = a step)."""

    at_s: float
    offset: tuple[float, float, float]
    duration_s: float = 0.0

    def __post_init__(self) -> None:
        float_field(self, "at_s", low=0.0)
        float_field(self, "duration_s", low=0.0)
        object.__setattr__(self, "offset", tuple(as_vec3(self.offset, "StageShift.offset")))

    def __call__(self, t: float) -> Vec3:
        """The stage offset (3,) [m] at simulated time ``t`` [s]."""
        return ramp_fraction(t, self.at_s, self.duration_s) * np.array(self.offset)


@dataclass(frozen=True)
class MarkerShift:
    """From ``at_s`` [s] on, ``tool``'s pose is reported ``offset`` (3,) [m] away (camera
    frame)."""

    at_s: float
    tool: str
    offset: tuple[float, float, float]

    def __post_init__(self) -> None:
        float_field(self, "at_s", low=0.0)
        object.__setattr__(self, "offset", tuple(as_vec3(self.offset, "MarkerShift.offset")))


@dataclass(frozen=True)
class FTDrift:
    """From ``at_s`` [s] the F/T force reading drifts linearly by ``force`` (3,) [N], sensor
    axes, over ``duration_s`` [s] (0 = a step)."""

    at_s: float
    force: tuple[float, float, float]
    duration_s: float = 0.0

    def __post_init__(self) -> None:
        float_field(self, "at_s", low=0.0)
        float_field(self, "duration_s", low=0.0)
        object.__setattr__(self, "force", tuple(as_vec3(self.force, "FTDrift.force")))


@dataclass(frozen=True)
class TwinFaults:
    """The faults of one run (module docstring)."""

    occlusions: Mapping[str, tuple[Window, ...]] = field(default_factory=dict)
    frozen: tuple[Window, ...] = ()
    stage: StageShift | None = None
    protective_stop_at_s: float | None = None
    marker_shift: MarkerShift | None = None
    ft_drift: FTDrift | None = None

    def __post_init__(self) -> None:
        for start, end in self.frozen:
            if not (math.isfinite(start) and math.isfinite(end) and 0.0 <= start < end):
                raise InvalidInput(f"frozen windows must be 0 <= start < end, got {self.frozen}")
        if self.protective_stop_at_s is not None:
            float_field(self, "protective_stop_at_s", low=0.0)


def with_faults(params: TwinParams, faults: TwinFaults) -> TwinParams:
    """``params`` with the occlusion windows of ``faults`` added to the tracker's tools.

    Raises:
        InvalidInput: an occlusion names a tool the tracker does not have.
    """
    tools = {spec.name: spec for spec in params.polaris.tools}
    unknown = sorted(set(faults.occlusions) - set(tools))
    if unknown:
        raise InvalidInput(f"occlusions name unknown tools {unknown}; tools: {sorted(tools)}")
    updated = tuple(
        replace(spec, occlusions=spec.occlusions + tuple(faults.occlusions.get(spec.name, ())))
        for spec in params.polaris.tools
    )
    return replace(params, polaris=replace(params.polaris, tools=updated))


class FaultyTracker:
    """The twin's tracker with frozen windows and a marker shift (satisfies ``Tracker``)."""

    def __init__(self, twin: Twin, faults: TwinFaults) -> None:
        self._twin, self._faults = twin, faults
        self._held: TrackerFrame | None = None
        self._in_window = False

    def tool_names(self) -> tuple[str, ...]:
        """The twin tracker's tools."""
        return self._twin.tracker.tool_names()

    def latest_frame(self) -> TrackerFrame | None:
        """The twin's latest frame, held inside a frozen window, shifted after a slip."""
        t = float(self._twin.data.time)
        inside = any(start <= t < end for start, end in self._faults.frozen)
        if inside and not self._in_window:
            self._held = self._twin.tracker.latest_frame()
        self._in_window = inside
        frame = self._held if inside else self._twin.tracker.latest_frame()
        shift = self._faults.marker_shift
        if frame is None or shift is None or frame.t_tracker_s < shift.at_s:
            return frame
        pose = frame.tools.get(shift.tool)
        if pose is None or not pose.visible:
            return frame
        moved = pose.T_cam_tool.copy()
        moved[:3, 3] += shift.offset
        tools = dict(frame.tools)
        tools[shift.tool] = replace(pose, T_cam_tool=moved)
        return replace(frame, tools=MappingProxyType(tools))

    def close(self) -> None:
        """Close the twin's tracker."""
        self._twin.tracker.close()


def install(twin: Twin, faults: TwinFaults) -> Tracker:
    """Arm the stage move, the F/T drift and the protective stop on ``twin``; return the
    tracker the worker should use (wrapped when frames freeze)."""
    if faults.stage is not None:
        twin.set_stage_motion(faults.stage)
    drift = faults.ft_drift
    if drift is not None:
        twin.robot.sensor.inject_force_drift(drift.at_s, drift.duration_s, drift.force)
    at = faults.protective_stop_at_s
    if at is not None:
        fired: list[bool] = []

        def stop(t: float, data: mujoco.MjData) -> None:
            if t >= at and not fired:
                fired.append(True)
                twin.robot.trigger_protective_stop()

        twin.robot.add_physics_listener(stop)
    if faults.frozen or faults.marker_shift is not None:
        return FaultyTracker(twin, faults)
    return twin.tracker
