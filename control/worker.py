"""The controller worker: the process that owns the robot and runs the 500 Hz loop.

Started by :class:`control.link.WorkerLink` with the ``spawn`` start method (its own
interpreter and GIL). :func:`worker_main` builds the robot and tracker from a picklable
factory, sends READY, and runs :class:`Worker` until a Shutdown, a lost server or an error;
whatever ends it, the robot is made safe in ``finally:`` (force mode left, arm decelerated)
and the backends are closed. A worker that ends because its server is gone then writes its
ring's rows to a tail file for the next start (:mod:`control.tail`).

One cycle (:meth:`Worker.cycle`), on the robot's period clock (``init_period``/``wait_period``:
monotonic on the UR, simulated on the twin, which paces it to the wall clock):

1. read the robot and the latest tracker frame (:func:`control.loop.read`); a reading that is
   not finite (a lost link) stops the session;
2. take up to ``commands_per_cycle`` commands from the queue (:mod:`control.ipc`), apply them
   to the session (:mod:`control.session`) and the controller, and reply to each;
3. check the server's heartbeat (older than ``server_timeout_s``: stop, SERVER_LOST) and the
   robot's own status (protective or emergency stop, program not running: stop);
4. the session's timeouts (:func:`control.session.tick`);
5. while the session moves the robot, one controller step (:func:`control.controller.step`:
   the target from this cycle's headband frame, the force/torque law, every safety check of
   control.supervisor) and its commands sent (:func:`control.execute.send_all`, every result
   checked); when nothing moves, only the RTDE watchdog is kicked;
6. one telemetry row (:mod:`control.telemetry`) and the events of the cycle.

Time figures of a row (``cycle_s``, ``compute_s``, ``late_s``) are on the wall clock
(``time.perf_counter``), whatever the robot's clock is: they say whether the loop keeps 500 Hz.
"""

from __future__ import annotations

import gc
import logging
import math
import os
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from control import calibration_run as calrun
from control import controller as ctl
from control import session, tail
from control.arrays import FloatArray, float_field
from control.commands import ForceMode
from control.errors import CoilPilotError, InvalidInput
from control.execute import send_all
from control.frames import matrix_to_ur_pose, quat_from_matrix, transform_point
from control.ipc import (
    OPERATOR_EVENTS,
    Calibrate,
    Digitize,
    Envelope,
    EventKind,
    Prepare,
    RequestPlan,
    Shutdown,
    WorkerEvent,
    session_summary,
)
from control.loop import make_safe
from control.realtime import kernel_preemption
from control.robot.protocol import CONTROL_PERIOD_S, Robot
from control.robot.ur import URRobot
from control.safety import Reaction
from control.telemetry import Flag, TelemetryRing
from control.tracker.protocol import (
    StylusGuide,
    ToolStatus,
    Tracker,
    TrackerFrame,
    stylus_tip_in,
)

_log = logging.getLogger(__name__)

Backends = tuple[Robot, Tracker]
BackendFactory = Callable[[], Backends]
"""Builds the robot and tracker inside the worker process; must be picklable (a module-level
function or a ``functools.partial`` of one) because the worker is spawned."""

PHASE_CODES: tuple[ctl.Phase | None, ...] = (None, *ctl.Phase)
"""Telemetry ``phase`` code -> controller phase (0: no controller running)."""
SESSION_STATE_CODES: tuple[session.SessionState, ...] = tuple(session.SessionState)
"""Telemetry ``session_state`` code -> session state."""
# Flag bits as plain ints: IntFlag arithmetic costs ~1 µs per operation in the 500 Hz path.
_FRESH, _COIL_VISIBLE, _HEAD_VISIBLE = (
    Flag.TRACKING_FRESH.value,
    Flag.COIL_VISIBLE.value,
    Flag.HEAD_VISIBLE.value,
)
_FORCE_MODE, _BLOCKING, _SAFETY_TRIP = (
    Flag.FORCE_MODE.value,
    Flag.BLOCKING.value,
    Flag.SAFETY_TRIP.value,
)
_HOLD, _IN_CONTACT = Flag.HOLD.value, Flag.IN_CONTACT.value
_COMPENSATION_ON, _ROBOT_CAN_MOVE = Flag.COMPENSATION_ON.value, Flag.ROBOT_CAN_MOVE.value
_SERVER_ALIVE, _CALIBRATING = Flag.SERVER_ALIVE.value, Flag.CALIBRATING.value
_NO_MARKER = (np.full(7, math.nan), False)
_NAN6 = np.full(6, math.nan)

ORPHAN_AFTER_S = 10.0
"""[s] a server heartbeat this old means the server process is gone: the worker, having
stopped the robot when the heartbeat first went stale, ends itself."""
_PHASE_CODE = {phase: code for code, phase in enumerate(PHASE_CODES)}
_STATE_CODE = {state: code for code, state in enumerate(SESSION_STATE_CODES)}


class _Beat(Protocol):
    """A shared double (``multiprocessing.Value('d')``): a heartbeat's last time [s]."""

    value: float


class _Queue(Protocol):
    def get_nowait(self) -> Any: ...
    def put_nowait(self, item: Any) -> None: ...


@dataclass(frozen=True)
class WorkerConfig:
    """The worker's loop settings.

    Attributes:
        period_s: the control period [s] (the UR's 2 ms); must be the robot's.
        server_timeout_s: [s] the server's heartbeat may be this old before the worker stops
            the robot and reports SERVER_LOST (SAFETY.md: 1 s).
        commands_per_cycle: commands taken from the queue per cycle at most (the rest wait a
            cycle; the queue is bounded by the link).
        session: the session's time limits.
        head_tool, coil_tool: the tracker's tool names of the headband and coil markers.
        realtime_priority: SCHED_FIFO priority (1-99) the worker asks the OS for, or None.
            Needs CAP_SYS_NICE (or root); refused, the worker runs at normal priority and
            logs a warning. 10: above every normal process, below the kernel's own
            real-time threads.
    """

    period_s: float = CONTROL_PERIOD_S
    server_timeout_s: float = 1.0
    commands_per_cycle: int = 8
    session: session.SessionParams = field(default_factory=session.SessionParams)
    head_tool: str = "head"
    coil_tool: str = "coil"
    realtime_priority: int | None = 10

    def __post_init__(self) -> None:
        for name in ("period_s", "server_timeout_s"):
            float_field(self, name, low=0.0, low_open=True)
        count = self.commands_per_cycle
        if isinstance(count, bool) or not isinstance(count, int) or count < 1:
            raise InvalidInput(f"WorkerConfig.commands_per_cycle must be >= 1, got {count!r}")
        priority = self.realtime_priority
        if priority is not None and (
            isinstance(priority, bool) or not isinstance(priority, int) or not 1 <= priority <= 99
        ):
            raise InvalidInput(
                f"WorkerConfig.realtime_priority must be None or an int in 1-99, got {priority!r}"
            )


@dataclass
class _Digitizing:
    """A Digitize in progress: the tips read so far (head-marker frame) [m]."""

    command: Digitize
    deadline_s: float
    last_frame: int
    tips: list[FloatArray] = field(default_factory=list)


CLEANUP_LIMIT_S = 15.0
"""[s] the most the worker's final clean-up (make the robot safe, close robot and tracker)
may take before the process exits anyway (:func:`_exit_stuck`)."""


def _exit_stuck() -> None:
    """End the process now: its clean-up hangs (an unreachable robot)."""
    _log.error(
        "the worker's clean-up did not finish within %g s (robot unreachable?): exiting; the "
        "robot's own watchdog stops its program",
        CLEANUP_LIMIT_S,
    )
    logging.shutdown()
    os._exit(70)


class _Stopping(Exception):
    """Raised inside a cycle to end the loop after the cycle's bookkeeping."""


class Worker:
    """The loop's state and one cycle (module docstring). Built inside the worker process."""

    def __init__(
        self,
        robot: Robot,
        tracker: Tracker,
        config: WorkerConfig,
        ring: TelemetryRing,
        commands: _Queue,
        events: _Queue,
        server_beat: _Beat,
        worker_beat: _Beat,
    ) -> None:
        self.robot, self.tracker, self.config, self.ring = robot, tracker, config, ring
        self._commands, self._events = commands, events
        self._server_beat, self._worker_beat = server_beat, worker_beat
        self.cycles = 0
        self.running = True
        self.orphaned = False  # the loop ended because the server is gone (ORPHAN_AFTER_S)
        self._t = 0.0
        self.session = session.new_session(0.0, config.session)
        self._setup: ctl.Setup | None = None
        self._params = ctl.ControllerParams()
        self._pending: ctl.ControllerState | None = None
        self._state: ctl.ControllerState | None = None
        self._last_step: ctl.Step | None = None
        self._last_frame = -1
        self._fresh_until = -math.inf
        self._active_violations: frozenset[str] = frozenset()
        self._robot_flags: tuple[bool, bool, bool, bool] | None = None
        self._server_lost = False
        self._stepped = False
        self._reading: tuple[FloatArray, FloatArray, TrackerFrame | None] = (_NAN6, _NAN6, None)
        self._coil: tuple[np.ndarray, bool] = _NO_MARKER
        self._head: tuple[np.ndarray, bool] = _NO_MARKER
        self._wall_prev: float | None = None
        self._mono = math.nan
        self._digitizing: _Digitizing | None = None
        self._calibration: tuple[Calibrate, calrun.CalibrationRunState] | None = None

    # ------------------------------------------------------------------ events

    def emit(self, kind: EventKind, message: str, **data: Any) -> None:
        """Queue one event; a full queue drops it with a log line (the loop never blocks)."""
        try:
            self._events.put_nowait(WorkerEvent(kind, self._t, self.cycles, message, data))
        except queue.Full:
            _log.error("event queue full, dropped: %s %s", kind.value, message)

    def _set_session(self, new: session.Session) -> None:
        old = self.session
        self.session = new
        if new.state is not old.state or new.plan_id != old.plan_id:
            summary = session_summary(new)
            cause = f" ({new.cause})" if new.cause else ""
            self.emit(
                EventKind.SESSION,
                f"session {old.state.value} -> {new.state.value}{cause}",
                **summary,
            )

    def _apply(self, event: session.Event) -> None:
        self._set_session(session.apply(self.session, event, self._t))

    # ------------------------------------------------------------------ the cycle

    def cycle(self, t: float) -> None:
        """One control cycle at robot time ``t`` (module docstring)."""
        wall = time.perf_counter()
        self._t = t
        self._mono = time.monotonic()
        self._worker_beat.value = self._mono
        cycle_s = math.nan if self._wall_prev is None else wall - self._wall_prev
        late_s = self._lateness(cycle_s)
        self._wall_prev = wall
        step: ctl.Step | None = None
        sent_at = math.nan
        self._stepped = False  # one controller step per cycle (a command's or the loop's)
        try:
            measurement = self._measure(t)
            self._take_commands(measurement)
            if self._digitizing is not None:
                self._digitize_step(t)
            self._check_server(measurement)
            self._check_robot(measurement)
            tick = session.tick(self.session, t)
            if tick is not self.session:
                self._set_session(tick)
                self._follow_session(measurement)
            if self._calibration is not None:
                self._calibrate_step(measurement)
            step = self._last_step if self._stepped else self._control(measurement)
            sent_at = time.perf_counter()
        finally:
            self._publish(t, wall, cycle_s, late_s, step, sent_at)
            self.cycles += 1

    def _lateness(self, cycle_s: float) -> float:
        """How far this cycle started after its slot [s] (≥ 0). The slot is one period after
        the previous cycle's start: the UR's ``waitPeriod`` (and the twin's pacing) schedule
        each period from the start of the one before, never in a burst to catch up."""
        if math.isnan(cycle_s):
            return 0.0
        return max(cycle_s - self.config.period_s, 0.0)

    def _measure(self, t: float) -> ctl.Measurement | None:
        """This cycle's readings, validated; they are also kept as read for the telemetry row
        (each robot and tracker read happens once per cycle)."""
        frame = self.tracker.latest_frame()
        pose, wrench = self.robot.tcp_pose(), self.robot.tcp_force()
        self._reading = (pose, wrench, frame)
        try:
            return ctl.measure(t, pose, wrench, self.robot.tcp_speed(), frame)
        except CoilPilotError as exc:
            self._halt(f"robot readings unusable: {exc}", robot=True)
            return None

    # ------------------------------------------------------------------ commands

    def _take_commands(self, measurement: ctl.Measurement | None) -> None:
        for _ in range(self.config.commands_per_cycle):
            try:
                envelope = self._commands.get_nowait()
            except queue.Empty:
                return
            if not isinstance(envelope, Envelope):
                self.emit(EventKind.ERROR, f"not a command envelope: {type(envelope).__name__}")
                continue
            try:
                self._command(envelope.command, measurement)
            except _Stopping:
                self._reply(envelope.command_id, None)
                raise
            except CoilPilotError as exc:
                self._reply(envelope.command_id, str(exc))
            else:
                self._reply(envelope.command_id, None)

    def _reply(self, command_id: int, error: str | None) -> None:
        self.emit(
            EventKind.REPLY,
            "accepted" if error is None else error,
            command_id=command_id,
            ok=error is None,
            error=error,
            session=session_summary(self.session),
        )

    def _command(self, command: object, measurement: ctl.Measurement | None) -> None:
        if isinstance(command, Shutdown):
            self._halt(f"shutdown: {command.reason}", robot=False)
            self.running = False
            raise _Stopping
        if self._calibration is not None and not isinstance(command, OPERATOR_EVENTS):
            raise InvalidInput(
                f"a calibration run is moving the robot (run {self._calibration[0].run_id}): "
                "wait for it to end or stop it"
            )
        if isinstance(command, Prepare):
            self._prepare(command)
        elif isinstance(command, RequestPlan):
            self._plan(command, measurement)
        elif isinstance(command, Digitize):
            self._digitize_start(command)
        elif isinstance(command, Calibrate):
            self._calibrate_start(command, measurement)
        elif isinstance(command, OPERATOR_EVENTS):
            self._operator(command, measurement)
        else:
            raise InvalidInput(
                f"unknown command {type(command).__name__}; allowed: Prepare, RequestPlan, "
                f"Digitize, Calibrate, Shutdown, {', '.join(k.__name__ for k in OPERATOR_EVENTS)}"
            )

    def _prepare(self, command: Prepare) -> None:
        s = self.session
        if s.state in session.MOVING_STATES:
            raise InvalidInput(
                f"cannot change the setup while the robot moves (session {s.state.value})"
            )
        changes: list[session.Event] = []
        if s.calibration_id != command.calibration_id:
            changes.append(session.Calibrated(command.calibration_id))
        if s.registration_id != command.registration_id:
            changes.append(session.Registered(command.registration_id))
        if s.target_id != command.target_id or changes:
            changes.append(session.TargetSet(command.target_id))
        new = s
        for event in changes:  # all or nothing
            new = session.apply(new, event, self._t)
        self._set_session(new)
        self._setup, self._params, self._pending = command.setup, command.params, None

    def _plan(self, command: RequestPlan, measurement: ctl.Measurement | None) -> None:
        if self._setup is None:
            raise InvalidInput("no setup: send Prepare (calibration, registration, target) first")
        if measurement is None:
            raise InvalidInput("cannot plan: the robot's readings are unusable")
        allowed = session.allowed(self.session)
        if session.PlanReady not in allowed:
            raise session.IllegalTransition(
                self.session.state, session.PlanReady(command.plan_id), allowed
            )
        begin = ctl.start_at_contact if command.start_in_contact else ctl.start
        pending = begin(self._setup, self._params, measurement)
        self._apply(session.PlanReady(command.plan_id, command.start_in_contact))
        self._pending = pending
        self.emit(
            EventKind.PLAN,
            f"plan {command.plan_id}: {pending.plan.duration if pending.plan else 0.0:.1f} s",
            **plan_preview(command.plan_id, pending, self._setup, measurement),
        )

    def _operator(self, event: session.Event, measurement: ctl.Measurement | None) -> None:
        if self._calibration is not None:
            if not isinstance(event, session.Stop):
                raise InvalidInput(
                    f"a calibration run is moving the robot: {type(event).__name__} is not "
                    "possible now; Stop cancels the run"
                )
            self._calibrate_end(
                calrun.cancel_calibration_run(self._calibration[1], "stopped by the operator")
            )
        before = self.session
        self._apply(event)
        if isinstance(event, session.Confirm):
            self._confirm(measurement)
        elif self.session is not before:
            self._follow_session(measurement)

    def _confirm(self, measurement: ctl.Measurement | None) -> None:
        pending = self._pending
        if pending is None or measurement is None:
            self._halt("confirmed without a plan or readings (internal error)", robot=False)
            return
        # Plan time 0 is now: the preview may have waited for the operator.
        t = measurement.t_s
        self._state = ctl.rebase(pending, t, self._params.period_s)
        self._pending = None

    def _follow_session(self, measurement: ctl.Measurement | None) -> None:
        """Make the controller do what the session's new state means (hold, resume,
        retract, stop) and send the commands that takes."""
        state, s = self._state, self.session
        if state is None:
            return
        if s.state is session.SessionState.HOLD and not state.operator_hold:
            self._state = ctl.hold(state)
        elif s.state in session.HOLDABLE_STATES and state.operator_hold:
            self._state = ctl.resume(state)
        elif s.state is session.SessionState.RETRACTING and state.phase not in (
            ctl.Phase.RETRACT,
            ctl.Phase.DONE,
            ctl.Phase.FAULT,
        ):
            if measurement is None:
                self._send_step(ctl.stop(state, self._params, "retract without readings"))
            else:
                why = s.cause or "retract requested by the operator"
                self._send_step(ctl.retract(state, measurement, self._params, why))
        elif s.state is session.SessionState.FAULT and state.phase not in (
            ctl.Phase.DONE,
            ctl.Phase.FAULT,
        ):
            self._send_step(ctl.stop(state, self._params, s.cause or "stopped"))
        elif s.state in session.SETUP_STATES | {session.SessionState.DONE}:
            self._state = None if state.phase in (ctl.Phase.DONE, ctl.Phase.FAULT) else state

    # ------------------------------------------------------------------ digitizing

    def _digitize_start(self, command: Digitize) -> None:
        if self._digitizing is not None:
            raise InvalidInput(
                f"already digitizing {self._digitizing.command.point}: wait for its answer"
            )
        if isinstance(self.tracker, StylusGuide):
            self.tracker.guide_stylus(command.point)
        frame = self._reading[2]
        # The next frame may have been measured before the stylus was put there (the
        # tracker's latency is about one frame): only frames after it count.
        self._digitizing = _Digitizing(
            command, self._t + command.timeout_s, -1 if frame is None else frame.frame_number + 1
        )

    def _digitize_step(self, t: float) -> None:
        """Take this cycle's frame if it is new and shows the stylus and the headband; answer
        once enough are in, or the time is up."""
        job = self._digitizing
        if job is None:
            return
        command, frame = job.command, self._reading[2]
        if frame is not None and frame.frame_number > job.last_frame:
            job.last_frame = frame.frame_number
            tools = frame.tools
            stylus, head = tools.get(command.stylus_tool), tools.get(command.head_tool)
            if stylus is not None and head is not None and stylus.visible and head.visible:
                tip = np.array(command.tip_stylus)
                job.tips.append(stylus_tip_in(frame, command.stylus_tool, command.head_tool, tip))
        if len(job.tips) >= command.frames:
            tips = np.array(job.tips)
            median = np.median(tips, axis=0)
            spread = float(np.max(np.linalg.norm(tips - median, axis=1)))
            if spread > command.max_spread_m:
                self._digitized(
                    job,
                    f"the stylus moved while digitizing {command.point}: spread "
                    f"{spread * 1e3:.2f} mm (limit {command.max_spread_m * 1e3:g} mm); hold it "
                    "still on the point and try again",
                    spread_m=spread,
                )
            else:
                self._digitized(job, None, position=median, spread_m=spread)
        elif t > job.deadline_s:
            self._digitized(
                job,
                f"digitizing {command.point}: {len(job.tips)} of {command.frames} frames showed "
                f"both the stylus ({command.stylus_tool}) and the headband ({command.head_tool}) "
                f"within {command.timeout_s:g} s; make both visible to the camera",
            )

    def _digitized(
        self,
        job: _Digitizing,
        error: str | None,
        position: np.ndarray | None = None,
        spread_m: float | None = None,
    ) -> None:
        self._digitizing = None
        if isinstance(self.tracker, StylusGuide):
            self.tracker.release_stylus()
        command = job.command
        self.emit(
            EventKind.DIGITIZED,
            error or f"digitized {command.point}",
            request_id=command.request_id,
            point=command.point,
            ok=error is None,
            error=error,
            position_marker=None if position is None else [float(v) for v in position],
            spread_m=spread_m,
            frames=len(job.tips),
        )

    # ------------------------------------------------------------------ calibration run

    def _calibrate_start(self, command: Calibrate, measurement: ctl.Measurement | None) -> None:
        if self.session.state not in session.SETUP_STATES:
            raise InvalidInput(
                f"a calibration run needs the robot free: the session is "
                f"{self.session.state.value} (finish or reset it first)"
            )
        if self._digitizing is not None:
            raise InvalidInput("digitizing in progress: wait for its answer")
        if measurement is None:
            raise InvalidInput("cannot calibrate: the robot's readings are unusable")
        if not self.robot_can_move():
            raise InvalidInput("cannot calibrate: the robot reports it cannot move")
        state = calrun.start_calibration_run(
            command.poses, command.T_tool_flange, command.params, measurement
        )
        self._calibration = (command, state)
        self._emit_calibration(command, calrun.calibration_progress(state), "calibration started")

    def _calibrate_step(self, measurement: ctl.Measurement | None) -> None:
        job = self._calibration
        if job is None:
            return
        command, state = job
        if measurement is None:
            self._calibrate_end(calrun.cancel_calibration_run(state, "robot readings unusable"))
            return
        if self._server_lost or not self.robot_can_move():
            why = "server heartbeat lost" if self._server_lost else "the robot cannot move"
            self._calibrate_end(calrun.cancel_calibration_run(state, why))
            return
        result = calrun.calibration_step(state, measurement, command.params)
        self._calibration = (command, result.state)
        refused = send_all(self.robot, result.commands)
        for line in result.events:
            self._emit_calibration(command, result.progress, line)
        if refused is not None:
            make_safe(self.robot)
            self._calibrate_end(calrun.cancel_calibration_run(result.state, refused.message))
        elif result.state.stage in calrun.FINAL_STAGES:
            self._calibrate_end(result, sent=True)

    def _calibrate_end(self, result: calrun.CalibrationStep, *, sent: bool = False) -> None:
        """Send the final step's stop (unless sent) and report the end with the samples."""
        job = self._calibration
        self._calibration = None
        if job is None:
            return
        if not sent and send_all(self.robot, result.commands) is not None:
            make_safe(self.robot)
        state = result.state
        extra: dict[str, Any] = {"cause": state.cause}
        if state.stage is calrun.CalibrationStage.DONE:
            extra["samples"] = [
                {
                    "pose_index": pose.pose_index,
                    "T_base_flange": pose.sample.T_base_flange.tolist(),
                    "T_cam_marker": pose.sample.T_cam_marker.tolist(),
                    "spread_mm": pose.spread_mm,
                    "spread_deg": pose.spread_deg,
                }
                for pose in state.results
            ]
        extra["skipped"] = [{"pose_index": p.pose_index, "reason": p.reason} for p in state.skipped]
        message = state.cause or f"calibration run {job[0].run_id}: {state.stage.value}"
        self._emit_calibration(job[0], result.progress, message, **extra)

    def _emit_calibration(
        self,
        command: Calibrate,
        progress: calrun.CalibrationProgress,
        message: str,
        **extra: Any,
    ) -> None:
        self.emit(
            EventKind.CALIBRATION,
            message,
            run_id=command.run_id,
            stage=progress.stage.value,
            pose_index=progress.pose_index,
            pose_count=progress.pose_count,
            samples_taken=progress.samples_taken,
            skipped_count=progress.skipped,
            spread_mm=progress.spread_mm,
            spread_deg=progress.spread_deg,
            progress=progress.message,
            **extra,
        )

    # ------------------------------------------------------------------ supervision

    def _check_server(self, measurement: ctl.Measurement | None) -> None:
        age = time.monotonic() - self._server_beat.value
        if age <= self.config.server_timeout_s:
            self._server_lost = False
            return
        if age > ORPHAN_AFTER_S:
            self._halt(f"server gone for {age:.0f} s: worker ending", robot=False)
            self.running = False
            self.orphaned = True
            raise _Stopping
        if self._server_lost:
            return
        self._server_lost = True
        limit = self.config.server_timeout_s
        message = f"server heartbeat {age:.2f} s old (limit {limit:g} s): robot stopped"
        self.emit(EventKind.SERVER_LOST, message, age_s=age, threshold_s=limit)
        if self.session.state in session.MOVING_STATES:
            self._apply(session.WorkerLost())
            self._follow_session(measurement)

    def _check_robot(self, measurement: ctl.Measurement | None) -> None:
        status = self.robot.status()
        flags = (
            status.connected,
            status.program_running,
            status.protective_stopped,
            status.emergency_stopped,
        )
        if flags != self._robot_flags:
            self._robot_flags = flags
            self.emit(
                EventKind.ROBOT,
                f"robot: connected={status.connected}, program running="
                f"{status.program_running}, safety mode {status.safety_mode.name}, runtime "
                f"{status.runtime_state.name}",
                connected=status.connected,
                program_running=status.program_running,
                safety_mode=status.safety_mode.name,
                runtime_state=status.runtime_state.name,
            )
        if not status.can_move and self.session.state in session.MOVING_STATES:
            cause = (
                "emergency stop"
                if status.emergency_stopped
                else "protective stop"
                if status.protective_stopped
                else "robot connection lost"
                if not status.connected
                else "robot program not running"
            )
            self._apply(session.RobotStopped(f"the robot reports {cause}"))
            self._follow_session(measurement)

    def _halt(self, cause: str, *, robot: bool) -> None:
        """Stop the robot and put the session in FAULT (if it was moving) with ``cause``."""
        if self.session.state in session.MOVING_STATES:
            event: session.Event = session.RobotStopped(cause) if robot else session.Stop()
            self._apply(event)
        if self._state is not None and self._state.phase not in (ctl.Phase.DONE, ctl.Phase.FAULT):
            self._send_step(ctl.stop(self._state, self._params, cause))

    # ------------------------------------------------------------------ control

    def _control(self, measurement: ctl.Measurement | None) -> ctl.Step | None:
        state, setup = self._state, self._setup
        if (
            measurement is None
            or state is None
            or setup is None
            or state.phase in (ctl.Phase.DONE, ctl.Phase.FAULT)
            or self.session.state not in session.MOVING_STATES
        ):
            if not self.robot.kick_watchdog():
                _log.debug("kickWatchdog refused (robot stopped)")
            return None
        result = ctl.step(setup, self._params, state, measurement)
        self._send_step(result)
        return result

    def _send_step(self, result: ctl.Step) -> None:
        previous = self._state
        self._state = result.state
        self._last_step = result
        self._stepped = True
        refused = send_all(self.robot, result.commands)
        for line in result.events:
            self.emit(EventKind.CONTROLLER, line)
        self._report_violations(result)
        if previous is not None:
            event = session.event_for_phase(
                previous.phase,
                result.state.phase,
                cause=result.state.cause,
                reaction=result.verdict.reaction,
            )
            if event is not None:
                self._apply(event)
        if refused is not None:
            self._apply(session.RobotStopped(refused.message))
            if self._state.phase not in (ctl.Phase.DONE, ctl.Phase.FAULT):
                self._state = ctl.stop(self._state, self._params, refused.message).state
            make_safe(self.robot)

    def _report_violations(self, result: ctl.Step) -> None:
        """A SAFETY event when a violation kind begins (not every cycle it lasts)."""
        kinds = frozenset(v.kind.value for v in result.verdict.violations)
        for violation in result.verdict.violations:
            if violation.kind.value not in self._active_violations:
                self.emit(
                    EventKind.SAFETY,
                    violation.message,
                    violation=violation.kind.value,
                    reaction=violation.reaction.name,
                    measured=violation.measured,
                    threshold=violation.threshold,
                    unit=violation.unit,
                )
                if violation.reaction >= Reaction.RETRACT and self.session.state in (
                    session.MOVING_STATES
                ):
                    self._apply(session.SafetyTrip(violation.message, violation.reaction))
        self._active_violations = kinds

    # ------------------------------------------------------------------ telemetry

    def _publish(
        self,
        t: float,
        wall: float,
        cycle_s: float,
        late_s: float,
        step: ctl.Step | None,
        sent_at: float,
    ) -> None:
        """Write this cycle's telemetry row (one tuple assignment: field by field costs
        ~0.35 µs each) and publish it."""
        seq = self.cycles
        tcp_pose, wrench_meas, frame = self._reading
        state = self._state
        frame_number = -1 if frame is None else frame.frame_number
        new_frame = frame_number > self._last_frame
        if new_frame:  # the markers change at the tracker's rate, not the loop's
            self._last_frame = frame_number
            self._fresh_until = t + 0.05  # 3 frames at 60 Hz
            self._coil = _marker(frame, self.config.coil_tool)
            self._head = _marker(frame, self.config.head_tool)
        (coil, coil_ok), (head, head_ok) = self._coil, self._head
        flags = _FRESH if t <= self._fresh_until else 0
        flags |= _COIL_VISIBLE if coil_ok else 0
        flags |= _HEAD_VISIBLE if head_ok else 0
        target = _NAN6 if state is None else matrix_to_ur_pose(state.T_base_target)
        wrench_cmd = _NAN6
        nan = math.nan
        e = e_n = e_p = theta = force_cmd = force_meas = ratio = nan
        if step is not None:
            for command in step.commands:
                if isinstance(command, ForceMode):
                    wrench_cmd = command.command.wrench
                    flags |= _FORCE_MODE
            metrics = step.metrics
            if metrics is not None:
                e, e_n, e_p, theta = metrics.e, metrics.e_n, metrics.e_p, metrics.theta
                force_cmd, force_meas = metrics.commanded_force, metrics.contact_force
                if metrics.torque_force_ratio is not None:
                    ratio = metrics.torque_force_ratio
            if step.state.blocked:
                flags |= _BLOCKING
            if not step.verdict.safe:
                flags |= _SAFETY_TRIP
            if step.verdict.reaction >= Reaction.HOLD:
                flags |= _HOLD
        if state is not None and state.phase is ctl.Phase.CONTACT:
            flags |= _IN_CONTACT
            held = step is not None and step.verdict.reaction >= Reaction.HOLD
            if not (state.operator_hold or held):
                flags |= _COMPENSATION_ON
        if state is not None and state.operator_hold:
            flags |= _HOLD
        if self._robot_flags is not None and self.robot_can_move():
            flags |= _ROBOT_CAN_MOVE
        if not self._server_lost:
            flags |= _SERVER_ALIVE
        if self._calibration is not None:
            flags |= _CALIBRATING
        latency = nan
        if new_frame and frame is not None and step is not None and step.commands:
            # Both on the robot's clock: the twin's frames arrive on its simulated clock.
            latency = t + (sent_at - wall) - frame.t_received_ns * 1e-9
        self.ring.write(
            seq,
            (
                seq,
                t,
                self._mono,
                seq,
                _STATE_CODE[self.session.state],
                _PHASE_CODE[None if state is None else state.phase],
                flags,
                tcp_pose,
                coil,
                head,
                target,
                wrench_cmd,
                wrench_meas,
                e,
                e_n,
                e_p,
                theta,
                force_cmd,
                force_meas,
                ratio,
                cycle_s,
                time.perf_counter() - wall,  # compute_s: everything of this cycle so far
                late_s,
                frame_number,
                latency,
            ),
        )

    def robot_can_move(self) -> bool:
        """The robot's last status allowed motion (connected, program running, no stop)."""
        flags = self._robot_flags
        return flags is not None and flags[0] and flags[1] and not (flags[2] or flags[3])


def _marker(frame: TrackerFrame | None, tool: str) -> tuple[np.ndarray, bool]:
    """``[x, y, z, qw, qx, qy, qz]`` of a tool in the camera frame, NaN when not usable."""
    if frame is None or tool not in frame.tools:
        return _NO_MARKER
    pose = frame.tools[tool]
    if pose.status is ToolStatus.MISSING or not pose.visible:
        return _NO_MARKER
    T = pose.T_cam_tool
    return np.concatenate((T[:3, 3], quat_from_matrix(T[:3, :3]))), pose.status is ToolStatus.OK


def plan_preview(
    plan_id: int,
    state: ctl.ControllerState,
    setup: ctl.Setup,
    measurement: ctl.Measurement,
    dt_s: float = 0.05,
) -> dict[str, Any]:
    """What the operator sees before confirming: duration, path (base, m), and the smallest
    clearance of the path from the keep-out sphere before phase 3 (negative: inside)."""
    plan = state.plan
    if plan is None:
        return {"plan_id": plan_id, "duration_s": 0.0, "clearance_m": None, "path": []}
    samples = plan.sample(dt_s)
    points = samples.position
    centre = transform_point(
        state.T_base_target @ setup.T_target_marker, setup.sphere_centre_marker
    )
    free = samples.phase <= 2
    distances = np.linalg.norm(points[free] - centre, axis=1) - setup.sphere_radius
    return {
        "plan_id": plan_id,
        "phase": state.phase.value,
        "duration_s": float(plan.duration),
        "clearance_m": float(distances.min()) if distances.size else None,
        "start": measurement.T_base_tool[:3, 3].tolist(),
        "target": state.T_base_target[:3, 3].tolist(),
        "sphere_centre": centre.tolist(),
        "sphere_radius": setup.sphere_radius,
        "path": points[:: max(1, len(points) // 200)].round(5).tolist(),
    }


def worker_main(
    factory: BackendFactory,
    config: WorkerConfig,
    ring_name: str,
    commands: _Queue,
    events: _Queue,
    server_beat: _Beat,
    worker_beat: _Beat,
    tail_file: str | None = None,
) -> None:
    """The worker process's entry point (module docstring); ``tail_file``: where it writes
    its ring's rows if it ends orphaned (:mod:`control.tail`), None: nowhere."""
    ring = TelemetryRing.attach(ring_name)
    robot: Robot | None = None
    tracker: Tracker | None = None
    worker: Worker | None = None

    def report(kind: EventKind, message: str, **data: Any) -> None:
        t, cycle = (0.0, 0) if worker is None else (worker._t, worker.cycles)
        try:
            events.put_nowait(WorkerEvent(kind, t, cycle, message, data))
        except queue.Full:
            _log.error("event queue full, dropped: %s %s", kind.value, message)

    try:
        scheduling = _realtime(config.realtime_priority)
        preemption = kernel_preemption()
        # A full collection holds the GIL for tens of milliseconds: done before the robot
        # connects, since from then on the robot's watchdog must be kicked (a collection
        # after connecting stopped a UR program whose watchdog allows 100 ms).
        gc.collect()
        robot, tracker = factory()
        # Only a robot on the wall clock (a UR, or the emulator through ur_rtde) is at the
        # kernel's mercy; the twin's period clock is simulated and cannot overrun.
        if preemption.good_enough or not isinstance(robot, URRobot):
            _log.info("%s", preemption.describe())
        else:
            _log.warning("%s", preemption.describe())
        worker = Worker(robot, tracker, config, ring, commands, events, server_beat, worker_beat)
        report(
            EventKind.READY,
            f"worker ready: robot {type(robot).__name__}, tracker {type(tracker).__name__}",
            robot=type(robot).__name__,
            tracker=type(tracker).__name__,
            scheduling=scheduling,
            kernel_preemption=preemption.model,
            session=session_summary(worker.session),
        )
        # What exists now lives as long as the process: keep it out of the collector's
        # work, so that a full collection in the loop scans only what the loop made
        # (freezing does not traverse: it takes no time).
        gc.freeze()
        while worker.running:
            t = robot.init_period()
            try:
                worker.cycle(t)
            except _Stopping:
                break
            robot.wait_period(t)
    except BaseException as exc:
        _log.exception("worker failed")
        report(EventKind.ERROR, f"worker failed: {type(exc).__name__}: {exc}")
        if not isinstance(exc, Exception):
            raise
    finally:
        # Making the robot safe must not keep the process alive for ever: against an
        # unreachable robot ur_rtde retries connecting inside these calls (an orphaned worker
        # whose robot link died with the server spun at real-time priority for minutes). The
        # robot's own watchdog has stopped it by then.
        deadline = threading.Timer(CLEANUP_LIMIT_S, _exit_stuck)
        deadline.daemon = True
        deadline.start()
        if robot is not None:
            make_safe(robot)
            _close(robot.close, "robot")
        if tracker is not None:
            _close(tracker.close, "tracker")
        deadline.cancel()
        if worker is not None and worker.orphaned and tail_file is not None:
            _leave_tail(ring, tail_file)
        report(EventKind.EXIT, "worker stopped; robot made safe")
        ring.close()


def _leave_tail(ring: TelemetryRing, path: str) -> None:
    """Write the ring's rows for the next server start (the robot is safe by now); a failure
    is logged, never raised: the process is on its way out."""
    try:
        rows = tail.write_tail(ring, Path(path))
    except OSError:
        _log.exception("the orphaned worker could not write its telemetry tail to %s", path)
    else:
        _log.warning("orphaned: %d telemetry rows written to %s for the next start", rows, path)


def _realtime(priority: int | None) -> str:
    """Ask for SCHED_FIFO at ``priority``; returns what the process got, in words."""
    if priority is None:
        return "normal (real-time priority not requested)"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError, AttributeError) as exc:
        _log.warning(
            "real-time priority %d refused (%s): running at normal priority", priority, exc
        )
        return f"normal (SCHED_FIFO {priority} refused: {exc})"
    return f"SCHED_FIFO {priority}"


def _close(close: Callable[[], None], what: str) -> None:
    try:
        close()
    except Exception:
        _log.exception("closing the %s failed", what)
