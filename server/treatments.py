"""Treatment sessions on the worker: bind a stored session to the robot, command it, record it.

The worker runs one session state machine (control.session); the database holds many
treatment sessions. :class:`TreatmentRunner` binds one stored session at a time to the worker
(the *active* one): planning it sends the stored calibration, registration and target as the
controller's :class:`~control.controller.Setup` (``Prepare``) and asks for a plan; confirming
it starts the approach and the recording of its telemetry (server.recorder); it stays active
until it ends (DONE after a retract: outcome ``completed``; or aborted by the operator), and
no other session can be planned meanwhile.

A pump thread follows the worker's events: the active session's state and history are written
to its row, and the events that matter for review (state changes, plans, safety trips, robot
faults, controller events, worker errors) go to the hash-chained event log. Robot, safety and
worker-error events are logged even with no active session. What the runner itself did (a plan
asked for, a command, STOP) is logged through server.event_backlog: an entry the database
refuses is kept and written later, never an error for an action the robot has already taken.

Who may do what (routes enforce roles, this module the lock): commands that start motion
(plan, confirm, resume) need the control lock and a fresh console heartbeat
(server.control_lock); stopping commands (stop, hold, retract, finish, abort) never do.

An approach nobody watches is held: when the lock holder's heartbeat is older than its limit
(1 s; the browser closed or lost the network) or nobody holds the lock while the session is
APPROACHING, the pump thread sends Hold within 50 ms and logs ``session.held_unwatched`` with
the reason. The operator resumes from a console with a fresh heartbeat. In contact the session
goes on (the controller's own safety checks run every cycle; stopping is one click away).
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import threading
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

import numpy as np
from sqlalchemy import Engine
from sqlmodel import Session

from control import controller as ctl
from control import navigation
from control import session as sm
from control.errors import CoilPilotError, InvalidInput
from control.ipc import EventKind, Prepare, RequestPlan, WorkerEvent
from control.landmarks import Landmarks
from control.link import WorkerLink
from control.safety.limits import SafetyLimits
from server.auth import Principal
from server.control_lock import ControlLock
from server.db.events import append_event
from server.db.models import (
    Calibration,
    CalibrationStatus,
    Registration,
    Target,
    TreatmentSession,
    utc_now,
)
from server.event_backlog import EventBacklog
from server.installation import Installation
from server.live import json_safe
from server.recorder import Recorder
from server.scene import Scene3D, SceneGeometry

_log = logging.getLogger("uvicorn.error")

APPROACHING = sm.SessionState.APPROACHING.value
"""The state in which an unwatched session is held (module docstring)."""


class NotFound(CoilPilotError):
    """A record named in a request does not exist (HTTP 404)."""


class Conflict(CoilPilotError):
    """The request does not fit the present state (HTTP 409); the message says why."""


PLAN_TIMEOUT_S = 3.0
"""How long planning may take in the worker before the request fails [s]."""


def landmarks_of(registration: Registration) -> Landmarks:
    """The stored registration's landmarks, validated again (head-marker frame)."""
    named = registration.landmarks
    scalp = np.array(registration.scalp_points, dtype=float).reshape(-1, 3)
    return Landmarks(
        nasion=np.array(named["nasion"]),
        lpa=np.array(named["lpa"]),
        rpa=np.array(named["rpa"]),
        forehead=np.array(named["forehead"]),
        inion=None if "inion" not in named else np.array(named["inion"]),
        vertex=None if "vertex" not in named else np.array(named["vertex"]),
        scalp_points=scalp,
    )


def head_model_of(registration: Registration) -> navigation.HeadModel:
    """The head model of a stored registration (its method and landmarks)."""
    methods: dict[str, navigation.HeadModelMethod] = {
        "ear-midpoint": "ear-midpoint",
        "sphere": "sphere",
        "ellipsoid": "ellipsoid",
    }
    method = methods.get(registration.method)
    if method is None:
        raise InvalidInput(
            f"registration {registration.id}: unknown head model {registration.method!r}"
        )
    return navigation.head_model(landmarks_of(registration), method)


def usable_calibration(calibration: Calibration, now: datetime) -> None:
    """Refuse a calibration that is not accepted or has expired (SAFETY.md req 6)."""
    if calibration.status != CalibrationStatus.ACCEPTED.value:
        raise Conflict(
            f"calibration {calibration.id} is {calibration.status}: only an accepted "
            "calibration may move the robot toward a subject"
        )
    if calibration.valid_until is not None and calibration.valid_until < now:
        raise Conflict(
            f"calibration {calibration.id} expired at {calibration.valid_until.isoformat()}: "
            "calibrate again"
        )


@dataclass(frozen=True)
class Bound:
    """What a stored session gives the worker: the Setup, the record ids, the head model."""

    setup: ctl.Setup
    calibration_id: int
    registration_id: int
    target_id: int
    model: navigation.HeadModel

    def geometry(self) -> SceneGeometry:
        """The 3D view's head, keep-out sphere and landmarks (head-marker frame)."""
        sphere = navigation.keep_out_sphere(self.model)
        return SceneGeometry(
            T_base_cam=self.setup.T_base_cam,
            head_centre=self.model.centre,
            head_semi_axes=self.model.semi_axes,
            head_rotation=self.model.T_marker_head[:3, :3],
            sphere_centre=sphere.centre,
            sphere_radius=sphere.radius,
            landmarks=self.model.landmarks.labelled_points()[1],
        )


def build_setup(db: Session, treatment: TreatmentSession, installation: Installation) -> Bound:
    """The controller's Setup from a treatment's stored calibration, registration and target.

    Raises:
        Conflict: something is not chosen, not usable (calibration not accepted or expired,
            target not confirmed) or does not belong together (another subject's records).
        NotFound: a stored id points nowhere.
    """
    missing = [
        name
        for name, value in (
            ("calibration_id", treatment.calibration_id),
            ("registration_id", treatment.registration_id),
            ("target_id", treatment.target_id),
        )
        if value is None
    ]
    if missing:
        raise Conflict(
            f"session {treatment.id} cannot be planned: choose {', '.join(missing)} first "
            f"(PATCH /api/v1/sessions/{treatment.id})"
        )
    calibration = db.get(Calibration, treatment.calibration_id)
    registration = db.get(Registration, treatment.registration_id)
    target = db.get(Target, treatment.target_id)
    if calibration is None or registration is None or target is None:
        raise NotFound(f"session {treatment.id} names a record that does not exist")
    usable_calibration(calibration, utc_now())
    if registration.subject_id != treatment.subject_id:
        raise Conflict(f"registration {registration.id} is of another subject")
    if target.subject_id != treatment.subject_id or target.registration_id != registration.id:
        raise Conflict(
            f"target {target.id} was not placed on registration {registration.id} of this "
            "subject: choose a target of that registration"
        )
    if target.confirmed_by is None:
        raise Conflict(f"target {target.id} is not confirmed: an operator must confirm it first")
    model = head_model_of(registration)
    sphere = navigation.keep_out_sphere(model)
    T_tool_marker = calibration.matrices.get("T_tool_marker")
    setup = ctl.Setup(
        T_base_cam=np.array(calibration.matrices["T_base_cam"], dtype=float),
        T_marker_target=np.array(target.T_marker_target, dtype=float),
        sphere_centre_marker=sphere.centre,
        sphere_radius=sphere.radius,
        up_marker=model.up,
        target_id=target.id or 1,
        head_tool=installation.head_tool,
        T_tool_marker=None if T_tool_marker is None else np.array(T_tool_marker, dtype=float),
        coil_tool=installation.coil_tool,
    )
    return Bound(setup, calibration.id or 0, registration.id or 0, target.id or 0, model)


_STATE_EVENTS = {
    EventKind.SESSION: "session.state",
    EventKind.PLAN: "session.plan",
    EventKind.CONTROLLER: "controller",
}
_ALWAYS_EVENTS = {
    EventKind.SAFETY: "safety.trip",
    EventKind.ROBOT: "robot.state",
    EventKind.SERVER_LOST: "worker.server_lost",
    EventKind.ERROR: "worker.error",
    EventKind.EXIT: "worker.exit",
}


def _payload(event: WorkerEvent) -> dict[str, Any]:
    data = dict(event.data)
    data.pop("path", None)  # a plan's sampled path is for the preview, not the log
    return {"message": event.message, "t_s": event.t_s, "cycle": event.cycle, **json_safe(data)}


class TreatmentRunner:
    """The active treatment session on the worker (module docstring). Thread-safe."""

    def __init__(
        self,
        engine: Engine,
        link: WorkerLink,
        recorder: Recorder,
        lock: ControlLock,
        installation: Installation,
        params: ctl.ControllerParams | None = None,
        scene: Scene3D | None = None,
    ) -> None:
        self._engine, self._link, self._recorder = engine, link, recorder
        self._scene = scene
        self.lock, self.installation = lock, installation
        self._params = params or ctl.ControllerParams()
        self._mutex = threading.RLock()
        self._active: int | None = None
        self._recording = False
        self._plan_ids = itertools.count(1)
        self._event_seq = link.events_since(0)[1]
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._backlog = EventBacklog(engine)

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Start following the worker's events."""
        self._thread = threading.Thread(target=self._pump, name="coilpilot-sessions", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop following events (after logging what has arrived). Safe to call twice."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        self._backlog.close()
        self._follow()

    @property
    def limits(self) -> SafetyLimits:
        """The safety limits the controller runs with."""
        return self._params.safety

    @property
    def active(self) -> int | None:
        """The id of the treatment session bound to the worker, or None."""
        with self._mutex:
            return self._active

    # ------------------------------------------------------------------ commands

    def _treatment(self, db: Session, treatment_id: int) -> TreatmentSession:
        treatment = db.get(TreatmentSession, treatment_id)
        if treatment is None:
            raise NotFound(f"no session with id {treatment_id}")
        return treatment

    def _require_active(self, treatment_id: int) -> None:
        if self._active != treatment_id:
            now = "no session is" if self._active is None else f"session {self._active} is"
            raise Conflict(f"session {treatment_id} is not on the robot ({now} active)")

    def plan(self, treatment_id: int, who: Principal, *, start_in_contact: bool) -> dict[str, Any]:
        """Bind the session to the worker and ask for a plan; returns the preview.

        Raises:
            LockRequired, Conflict, NotFound, CommandRefused, WorkerBusy, WorkerUnavailable.
        """
        self.lock.require_motion(who)
        with self._mutex:
            # One short read transaction (SQLite: the write lock is taken at BEGIN); never
            # hold it while waiting for the worker.
            with Session(self._engine) as db:
                treatment = self._treatment(db, treatment_id)
                if treatment.ended_at is not None or treatment.interrupted:
                    raise Conflict(f"session {treatment_id} has ended ({treatment.outcome})")
                if self._active not in (None, treatment_id):
                    raise Conflict(
                        f"session {self._active} is on the robot: finish or abort it before "
                        f"planning session {treatment_id}"
                    )
                bound = build_setup(db, treatment, self.installation)
            since = self._link.events_since(0)[1]
            self._link.request(
                Prepare(
                    bound.setup,
                    self._params,
                    bound.calibration_id,
                    bound.registration_id,
                    bound.target_id,
                )
            )
            self._active = treatment_id
            plan_id = next(self._plan_ids)
            self._link.request(RequestPlan(plan_id, start_in_contact=start_in_contact))
            event = self._link.wait_for(
                EventKind.PLAN, PLAN_TIMEOUT_S, since=since, text=f"plan {plan_id}:"
            )
            if event is None:
                raise Conflict(f"the worker did not report plan {plan_id} in {PLAN_TIMEOUT_S} s")
            preview: dict[str, Any] = json_safe(dict(event.data))
            if self._scene is not None:
                try:  # the view must never fail a plan
                    self._scene.set_geometry(bound.geometry())
                    self._scene.show_plan(np.array(preview.get("path") or np.empty((0, 3))))
                except Exception:
                    _log.exception("3D view: could not draw the plan")
            self._log(
                "session.plan_requested",
                {
                    "plan_id": plan_id,
                    "start_in_contact": start_in_contact,
                    "duration_s": preview.get("duration_s"),
                    "clearance_m": preview.get("clearance_m"),
                },
                who,
                treatment_id,
            )
            return preview

    def _robot_time(self) -> float | None:
        """The robot clock now (the newest telemetry row's ``t_s``), for the server's own
        events, so that review places them on the telemetry's timeline."""
        row = self._link.latest_telemetry()
        return None if row is None else float(row["t_s"][0])

    def _log(
        self,
        kind: str,
        payload: dict[str, Any],
        who: Principal | None,
        treatment_id: int | None,
        *,
        fast: bool = False,
    ) -> None:
        """Log what the server did (it has happened: a refused write is kept and written
        later, :mod:`server.event_backlog`, never an error for the operator)."""
        self._backlog.log(
            kind,
            {**payload, "t_s": self._robot_time()},
            user_id=None if who is None else who.user_id,
            treatment_id=treatment_id,
            fast=fast,
        )

    def confirm(self, treatment_id: int, who: Principal, plan_id: int) -> dict[str, Any]:
        """Confirm the previewed plan: the approach starts and the session is recorded."""
        self.lock.require_motion(who)
        with self._mutex:
            self._require_active(treatment_id)
            reply = self._link.request(sm.Confirm(who.name, plan_id))
            first = None
            if not self._recording:
                first = self._recorder.begin(treatment_id)
                self._recording = True
            with Session(self._engine) as db:
                treatment = self._treatment(db, treatment_id)
                if first is not None and treatment.first_seq is None:
                    treatment.first_seq = first
                    treatment.telemetry_ring = (
                        None if self._link.ring is None else self._link.ring.name
                    )
                if treatment.started_at is None:
                    treatment.started_at = utc_now()
                db.add(treatment)
                append_event(
                    db,
                    kind="session.confirmed",
                    payload={"plan_id": plan_id, "user": who.name, "t_s": self._robot_time()},
                    user_id=who.user_id,
                    treatment_id=treatment_id,
                )
                db.commit()
            return dict(reply.data.get("session", {}))

    def command(self, treatment_id: int, who: Principal, event: sm.Event) -> dict[str, Any]:
        """Send an operator command (hold, resume, retract, finish, stop, cancel, reset) to the
        active session; Resume needs the lock (it starts motion again)."""
        if isinstance(event, sm.Resume):
            self.lock.require_motion(who)
        with self._mutex:
            self._require_active(treatment_id)
            reply = self._link.request(event)
            self._log(
                "session.command",
                {"command": type(event).__name__, "user": who.name},
                who,
                treatment_id,
            )
            return dict(reply.data.get("session", {}))

    def stop_robot(self, who: Principal) -> dict[str, Any]:
        """Stop, whatever is active (a stop is never refused while the worker runs)."""
        reply = self._link.request(sm.Stop())
        # The robot is stopped: the reply must neither wait behind another program's
        # database lock nor read as failed; the pump writes the entry if this cannot.
        self._log("robot.stop_requested", {"user": who.name}, who, self.active, fast=True)
        return dict(reply.data.get("session", {}))

    def abort(self, treatment_id: int, who: Principal, reason: str) -> dict[str, Any]:
        """Stop the robot (if this session is on it) and end the session as aborted."""
        with self._mutex:
            summary: dict[str, Any] = {}
            if self._active == treatment_id:
                summary = dict(self._link.request(sm.Stop()).data.get("session", {}))
            self._close(treatment_id, "aborted", who, reason)
            return summary

    # ------------------------------------------------------------------ events

    def _close(self, treatment_id: int, outcome: str, who: Principal | None, reason: str) -> None:
        """End the session: its recording first (the recorder writes in its own transaction),
        then its row and the log; unbind it from the worker.

        Raises:
            NotFound, Conflict: unknown, or ended already.
        """
        last = None
        if self._active == treatment_id and self._recording:
            last = self._recorder.end() - 1
            self._recording = False
        if self._active == treatment_id:
            self._active = None
            with contextlib.suppress(CoilPilotError):  # leave the worker ready for the next
                self._link.send(sm.Reset())
        with Session(self._engine) as db:
            treatment = self._treatment(db, treatment_id)
            if treatment.ended_at is not None:
                raise Conflict(f"session {treatment_id} has ended already")
            if last is not None:
                treatment.last_seq = last
            treatment.outcome = outcome
            treatment.ended_at = utc_now()
            db.add(treatment)
            append_event(
                db,
                kind="session.ended",
                payload={
                    "outcome": outcome,
                    "reason": reason,
                    "last_seq": treatment.last_seq,
                    "t_s": self._robot_time(),
                },
                user_id=None if who is None else who.user_id,
                treatment_id=treatment_id,
            )
            db.commit()

    def _pump(self) -> None:
        while not self._stop.wait(0.05):
            try:
                self._backlog.flush()
                self._follow()
                self._guard_approach()
            except Exception:  # the log must keep up; a failure is retried next time
                _log.exception("session event pump failed; retrying")

    def _guard_approach(self) -> None:
        """Hold an approach that no console watches: the lock holder's heartbeat went silent
        (browser closed, network lost) or nobody holds the lock (module docstring)."""
        if self._active is None or self._link.session.get("state") != APPROACHING:
            return
        why = self.lock.silence()
        if why is None:
            return
        with self._mutex:
            treatment_id = self.active  # (re-read under the mutex: it may have ended)
            if treatment_id is None:
                return
            try:
                self._link.request(sm.Hold(reason=f"no console watches: {why}"))
            except CoilPilotError as exc:  # the state moved on meanwhile (contact, a trip)
                _log.warning("could not hold the unwatched approach: %s", exc)
                return
            _log.warning("approach of session %d held: %s", treatment_id, why)
            self._log("session.held_unwatched", {"reason": why}, None, treatment_id)

    def _follow(self) -> None:
        """Log the worker's new events in one transaction; the position moves on only once
        it is committed, so a failed write (the database locked or its disk full) is
        retried with the same events on the next pump cycle instead of losing them."""
        events, next_seq = self._link.events_since(self._event_seq)
        lost = (events[0][0] if events else next_seq) - self._event_seq
        if not events and not lost:
            return
        with self._mutex:
            done: tuple[int, str, str] | None = None
            with Session(self._engine) as db:
                if lost:  # the link's bounded history moved on before they were logged
                    _log.error("session event pump: %d worker events lost before logging", lost)
                    append_event(
                        db,
                        kind="worker.events_lost",
                        payload={"count": lost, "from_seq": self._event_seq},
                        treatment_id=self._active,
                    )
                for _, event in events:
                    done = self._record(db, event) or done
                db.commit()
            self._event_seq = next_seq
            if done is not None:
                self._close(*done[:2], None, done[2])

    def _record(self, db: Session, event: WorkerEvent) -> tuple[int, str, str] | None:
        """Log one event; returns (id, outcome, reason) when it ended the active session."""
        active = self._active
        kind = _ALWAYS_EVENTS.get(event.kind)
        if kind is None and active is not None:
            kind = _STATE_EVENTS.get(event.kind)
        if kind is None:
            return None
        append_event(db, kind=kind, payload=_payload(event), treatment_id=active)
        if event.kind is not EventKind.SESSION or active is None:
            return None
        treatment = db.get(TreatmentSession, active)
        if treatment is None:
            return None
        state = str(event.data.get("state", ""))
        treatment.state = state
        entry = {
            "t_utc": datetime.now(UTC).isoformat(),
            "t_s": event.t_s,
            "state": state,
            "cause": event.data.get("cause"),
        }
        if event.data.get("held_because"):
            entry["held_because"] = event.data["held_because"]
        treatment.state_history = [*treatment.state_history, entry]
        db.add(treatment)
        if state == sm.SessionState.DONE.value and self._recording:
            cause = event.data.get("cause")
            outcome = "completed" if not cause else "retracted"
            return active, outcome, str(cause or "treatment complete")
        return None
