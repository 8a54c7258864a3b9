"""Registrations (digitized landmarks -> head model) and targets on them.

* ``POST /api/v1/registrations`` (admin, operator): landmarks in the head-marker frame [m]
  (nasion, lpa, rpa, forehead required; inion, vertex optional), scalp points, the head-model
  method; the server fits the head (control.navigation), and stores the head frame, the
  FRE (the RMS radial residual of the fit) and the predicted TRE at F3 for the given FLE.
* ``POST /api/v1/registrations/digitize`` (admin, operator): the stylus tip on one point, read
  by the worker from the tracker (on the twin, a simulated hand holds the stylus there).
* ``GET /api/v1/registrations`` (``subject_id`` filters), ``GET /api/v1/registrations/{id}``.
* ``POST /api/v1/targets`` (admin, operator, integration): a 10-20 position, Beam F3 (the
  subject's tape measures, or measured on the fitted head), or a manual point; a target made by
  an operator or admin is confirmed by them, one made by an integration waits for an
  operator's ``POST /api/v1/targets/{id}/confirm`` before any session can use it.
* ``GET /api/v1/targets`` (``subject_id``, ``registration_id`` filter), ``GET .../{id}``.
* ``GET /api/v1/ten-twenty`` (every role): the 10-20 names ``POST /api/v1/targets`` takes
  (control.tentwenty's, in its order), what each is and how it is constructed, and the old
  aliases accepted.

Every change goes to the hash-chained event log with the user.
"""

from __future__ import annotations

import itertools
import logging
import math
from typing import Any, Literal

import numpy as np
from fastapi import APIRouter, Request, status
from pydantic import BaseModel, Field, field_validator
from sqlmodel import Session, col, select

from control import ipc, navigation
from control.errors import InvalidInput
from control.landmarks import Landmarks
from control.link import WorkerLink
from control.registration import predicted_tre
from control.tentwenty import ALIASES, TEN_TWENTY_NAMES
from server.api.params import Operator, RowId, RowIdField, RowIdQuery, Writer
from server.auth import CurrentPrincipal
from server.db.events import append_event
from server.db.models import (
    Calibration,
    CalibrationStatus,
    Registration,
    Role,
    Subject,
    Target,
    TargetMethod,
    utc_now,
)
from server.installation import Installation
from server.treatments import Conflict, NotFound, head_model_of

router = APIRouter(prefix="/api/v1", tags=["navigation"])

POINT_LIMIT_M = 5.0
"""Coordinates in the head-marker frame beyond this [m] cannot be a head: refused."""
_log = logging.getLogger("uvicorn.error")
_DIGITIZE_IDS = itertools.count(1)
REQUIRED = ("nasion", "lpa", "rpa", "forehead")
OPTIONAL = ("inion", "vertex")


def _point(value: list[float], name: str) -> list[float]:
    if len(value) != 3:
        raise ValueError(f"{name} must be [x, y, z] in metres, got {len(value)} numbers")
    for number in value:
        if not (math.isfinite(number) and abs(number) <= POINT_LIMIT_M):
            raise ValueError(
                f"{name} coordinates must be finite and within ±{POINT_LIMIT_M:g} m, got {number!r}"
            )
    return [float(v) for v in value]


class NewRegistration(BaseModel):
    """Digitized landmarks of a subject in the head-marker frame [m]."""

    subject_id: RowIdField
    landmarks: dict[str, list[float]] = Field(
        examples=[
            {
                "nasion": [0.0, 0.1, 0.0],
                "lpa": [-0.075, 0.0, -0.02],
                "rpa": [0.075, 0.0, -0.02],
                "forehead": [0.0, 0.095, 0.04],
            }
        ]
    )
    scalp_points: list[list[float]] = Field(default_factory=list, max_length=2000)
    method: Literal["ellipsoid", "sphere", "ear-midpoint"] = "ellipsoid"
    fle_m: float = Field(default=0.0005, gt=0.0, le=0.01, examples=[0.0005])

    @field_validator("landmarks")
    @classmethod
    def _landmarks(cls, value: dict[str, list[float]]) -> dict[str, list[float]]:
        allowed = REQUIRED + OPTIONAL
        unknown = sorted(set(value) - set(allowed))
        if unknown:
            raise ValueError(f"unknown landmarks {unknown}; allowed: {', '.join(allowed)}")
        missing = [name for name in REQUIRED if name not in value]
        if missing:
            raise ValueError(f"missing landmarks {missing}; required: {', '.join(REQUIRED)}")
        return {name: _point(point, name) for name, point in value.items()}

    @field_validator("scalp_points")
    @classmethod
    def _scalp(cls, value: list[list[float]]) -> list[list[float]]:
        return [_point(point, f"scalp_points[{i}]") for i, point in enumerate(value)]


def registration_view(row: Registration) -> dict[str, Any]:
    """A stored registration, JSON-ready."""
    return {
        "id": row.id,
        "subject_id": row.subject_id,
        "method": row.method,
        "landmarks": row.landmarks,
        "scalp_points": row.scalp_points,
        "T_marker_head": row.T_marker_head,
        "fre_m": row.fre_m,
        "fle_m": row.fle_m,
        "predicted_tre_m": row.predicted_tre_m,
        "created_at": row.created_at.isoformat(),
        "created_by": row.created_by,
    }


def _subject(db: Session, subject_id: int) -> Subject:
    subject = db.get(Subject, subject_id)
    if subject is None:
        raise NotFound(f"no subject with id {subject_id}")
    return subject


@router.post("/registrations", status_code=status.HTTP_201_CREATED)
def create_registration(body: NewRegistration, request: Request, user: Operator) -> dict[str, Any]:
    """Fit the head to the landmarks and store the registration (400 for an implausible set)."""
    named = {name: np.array(point) for name, point in body.landmarks.items()}
    landmarks = Landmarks(
        nasion=named["nasion"],
        lpa=named["lpa"],
        rpa=named["rpa"],
        forehead=named["forehead"],
        inion=named.get("inion"),
        vertex=named.get("vertex"),
        scalp_points=np.array(body.scalp_points, dtype=float).reshape(-1, 3),
    )
    model = navigation.head_model(landmarks, body.method)
    _, points = landmarks.labelled_points()
    f3 = navigation.ten_twenty_target(model, "F3").point
    tre = predicted_tre(points, f3, body.fle_m)
    with Session(request.app.state.engine) as db:
        _subject(db, body.subject_id)
        row = Registration(
            subject_id=body.subject_id,
            method=body.method,
            landmarks=body.landmarks,
            scalp_points=body.scalp_points,
            T_marker_head=model.T_marker_head.tolist(),
            fre_m=float(model.fit_rms),
            fle_m=body.fle_m,
            predicted_tre_m=float(tre),
            created_by=user.user_id,
        )
        db.add(row)
        db.flush()
        append_event(
            db,
            kind="registration.created",
            payload={
                "registration_id": row.id,
                "subject_id": body.subject_id,
                "points": int(points.shape[0]),
                "fre_m": row.fre_m,
                "predicted_tre_m": row.predicted_tre_m,
            },
            user_id=user.user_id,
        )
        db.commit()
        db.refresh(row)
    request.app.state.digitized = {}  # the next digitization starts a new set
    return registration_view(row)


class DigitizeRequest(BaseModel):
    """A landmark (or a scalp point) to read with the stylus."""

    point: Literal["nasion", "lpa", "rpa", "forehead", "inion", "vertex", "scalp"] = Field(
        examples=["nasion"]
    )
    frames: int = Field(default=10, ge=1, le=120, description="tracker frames combined")


DIGITIZE_TIMEOUT_S = 5.0


def _show_digitized(request: Request, point: str, position: list[float]) -> None:
    """Let the 3D view show every point digitized since the last registration (placed with
    the accepted calibration, if there is one). The view never fails a digitization."""
    state = request.app.state
    points: dict[str, list[float]] = getattr(state, "digitized", {})
    name = point
    if point == "scalp":
        name = f"scalp{sum(1 for key in points if key.startswith('scalp'))}"
    points[name] = position
    state.digitized = points
    scene = getattr(state, "scene", None)
    if scene is None:
        return
    try:
        with Session(state.engine) as db:
            accepted = db.exec(
                select(Calibration)
                .where(Calibration.status == CalibrationStatus.ACCEPTED.value)
                .order_by(col(Calibration.id).desc())
            ).first()
        if accepted is not None:
            scene.set_calibration(np.array(accepted.matrices["T_base_cam"], dtype=float))
        scene.show_digitized(np.array(list(points.values()), dtype=float))
    except Exception:
        _log.exception("3D view: could not show the digitized points")


@router.post("/registrations/digitize")
def digitize(body: DigitizeRequest, request: Request, user: Operator) -> dict[str, Any]:
    """Read the stylus tip on a point in the head-marker frame [m] (the robot does not move).

    Hold the stylus still on the point; the worker combines ``frames`` tracker frames showing
    both the stylus and the headband (409 with the reason when the tools are not seen or the
    stylus moved). Collect the points, then ``POST /api/v1/registrations``.
    """
    link: WorkerLink = request.app.state.link
    where: Installation = request.app.state.installation
    request_id = next(_DIGITIZE_IDS)
    since = link.events_since(0)[1]
    link.request(
        ipc.Digitize(
            request_id,
            body.point,
            (float(where.tip_stylus[0]), float(where.tip_stylus[1]), float(where.tip_stylus[2])),
            stylus_tool=where.stylus_tool,
            head_tool=where.head_tool,
            frames=body.frames,
            timeout_s=DIGITIZE_TIMEOUT_S,
        )
    )
    event = link.wait_for(
        ipc.EventKind.DIGITIZED,
        DIGITIZE_TIMEOUT_S + 2.0,
        since=since,
        data={"request_id": request_id},
    )
    if event is None:
        raise Conflict(f"the worker did not answer the digitization of {body.point}")
    if not event.data.get("ok"):
        raise Conflict(str(event.data.get("error") or event.message))
    _show_digitized(request, body.point, list(event.data["position_marker"]))
    return {
        "point": body.point,
        "position_marker": event.data["position_marker"],
        "spread_m": event.data["spread_m"],
        "frames": event.data["frames"],
    }


@router.get("/registrations")
def list_registrations(
    request: Request,
    user: CurrentPrincipal,
    subject_id: RowIdQuery = None,
) -> list[dict[str, Any]]:
    """Registrations, newest first."""
    with Session(request.app.state.engine) as db:
        query = select(Registration).order_by(col(Registration.id).desc())
        if subject_id is not None:
            query = query.where(Registration.subject_id == subject_id)
        return [registration_view(r) for r in db.exec(query)]


@router.get("/registrations/{registration_id}")
def get_registration(
    registration_id: RowId, request: Request, user: CurrentPrincipal
) -> dict[str, Any]:
    """One registration, or 404."""
    with Session(request.app.state.engine) as db:
        row = db.get(Registration, registration_id)
        if row is None:
            raise NotFound(f"no registration with id {registration_id}")
        return registration_view(row)


class NewTarget(BaseModel):
    """A target on a registration: ``method`` says which fields are used."""

    registration_id: RowIdField
    method: Literal["10-20", "beam-f3", "manual"] = Field(examples=["10-20"])
    position: str | None = Field(
        default=None, description="10-20 position name (method 10-20)", examples=["F3"]
    )
    point: list[float] | None = Field(
        default=None, description="manual target point, head-marker frame [m] (method manual)"
    )
    project: bool = Field(default=True, description="manual: move the point onto the head")
    tape_measures: bool = Field(
        default=True,
        description="beam-f3: use the subject's nasion_inion_m, tragus_tragus_m and "
        "circumference_m when all three are recorded (else measure on the fitted head)",
    )
    label: str = Field(default="", max_length=64)

    @field_validator("point")
    @classmethod
    def _check_point(cls, value: list[float] | None) -> list[float] | None:
        return None if value is None else _point(value, "point")


def target_view(row: Target) -> dict[str, Any]:
    """A stored target, JSON-ready."""
    return {
        "id": row.id,
        "subject_id": row.subject_id,
        "registration_id": row.registration_id,
        "label": row.label,
        "method": row.method,
        "inputs": row.inputs,
        "T_marker_target": row.T_marker_target,
        "predicted_tre_m": row.predicted_tre_m,
        "created_at": row.created_at.isoformat(),
        "created_by": row.created_by,
        "confirmed_by": row.confirmed_by,
        "confirmed_at": None if row.confirmed_at is None else row.confirmed_at.isoformat(),
        "confirmed": row.confirmed_by is not None,
    }


_TAPE = ("tragus_tragus_m", "nasion_inion_m", "circumference_m")


def _compute_target(
    body: NewTarget, model: navigation.HeadModel, subject: Subject
) -> navigation.Target:
    if body.method == "10-20":
        if body.position is None:
            raise InvalidInput(f"method 10-20 needs position, one of {', '.join(TEN_TWENTY_NAMES)}")
        return navigation.ten_twenty_target(model, body.position)
    if body.method == "manual":
        if body.point is None:
            raise InvalidInput("method manual needs point [x, y, z] in the head-marker frame [m]")
        return navigation.manual_target(model, np.array(body.point), project=body.project)
    measured = subject.head_measurements
    if body.tape_measures and all(name in measured for name in _TAPE):
        tt, ni, hc = (float(measured[name]) for name in _TAPE)
        return navigation.beam_f3_target(model, tt=tt, ni=ni, hc=hc)
    return navigation.beam_f3_target(model)


def _plain(value: Any) -> Any:
    """The inputs of a target as JSON (numpy arrays and tuples to lists)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


_MIDLINE = "of the midline arc, nasion to inion over the vertex"
_PREAURICULAR = "of the preauricular arc, left to right preauricular point over Cz"
_LEFT = "of the left half of the 10 % circumference (Fpz, T7, Oz), from Fpz"
_RIGHT = "of the right half of the 10 % circumference (Fpz, T8, Oz), from Fpz"
_F_ROW = "on the F row (the arc through F7, Fz, F8)"
_P_ROW = "on the P row (the arc through P7, Pz, P8)"
_TEN_TWENTY: dict[str, tuple[str, str]] = {
    "Fpz": ("frontopolar, midline", f"10 % {_MIDLINE}"),
    "Fz": ("frontal, midline", f"30 % {_MIDLINE}"),
    "Cz": ("central, midline: the vertex", f"50 % {_MIDLINE}"),
    "Pz": ("parietal, midline", f"70 % {_MIDLINE}"),
    "Oz": ("occipital, midline", f"90 % {_MIDLINE}"),
    "T7": ("temporal, left (old name T3)", f"10 % {_PREAURICULAR}"),
    "C3": ("central, left (over the left motor cortex)", f"30 % {_PREAURICULAR}"),
    "C4": ("central, right (over the right motor cortex)", f"70 % {_PREAURICULAR}"),
    "T8": ("temporal, right (old name T4)", f"90 % {_PREAURICULAR}"),
    "Fp1": ("frontopolar, left", f"10 % {_LEFT}"),
    "F7": ("inferior frontal, left", f"30 % {_LEFT}"),
    "P7": ("posterior temporal, left (old name T5)", f"70 % {_LEFT}"),
    "O1": ("occipital, left", f"90 % {_LEFT}"),
    "Fp2": ("frontopolar, right", f"10 % {_RIGHT}"),
    "F8": ("inferior frontal, right", f"30 % {_RIGHT}"),
    "P8": ("posterior temporal, right (old name T6)", f"70 % {_RIGHT}"),
    "O2": ("occipital, right", f"90 % {_RIGHT}"),
    "F3": ("frontal, left (the usual scalp mark of the left dorsolateral prefrontal cortex)",
           f"midway between F7 and Fz {_F_ROW}"),
    "F4": ("frontal, right (the right dorsolateral prefrontal mark)",
           f"midway between Fz and F8 {_F_ROW}"),
    "P3": ("parietal, left", f"midway between P7 and Pz {_P_ROW}"),
    "P4": ("parietal, right", f"midway between Pz and P8 {_P_ROW}"),
}  # fmt: skip
"""Per name of control.tentwenty.TEN_TWENTY_NAMES: where it is, and its construction there
(control.tentwenty's module docstring; every arc a plane section of the fitted surface)."""


def ten_twenty_view() -> dict[str, Any]:
    """The 10-20 positions the server computes, in control.tentwenty's order."""
    return {
        "positions": [
            {"name": name, "what": _TEN_TWENTY[name][0], "construction": _TEN_TWENTY[name][1]}
            for name in TEN_TWENTY_NAMES
        ],
        "aliases": dict(ALIASES),
        "default": "F3",
        "arcs": "every arc is a plane section of the fitted head surface, measured along it",
    }


@router.get(
    "/ten-twenty",
    responses={
        200: {
            "content": {
                "application/json": {
                    "example": {
                        "positions": [
                            {
                                "name": "F3",
                                "what": "frontal, left (the usual scalp mark of the left "
                                "dorsolateral prefrontal cortex)",
                                "construction": "midway between F7 and Fz on the F row (the "
                                "arc through F7, Fz, F8)",
                            }
                        ],
                        "aliases": {"T3": "T7"},
                        "default": "F3",
                    }
                }
            }
        }
    },
)
def get_ten_twenty(user: CurrentPrincipal) -> dict[str, Any]:
    """The 10-20 names a target may use (control.tentwenty), what each is and how it is
    constructed on the fitted head, and the old names accepted as aliases."""
    return ten_twenty_view()


@router.post("/targets", status_code=status.HTTP_201_CREATED)
def create_target(body: NewTarget, request: Request, user: Writer) -> dict[str, Any]:
    """Compute and store a target; confirmed by its creator unless that is an integration."""
    with Session(request.app.state.engine) as db:
        registration = db.get(Registration, body.registration_id)
        if registration is None:
            raise NotFound(f"no registration with id {body.registration_id}")
        subject = _subject(db, registration.subject_id)
        model = head_model_of(registration)
        target = _compute_target(body, model, subject)
        pose = navigation.target_pose(target, model)
        fiducials = model.landmarks.labelled_points()[1]
        tre = None
        if registration.fle_m is not None:
            tre = float(predicted_tre(fiducials, target.point, registration.fle_m))
        confirm = user.role is not Role.INTEGRATION
        row = Target(
            subject_id=registration.subject_id,
            registration_id=registration.id,
            label=body.label or (body.position or body.method),
            method=TargetMethod(body.method).value,
            inputs=_plain(dict(target.inputs)),
            T_marker_target=pose.tolist(),
            predicted_tre_m=tre,
            created_by=user.user_id,
            confirmed_by=user.user_id if confirm else None,
            confirmed_at=utc_now() if confirm else None,
        )
        db.add(row)
        db.flush()
        append_event(
            db,
            kind="target.created",
            payload={
                "target_id": row.id,
                "registration_id": registration.id,
                "method": row.method,
                "label": row.label,
                "confirmed": confirm,
            },
            user_id=user.user_id,
        )
        db.commit()
        db.refresh(row)
        return target_view(row)


@router.post("/targets/{target_id}/confirm")
def confirm_target(target_id: RowId, request: Request, user: Operator) -> dict[str, Any]:
    """An operator confirms a target (needed before a session may use it)."""
    with Session(request.app.state.engine) as db:
        row = db.get(Target, target_id)
        if row is None:
            raise NotFound(f"no target with id {target_id}")
        if row.confirmed_by is None:
            row.confirmed_by, row.confirmed_at = user.user_id, utc_now()
            db.add(row)
            append_event(
                db,
                kind="target.confirmed",
                payload={"target_id": target_id},
                user_id=user.user_id,
            )
            db.commit()
            db.refresh(row)
        return target_view(row)


@router.get("/targets")
def list_targets(
    request: Request,
    user: CurrentPrincipal,
    subject_id: RowIdQuery = None,
    registration_id: RowIdQuery = None,
) -> list[dict[str, Any]]:
    """Targets, newest first."""
    with Session(request.app.state.engine) as db:
        query = select(Target).order_by(col(Target.id).desc())
        if subject_id is not None:
            query = query.where(Target.subject_id == subject_id)
        if registration_id is not None:
            query = query.where(Target.registration_id == registration_id)
        return [target_view(t) for t in db.exec(query)]


@router.get("/targets/{target_id}")
def get_target(target_id: RowId, request: Request, user: CurrentPrincipal) -> dict[str, Any]:
    """One target, or 404."""
    with Session(request.app.state.engine) as db:
        row = db.get(Target, target_id)
        if row is None:
            raise NotFound(f"no target with id {target_id}")
        return target_view(row)
