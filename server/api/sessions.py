"""Treatment sessions, the control lock, and robot and tracker status.

Records (server.db.models.TreatmentSession):

* ``POST /api/v1/sessions`` (admin, operator, integration): a session for a subject, with the
  calibration, registration and target if already known;
* ``PATCH /api/v1/sessions/{id}`` (admin, operator): choose them or change the notes;
* ``GET /api/v1/sessions`` (filters: subject, outcome, created after/before), ``GET .../{id}``.

Motion (admin, operator; never integration or reviewer), through server.treatments:

* ``POST .../{id}/plan`` → the preview (path, duration, clearance from the keep-out sphere);
* ``POST .../{id}/confirm`` with the previewed ``plan_id`` → the approach starts;
* ``POST .../{id}/hold|resume|retract|finish|cancel|reset|stop`` and ``.../abort``;
* ``GET /api/v1/control``, ``POST|DELETE /api/v1/control/lock``, ``POST
  /api/v1/control/heartbeat``, ``POST /api/v1/control/stop`` (stop whatever moves).

Plan, confirm and resume need the control lock with a fresh heartbeat (server.control_lock).
Errors: 409 for a command the session's state does not allow (the message lists what is
allowed), or when another operator holds the lock; 503 when the worker cannot take it.
"""

from __future__ import annotations

from dataclasses import asdict
from datetime import datetime
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request, status
from pydantic import BaseModel, Field
from sqlmodel import Session, col, select

from control import session as sm
from control.link import WorkerLink
from control.telemetry import Flag
from server.api.params import Operator, RowId, RowIdField, RowIdQuery, Writer
from server.auth import CurrentPrincipal
from server.control_lock import ControlLock
from server.db.events import append_event
from server.db.models import Calibration, Registration, Subject, Target, TreatmentSession
from server.live import json_safe, row_message
from server.treatments import Conflict, NotFound, TreatmentRunner

router = APIRouter(prefix="/api/v1", tags=["sessions"])


def session_view(row: TreatmentSession) -> dict[str, Any]:
    """A stored treatment session, JSON-ready."""
    return {
        "id": row.id,
        "subject_id": row.subject_id,
        "calibration_id": row.calibration_id,
        "registration_id": row.registration_id,
        "target_id": row.target_id,
        "operator_id": row.operator_id,
        "state": row.state,
        "state_history": row.state_history,
        "outcome": row.outcome,
        "notes": row.notes,
        "created_at": row.created_at.isoformat(),
        "started_at": None if row.started_at is None else row.started_at.isoformat(),
        "ended_at": None if row.ended_at is None else row.ended_at.isoformat(),
        "interrupted": row.interrupted,
        "first_seq": row.first_seq,
        "last_seq": row.last_seq,
    }


class SessionChoice(BaseModel):
    """What a session uses (any may be chosen later)."""

    calibration_id: RowIdField | None = None
    registration_id: RowIdField | None = None
    target_id: RowIdField | None = None
    notes: str | None = Field(default=None, max_length=4000)


class NewSession(SessionChoice):
    """A treatment session for a subject."""

    subject_id: RowIdField


def _check_choice(db: Session, subject_id: int, body: SessionChoice) -> None:
    if body.calibration_id is not None and db.get(Calibration, body.calibration_id) is None:
        raise NotFound(f"no calibration with id {body.calibration_id}")
    if body.registration_id is not None:
        registration = db.get(Registration, body.registration_id)
        if registration is None:
            raise NotFound(f"no registration with id {body.registration_id}")
        if registration.subject_id != subject_id:
            raise Conflict(f"registration {body.registration_id} is of another subject")
    if body.target_id is not None:
        target = db.get(Target, body.target_id)
        if target is None:
            raise NotFound(f"no target with id {body.target_id}")
        if target.subject_id != subject_id:
            raise Conflict(f"target {body.target_id} is of another subject")


def _runner(request: Request) -> TreatmentRunner:
    runner: TreatmentRunner = request.app.state.treatments
    return runner


@router.post("/sessions", status_code=status.HTTP_201_CREATED)
def create_session(body: NewSession, request: Request, user: Writer) -> dict[str, Any]:
    """A new treatment session (state idle until planned)."""
    with Session(request.app.state.engine) as db:
        if db.get(Subject, body.subject_id) is None:
            raise NotFound(f"no subject with id {body.subject_id}")
        _check_choice(db, body.subject_id, body)
        row = TreatmentSession(
            subject_id=body.subject_id,
            calibration_id=body.calibration_id,
            registration_id=body.registration_id,
            target_id=body.target_id,
            operator_id=user.user_id,
            notes=body.notes or "",
        )
        db.add(row)
        db.flush()
        append_event(
            db,
            kind="session.created",
            payload={"subject_id": body.subject_id},
            user_id=user.user_id,
            treatment_id=row.id,
        )
        db.commit()
        db.refresh(row)
        return session_view(row)


@router.patch("/sessions/{session_id}")
def change_session(
    session_id: RowId, body: SessionChoice, request: Request, user: Operator
) -> dict[str, Any]:
    """Choose the calibration, registration or target (not while on the robot)."""
    if _runner(request).active == session_id:
        raise Conflict(f"session {session_id} is on the robot: finish or abort it first")
    with Session(request.app.state.engine) as db:
        row = db.get(TreatmentSession, session_id)
        if row is None:
            raise NotFound(f"no session with id {session_id}")
        if row.ended_at is not None or row.interrupted:
            raise Conflict(f"session {session_id} has ended ({row.outcome})")
        _check_choice(db, row.subject_id, body)
        changed = body.model_dump(exclude_none=True)
        for name, value in changed.items():
            setattr(row, name, value)
        db.add(row)
        append_event(
            db, kind="session.changed", payload=changed, user_id=user.user_id,
            treatment_id=session_id,
        )  # fmt: skip
        db.commit()
        db.refresh(row)
        return session_view(row)


@router.get("/sessions")
def list_sessions(
    request: Request,
    user: CurrentPrincipal,
    subject_id: RowIdQuery = None,
    outcome: Annotated[str | None, Query(max_length=32)] = None,
    created_after: datetime | None = None,
    created_before: datetime | None = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 200,
) -> list[dict[str, Any]]:
    """Sessions, newest first."""
    with Session(request.app.state.engine) as db:
        query = select(TreatmentSession).order_by(col(TreatmentSession.id).desc()).limit(limit)
        if subject_id is not None:
            query = query.where(TreatmentSession.subject_id == subject_id)
        if outcome is not None:
            query = query.where(TreatmentSession.outcome == outcome)
        if created_after is not None:
            query = query.where(col(TreatmentSession.created_at) >= created_after)
        if created_before is not None:
            query = query.where(col(TreatmentSession.created_at) < created_before)
        return [session_view(s) for s in db.exec(query)]


@router.get("/sessions/{session_id}")
def get_session(session_id: RowId, request: Request, user: CurrentPrincipal) -> dict[str, Any]:
    """One session, or 404."""
    with Session(request.app.state.engine) as db:
        row = db.get(TreatmentSession, session_id)
        if row is None:
            raise NotFound(f"no session with id {session_id}")
        view = session_view(row)
    view["active"] = _runner(request).active == session_id
    return view


class PlanRequest(BaseModel):
    """Plan from the robot's present pose."""

    start_in_contact: bool = Field(
        default=False, description="the coil already rests on the head: begin at phase 4"
    )


@router.post("/sessions/{session_id}/plan")
def plan(
    session_id: RowId, request: Request, user: Operator, body: PlanRequest | None = None
) -> dict[str, Any]:
    """Bind the session to the robot and get the plan's preview (confirm it next)."""
    choice = body or PlanRequest()
    return _runner(request).plan(session_id, user, start_in_contact=choice.start_in_contact)


class ConfirmRequest(BaseModel):
    """The preview the operator saw."""

    plan_id: RowIdField


@router.post("/sessions/{session_id}/confirm")
def confirm(
    session_id: RowId, body: ConfirmRequest, request: Request, user: Operator
) -> dict[str, Any]:
    """Confirm the previewed plan: the robot starts its approach."""
    return _runner(request).confirm(session_id, user, body.plan_id)


_COMMANDS: dict[str, type[sm.Event]] = {
    "hold": sm.Hold,
    "resume": sm.Resume,
    "retract": sm.Retract,
    "finish": sm.Finish,
    "cancel": sm.Cancel,
    "reset": sm.Reset,
    "stop": sm.Stop,
}


def _command_route(name: str, kind: type[sm.Event]) -> None:
    def send(session_id: RowId, request: Request, user: Operator) -> dict[str, Any]:
        return _runner(request).command(session_id, user, kind())

    send.__name__ = f"session_{name}"
    send.__doc__ = f"Send {kind.__name__} to the session on the robot: {kind.__doc__}"
    router.add_api_route(f"/sessions/{{session_id}}/{name}", send, methods=["POST"])


for _name, _kind in _COMMANDS.items():
    _command_route(_name, _kind)


class AbortRequest(BaseModel):
    """Why the session is aborted (logged)."""

    reason: str = Field(default="aborted by the operator", max_length=500)


@router.post("/sessions/{session_id}/abort")
def abort(
    session_id: RowId, request: Request, user: Operator, body: AbortRequest | None = None
) -> dict[str, Any]:
    """Stop the robot (if this session is on it) and end the session as aborted."""
    reason = (body or AbortRequest()).reason
    return _runner(request).abort(session_id, user, reason)


# ---------------------------------------------------------------------- control


def _lock(request: Request) -> ControlLock:
    lock: ControlLock = request.app.state.control_lock
    return lock


@router.get("/control")
def control_status(request: Request, user: CurrentPrincipal) -> dict[str, Any]:
    """Who holds the control lock, which session is on the robot, the worker's session."""
    link: WorkerLink = request.app.state.link
    return {
        "lock": _lock(request).status(),
        "active_session_id": _runner(request).active,
        "worker_session": link.session,
    }


class LockRequest(BaseModel):
    """Take the control lock."""

    take_over: bool = Field(default=False, description="admins only: take it from its holder")


@router.post("/control/lock")
def take_lock(request: Request, user: Operator, body: LockRequest | None = None) -> dict[str, Any]:
    """Take the control lock (409 when another operator holds it)."""
    holder, previous = _lock(request).acquire(user, take_over=(body or LockRequest()).take_over)
    if previous is None or previous.user_id != holder.user_id:
        with Session(request.app.state.engine) as db:
            payload: dict[str, Any] = {"holder": holder.name}
            if previous is not None:
                payload["taken_from"] = previous.name
            append_event(db, kind="control.lock", payload=payload, user_id=user.user_id)
            db.commit()
    return _lock(request).status()


@router.delete("/control/lock")
def release_lock(request: Request, user: Operator) -> dict[str, Any]:
    """Give the control lock up."""
    if _lock(request).release(user):
        with Session(request.app.state.engine) as db:
            append_event(db, kind="control.unlock", payload={}, user_id=user.user_id)
            db.commit()
    return _lock(request).status()


@router.post("/control/heartbeat")
def heartbeat(request: Request, user: Operator) -> dict[str, Any]:
    """The holder's console is alive (send every 0.25-0.5 s)."""
    _lock(request).heartbeat(user)
    return _lock(request).status()


@router.post("/control/stop")
def stop_everything(request: Request, user: Operator) -> dict[str, Any]:
    """Stop the robot now, whatever session is on it (no lock needed)."""
    return _runner(request).stop_robot(user)


# ---------------------------------------------------------------------- status


def _latest(request: Request) -> dict[str, Any] | None:
    link: WorkerLink = request.app.state.link
    row = link.latest_telemetry()
    return None if row is None else row_message(row[0])


@router.get("/robot")
def robot_status(request: Request, user: CurrentPrincipal) -> dict[str, Any]:
    """The robot: its backend, whether it can move, its TCP pose and wrench (latest cycle)."""
    message = _latest(request)
    link: WorkerLink = request.app.state.link
    health = link.health()
    flags = [] if message is None else message["flags"]
    view: dict[str, Any] = json_safe(
        {
            "backend": request.app.state.robot,
            "worker_alive": health.alive,
            "can_move": Flag.ROBOT_CAN_MOVE.name in flags,
            "tcp_pose": None if message is None else message["tcp_pose"],
            "wrench_meas": None if message is None else message["wrench_meas"],
            "t_s": None if message is None else message["t_s"],
        }
    )
    return view


@router.get("/tracker")
def tracker_status(request: Request, user: CurrentPrincipal) -> dict[str, Any]:
    """The tracker: its backend, frame number, freshness and which markers are seen."""
    message = _latest(request)
    flags = [] if message is None else message["flags"]
    head = None if message is None else message["head_marker"]
    return {
        "backend": request.app.state.settings.tracker,
        "frame": None if message is None else message["tracker_frame"],
        "fresh": Flag.TRACKING_FRESH.name in flags,
        "coil_visible": Flag.COIL_VISIBLE.name in flags,
        "head_visible": Flag.HEAD_VISIBLE.name in flags,
        "head_marker": head,
        "installation": request.app.state.installation.as_json(),
    }


@router.get("/safety/limits")
def safety_limits(request: Request, user: CurrentPrincipal) -> dict[str, Any]:
    """The safety limits the controller applies (control.safety.limits; SAFETY.md), SI units
    with the unit in each name; they can only be tighter than SAFETY.md's defaults."""
    runner = _runner(request)
    return {name: value for name, value in asdict(runner.limits).items()}
