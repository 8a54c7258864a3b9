"""Subjects: the people treated, under pseudonymous codes (no names, no birth dates).

* ``POST /api/v1/subjects`` (admin, operator, integration): code, head measurements [m] (for
  Beam F3: ``nasion_inion_m``, ``tragus_tragus_m``, ``circumference_m``), notes;
* ``GET /api/v1/subjects`` (every role; ``code_prefix`` filters), ``GET /api/v1/subjects/{id}``;
* ``PATCH /api/v1/subjects/{id}`` (admin, operator): measurements and notes.

Every change is appended to the hash-chained event log with the user (server.db.events).
"""

from __future__ import annotations

import math
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, Request, status
from pydantic import BaseModel, Field, field_validator
from sqlalchemy.exc import IntegrityError
from sqlmodel import Session, col, select

from control.errors import InvalidInput
from server.api.params import Operator, RowId, Writer
from server.auth import CurrentPrincipal
from server.db.events import append_event
from server.db.models import Subject

router = APIRouter(prefix="/api/v1/subjects", tags=["subjects"])

CODE_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_-]{0,31}$"
MEASUREMENT_RANGE_M = (0.05, 1.0)
"""Allowed head measurements [m]: from 5 cm (a segment) to 1 m (a circumference)."""


def _measurements(value: dict[str, float]) -> dict[str, float]:
    low, high = MEASUREMENT_RANGE_M
    for name, number in value.items():
        if not name.endswith("_m") or not 3 <= len(name) <= 40:
            raise ValueError(f"measurement names end in _m (metres), got {name!r}")
        if not (math.isfinite(number) and low <= number <= high):
            raise ValueError(f"{name} must be in [{low:g}, {high:g}] m, got {number!r}")
    return value


class NewSubject(BaseModel):
    """A subject to register."""

    code: str = Field(pattern=CODE_PATTERN, examples=["S-0042"])
    head_measurements: dict[str, float] = Field(
        default_factory=dict, examples=[{"nasion_inion_m": 0.36, "tragus_tragus_m": 0.35}]
    )
    notes: str = Field(default="", max_length=4000)

    _check = field_validator("head_measurements")(_measurements)


class SubjectChange(BaseModel):
    """New head measurements or notes (what is not given stays)."""

    head_measurements: dict[str, float] | None = None
    notes: str | None = Field(default=None, max_length=4000)

    @field_validator("head_measurements")
    @classmethod
    def _check(cls, value: dict[str, float] | None) -> dict[str, float] | None:
        return None if value is None else _measurements(value)


def _view(subject: Subject) -> dict[str, Any]:
    return {
        "id": subject.id,
        "code": subject.code,
        "head_measurements": subject.head_measurements,
        "notes": subject.notes,
        "created_at": subject.created_at.isoformat(),
        "created_by": subject.created_by,
    }


@router.post("", status_code=status.HTTP_201_CREATED)
def create_subject(body: NewSubject, request: Request, user: Writer) -> dict[str, Any]:
    """Register a subject; 400 when the code is taken."""
    with Session(request.app.state.engine) as db:
        subject = Subject(
            code=body.code,
            head_measurements=body.head_measurements,
            notes=body.notes,
            created_by=user.user_id,
        )
        db.add(subject)
        try:
            db.flush()
        except IntegrityError:
            raise InvalidInput(f"a subject with code {body.code!r} exists already") from None
        append_event(
            db, kind="subject.created", payload={"subject_id": subject.id, "code": subject.code},
            user_id=user.user_id,
        )  # fmt: skip
        db.commit()
        db.refresh(subject)
        return _view(subject)


@router.get("")
def list_subjects(
    request: Request,
    user: CurrentPrincipal,
    code_prefix: Annotated[str, Query(max_length=32)] = "",
) -> list[dict[str, Any]]:
    """Subjects, by code (``code_prefix`` filters)."""
    with Session(request.app.state.engine) as db:
        query = select(Subject).order_by(col(Subject.code))
        if code_prefix:
            query = query.where(col(Subject.code).startswith(code_prefix, autoescape=True))
        return [_view(s) for s in db.exec(query)]


@router.get("/{subject_id}")
def get_subject(subject_id: RowId, request: Request, user: CurrentPrincipal) -> dict[str, Any]:
    """One subject, or 404."""
    with Session(request.app.state.engine) as db:
        subject = db.get(Subject, subject_id)
        if subject is None:
            raise HTTPException(status.HTTP_404_NOT_FOUND, f"no subject with id {subject_id}")
        return _view(subject)


@router.patch("/{subject_id}")
def change_subject(
    subject_id: RowId, body: SubjectChange, request: Request, user: Operator
) -> dict[str, Any]:
    """Change measurements or notes; logged with the user."""
    with Session(request.app.state.engine) as db:
        subject = db.get(Subject, subject_id)
        if subject is None:
            raise HTTPException(status.HTTP_404_NOT_FOUND, f"no subject with id {subject_id}")
        changed: dict[str, Any] = {}
        if body.head_measurements is not None:
            subject.head_measurements = body.head_measurements
            changed["head_measurements"] = body.head_measurements
        if body.notes is not None:
            subject.notes = body.notes
            changed["notes"] = True
        db.add(subject)
        append_event(
            db, kind="subject.changed", payload={"subject_id": subject_id, **changed},
            user_id=user.user_id,
        )  # fmt: skip
        db.commit()
        db.refresh(subject)
        return _view(subject)
