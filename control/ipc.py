"""The messages between the server and the controller worker (both directions), picklable.

Commands go in through a bounded queue, each in an :class:`Envelope` with an id; the worker
answers every one with a ``REPLY`` :class:`WorkerEvent` naming that id (accepted, or the
reason it was refused), so the server can turn a refused command into a clear HTTP error.
A command is one of:

* a session event of :mod:`control.session` the operator may send (:data:`OPERATOR_EVENTS`:
  Cancel, Confirm, Hold, Resume, Retract, Finish, Stop, Reset);
* :class:`Prepare`: the stored calibration, registration and target as the controller's
  :class:`~control.controller.Setup` (the worker applies Calibrated / Registered /
  TargetSet for the ids that changed);
* :class:`RequestPlan`: plan from the robot's present pose and show it as a preview;
* :class:`Digitize`: read the stylus tip on a landmark (answered by a DIGITIZED event);
* :class:`Calibrate`: a robot-driven multi-pose calibration run (CALIBRATION events);
* :class:`Shutdown`: make the robot safe and end the process.

Events come out through a queue as :class:`WorkerEvent`: the ready handshake, session state
changes (with what is done, what is missing and which commands are allowed), plans, safety
trips with values and thresholds, robot faults, replies, errors and the exit.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from control import session
from control.arrays import FloatArray, Transform, as_vec3, float_field, int_field
from control.calibration_run import CalibrationRunParams
from control.controller import ControllerParams, Setup
from control.errors import InvalidInput

OPERATOR_EVENTS: tuple[type[session.Event], ...] = (
    session.Cancel,
    session.Confirm,
    session.Hold,
    session.Resume,
    session.Retract,
    session.Finish,
    session.Stop,
    session.Reset,
)
"""The session events the server may send as commands (the others are the worker's own)."""


@dataclass(frozen=True)
class Prepare:
    """The setup a plan needs, as stored by the server.

    Attributes:
        setup: calibration (``T_base_cam``), target and keep-out sphere in the head-marker
            frame.
        params: the controller's parameters for this treatment.
        calibration_id, registration_id, target_id: the stored records' ids.
    """

    setup: Setup
    params: ControllerParams
    calibration_id: int
    registration_id: int
    target_id: int

    def __post_init__(self) -> None:
        for name in ("calibration_id", "registration_id", "target_id"):
            int_field(self, name, low=0)
        if not isinstance(self.setup, Setup):
            raise InvalidInput(f"Prepare.setup must be a Setup, got {type(self.setup).__name__}")
        if not isinstance(self.params, ControllerParams):
            raise InvalidInput(
                f"Prepare.params must be ControllerParams, got {type(self.params).__name__}"
            )


@dataclass(frozen=True)
class RequestPlan:
    """Plan from the robot's present pose and show the preview (PlanReady).

    Attributes:
        plan_id: the id the preview will carry (Confirm must name it).
        start_in_contact: the coil already rests on the head: begin at phase 4.
    """

    plan_id: int
    start_in_contact: bool = False

    def __post_init__(self) -> None:
        int_field(self, "plan_id", low=0)
        if not isinstance(self.start_in_contact, bool):
            raise InvalidInput(
                f"RequestPlan.start_in_contact must be a bool, got {self.start_in_contact!r}"
            )


DIGITIZE_POINTS = ("nasion", "lpa", "rpa", "forehead", "inion", "vertex", "scalp")
"""What :class:`Digitize` may name: the landmarks of control.landmarks, or a scalp point."""


@dataclass(frozen=True)
class Digitize:
    """Read the stylus tip on a landmark in the head-marker frame (no robot motion).

    The worker combines ``frames`` consecutive new tracker frames in which the stylus and the
    headband are both seen (the per-axis median; the spread is the largest distance of a frame's
    tip from it) and answers with a DIGITIZED event naming ``request_id``. On the twin the
    simulated assistant first puts the stylus on the point (control.tracker.protocol
    StylusGuide).

    Attributes:
        request_id: named by the DIGITIZED event.
        point: one of :data:`DIGITIZE_POINTS`.
        tip_stylus: (3,) the stylus tip in the stylus tool frame [m] (its calibration).
        stylus_tool, head_tool: the tracker's tool names.
        frames: frames combined, 1-120.
        timeout_s: give up after this long [s] (0, 30].
        max_spread_m: a larger spread means the stylus moved: refused [m] (0, 0.01].
    """

    request_id: int
    point: str
    tip_stylus: tuple[float, float, float]
    stylus_tool: str = "stylus"
    head_tool: str = "head"
    frames: int = 10
    timeout_s: float = 5.0
    max_spread_m: float = 0.002

    def __post_init__(self) -> None:
        if self.point not in DIGITIZE_POINTS:
            raise InvalidInput(
                f"Digitize.point must be one of {', '.join(DIGITIZE_POINTS)}, got {self.point!r}"
            )
        tip = as_vec3(self.tip_stylus, "Digitize.tip_stylus")
        object.__setattr__(self, "tip_stylus", (float(tip[0]), float(tip[1]), float(tip[2])))
        int_field(self, "request_id", low=0)
        int_field(self, "frames", low=1, high=120)
        float_field(self, "timeout_s", low=0.0, high=30.0, low_open=True)
        float_field(self, "max_spread_m", low=0.0, high=0.01, low_open=True)


@dataclass(frozen=True)
class Calibrate:
    """Run a robot-driven multi-pose calibration (control.calibration_run) through ``poses``.

    Only in a setup state (no treatment motion); the session's Stop cancels it. Progress comes
    as CALIBRATION events naming ``run_id``; the last one (stage done, failed or cancelled)
    carries the samples when done. The server makes the poses (control.calibration_run
    ``calibration_poses_ahead``) and solves the calibration from the samples, both outside the
    500 Hz loop.

    Attributes:
        run_id: named by the CALIBRATION events.
        poses: (n, 4, 4) TCP poses ``T_base_tool`` [m] to visit.
        T_tool_flange: (4, 4) the flange in the tool frame (the coil's CAD).
        params: the run's settings.
    """

    run_id: int
    poses: FloatArray
    T_tool_flange: Transform
    params: CalibrationRunParams = field(default_factory=CalibrationRunParams)

    def __post_init__(self) -> None:
        int_field(self, "run_id", low=0)
        if not isinstance(self.params, CalibrationRunParams):
            raise InvalidInput(
                f"Calibrate.params must be CalibrationRunParams, got {type(self.params).__name__}"
            )


@dataclass(frozen=True)
class Shutdown:
    """Make the robot safe and end the worker."""

    reason: str = "shutdown requested"


Command = Prepare | RequestPlan | Digitize | Calibrate | Shutdown | session.Event


@dataclass(frozen=True)
class Envelope:
    """A command with the id its REPLY will name."""

    command_id: int
    command: Command

    def __post_init__(self) -> None:
        int_field(self, "command_id", low=0)


class EventKind(enum.StrEnum):
    """What a :class:`WorkerEvent` reports."""

    READY = "ready"
    """The backends are up and the loop is about to start (the handshake)."""
    REPLY = "reply"
    """The answer to one command: ``data`` has ``command_id``, ``ok`` and ``error``."""
    SESSION = "session"
    """The session changed state: ``data`` is :func:`session_summary`."""
    PLAN = "plan"
    """A preview: ``data`` has plan_id, duration_s, clearance_m and the path."""
    CONTROLLER = "controller"
    """A controller event (contact, zeroing, force control started, ...)."""
    SAFETY = "safety"
    """A safety violation began: kind, reaction, value, threshold, message."""
    ROBOT = "robot"
    """The robot's own state changed (protective stop, e-stop, program stopped, link lost)."""
    SERVER_LOST = "server_lost"
    """The server's heartbeat is older than its timeout: the robot was stopped."""
    ERROR = "error"
    """Something failed in the worker (the message says what); the robot was made safe."""
    CALIBRATION = "calibration"
    """A calibration run's progress: ``data`` has run_id, stage, pose_index, pose_count,
    samples_taken, skipped, spread_mm, spread_deg; the final one (stage done, failed,
    cancelled) also cause and, when done, samples ``[{"T_base_flange", "T_cam_marker",
    "spread_mm", "spread_deg", "pose_index"}, ...]``."""
    DIGITIZED = "digitized"
    """The answer to a Digitize: ``data`` has request_id, point, ok, position_marker (3,)
    [m], spread_m, frames, error."""
    EXIT = "exit"
    """The loop ended and the robot was made safe; the last event of a worker."""


@dataclass(frozen=True)
class WorkerEvent:
    """One event from the worker.

    Attributes:
        kind: what it reports.
        t_s: the robot's period clock [s] when it happened (the twin's simulated clock).
        cycle: the worker's cycle count then.
        message: one human-readable line.
        data: JSON-ready details (numbers in SI units).
    """

    kind: EventKind
    t_s: float
    cycle: int
    message: str
    data: Mapping[str, Any] = field(default_factory=dict)


def session_summary(s: session.Session) -> dict[str, Any]:
    """A session's state, ids, missing results and allowed commands, JSON-ready."""
    return {
        "state": s.state.value,
        "since_s": s.since_s,
        "calibration_id": s.calibration_id,
        "registration_id": s.registration_id,
        "target_id": s.target_id,
        "plan_id": s.plan_id,
        "starts_in_contact": s.starts_in_contact,
        "confirmed_by": s.confirmed_by,
        "held_from": None if s.held_from is None else s.held_from.value,
        "held_because": s.held_because,
        "cause": s.cause,
        "missing": sorted(p.value for p in s.missing),
        "allowed": sorted(kind.__name__ for kind in session.allowed(s) if kind in OPERATOR_EVENTS),
    }
