"""The database tables of CoilPilot (SQLModel), one class per table.

The schema itself is made by the Alembic migrations in ``migrations/versions`` (applied by
:func:`server.db.engine.migrate`); a test checks that these classes and the migrations
describe the same tables.

Conventions:

* Timestamps are timezone-aware UTC (:class:`UTCDateTime`: a naive datetime is refused; read
  back, every timestamp is UTC, SQLite included).
* Poses and matrices are JSON lists of lists of floats (row-major (4, 4) transforms named
  ``T_a_b`` as in ``control/``: the pose of frame b in frame a, metres); point lists are
  lists of ``[x, y, z]`` in metres. JSON columns are not tracked for in-place changes:
  assign a new list or dict to change one.
* Lengths and errors are SI with the unit in the column name (``fre_m``).
* Clinical records (subjects, calibrations, registrations, targets, sessions) name the user
  who made them; nothing here is deleted by cascade: users are disabled, not deleted.
* :class:`EventLog` rows are appended through :func:`server.db.events.append_event` only
  (the database refuses UPDATE and DELETE on it); :class:`TelemetryChunk` rows through
  :mod:`server.db.telemetry`.
"""

from __future__ import annotations

import enum
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    CheckConstraint,
    DateTime,
    Dialect,
    Double,
    Index,
    LargeBinary,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
)
from sqlmodel import Field, SQLModel

from control.errors import InvalidInput

SQLModel.metadata.naming_convention = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}
"""Named constraints, so that later (batch) migrations can drop and alter them."""


def utc_now() -> datetime:
    """The current time, timezone-aware UTC."""
    return datetime.now(UTC)


class UTCDateTime(TypeDecorator[datetime]):
    """A timezone-aware UTC timestamp on every database (SQLite stores naive UTC text)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        """Refuse naive datetimes; store UTC."""
        if value is None:
            return None
        if not isinstance(value, datetime) or value.utcoffset() is None:
            raise InvalidInput(f"timestamps must be timezone-aware datetimes (UTC), got {value!r}")
        utc = value.astimezone(UTC)
        return utc.replace(tzinfo=None) if dialect.name == "sqlite" else utc

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        """Return UTC, timezone-aware."""
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


def _one_of(column: str, values: type[enum.StrEnum]) -> CheckConstraint:
    allowed = ", ".join(f"'{member.value}'" for member in values)
    return CheckConstraint(f"{column} IN ({allowed})", name=column)


class Role(enum.StrEnum):
    """What a user may do (the server's authorization decides per route)."""

    ADMIN = "admin"
    OPERATOR = "operator"
    REVIEWER = "reviewer"
    INTEGRATION = "integration"


class CalibrationStatus(enum.StrEnum):
    """Where a calibration is in its review."""

    PENDING = "pending"
    """Computed, not yet accepted."""
    ACCEPTED = "accepted"
    """Usable for sessions until ``valid_until``."""
    REJECTED = "rejected"
    RETIRED = "retired"
    """Replaced by a newer calibration or withdrawn."""


class TargetMethod(enum.StrEnum):
    """How a target was made (control.navigation)."""

    TEN_TWENTY = "10-20"
    BEAM_F3 = "beam-f3"
    MANUAL = "manual"
    IMPORTED = "imported"


class User(SQLModel, table=True):
    """A person or an integration that uses the console.

    Attributes:
        name: unique login name.
        role: a :class:`Role` value.
        password_hash: Argon2 hash of the password; None for users that log in by API token
            only.
        disabled: a disabled user cannot log in and their tokens are refused.
    """

    __tablename__ = "users"
    __table_args__ = (_one_of("role", Role),)

    id: int | None = Field(default=None, primary_key=True)
    name: str = Field(sa_type=String(64), unique=True)
    role: str = Field(sa_type=String(16))
    password_hash: str | None = Field(default=None, sa_type=String(255))
    created_at: datetime = Field(default_factory=utc_now, sa_type=UTCDateTime)
    disabled: bool = False


class ApiToken(SQLModel, table=True):
    """An API token of a user, stored as the SHA-256 of the secret only.

    Attributes:
        name: what it is for, unique per user.
        token_hash: lowercase hex SHA-256 of the secret token (high entropy, so a plain hash is
            enough and allows lookup by hash); unique.
        prefix: the secret's first characters, shown to tell tokens apart.
        last_used_at: the last request it authenticated, or None.
        revoked: a revoked token is refused.
    """

    __tablename__ = "api_tokens"
    __table_args__ = (UniqueConstraint("user_id", "name"),)

    id: int | None = Field(default=None, primary_key=True)
    user_id: int = Field(foreign_key="users.id", index=True)
    name: str = Field(sa_type=String(64))
    token_hash: str = Field(sa_type=String(64), unique=True)
    prefix: str = Field(sa_type=String(16))
    created_at: datetime = Field(default_factory=utc_now, sa_type=UTCDateTime)
    last_used_at: datetime | None = Field(default=None, sa_type=UTCDateTime)
    revoked: bool = False


class Subject(SQLModel, table=True):
    """A person treated, under a pseudonymous code (no name, no birth date).

    Attributes:
        code: the pseudonym, unique.
        head_measurements: named head measurements [m], e.g. ``{"nasion_inion_m": 0.36,
            "circumference_m": 0.57}``.
        notes: free text.
    """

    __tablename__ = "subjects"

    id: int | None = Field(default=None, primary_key=True)
    code: str = Field(sa_type=String(32), unique=True)
    head_measurements: dict[str, float] = Field(default_factory=dict, sa_type=JSON)
    notes: str = Field(default="", sa_type=Text)
    created_at: datetime = Field(default_factory=utc_now, sa_type=UTCDateTime)
    created_by: int = Field(foreign_key="users.id")


class Registration(SQLModel, table=True):
    """A digitized landmark set of a subject and the head frame registered from it.

    Attributes:
        method: how the head frame was made (e.g. the control.landmarks convention).
        landmarks: named landmarks ``{"nasion": [x, y, z], ...}`` in the head-marker frame [m].
        scalp_points: further digitized scalp points, ``[[x, y, z], ...]``, head-marker frame
            [m].
        T_marker_head: (4, 4) the head frame in the head-marker frame [m].
        fre_m: fiducial registration error (RMS) [m].
        fle_m: the fiducial localization error assumed for ``predicted_tre_m`` [m], or None.
        predicted_tre_m: predicted target registration error (RMS) at the target region [m],
            or None.
    """

    __tablename__ = "registrations"

    id: int | None = Field(default=None, primary_key=True)
    subject_id: int = Field(foreign_key="subjects.id", index=True)
    method: str = Field(sa_type=String(32))
    landmarks: dict[str, list[float]] = Field(sa_type=JSON)
    scalp_points: list[list[float]] = Field(default_factory=list, sa_type=JSON)
    T_marker_head: list[list[float]] = Field(sa_type=JSON)
    fre_m: float = Field(sa_type=Double)
    fle_m: float | None = Field(default=None, sa_type=Double)
    predicted_tre_m: float | None = Field(default=None, sa_type=Double)
    created_at: datetime = Field(default_factory=utc_now, sa_type=UTCDateTime)
    created_by: int = Field(foreign_key="users.id")


class Calibration(SQLModel, table=True):
    """A camera-robot calibration with its samples, result and review state.

    Attributes:
        method: the calibration method (control.calibration: single-sample or multi-pose).
        samples: the samples it was computed from, e.g. ``[{"T_base_flange": [[...]],
            "T_cam_marker": [[...]]}, ...]`` [m].
        matrices: the results by name, e.g. ``{"T_base_cam": [[...]], "T_flange_marker":
            [[...]]}`` (4, 4) [m].
        residuals: per-sample residuals and their summary, e.g. ``{"residuals_mm": [...],
            "rms_mm": 0.3}`` (mm and degrees at this reporting boundary, as control/ returns
            them).
        status: a :class:`CalibrationStatus` value.
        valid_until: when it must be redone (UTC), or None.
    """

    __tablename__ = "calibrations"
    __table_args__ = (_one_of("status", CalibrationStatus),)

    id: int | None = Field(default=None, primary_key=True)
    method: str = Field(sa_type=String(64))
    samples: list[dict[str, Any]] = Field(default_factory=list, sa_type=JSON)
    matrices: dict[str, list[list[float]]] = Field(sa_type=JSON)
    residuals: dict[str, Any] = Field(default_factory=dict, sa_type=JSON)
    status: str = Field(default=CalibrationStatus.PENDING.value, sa_type=String(16))
    valid_until: datetime | None = Field(default=None, sa_type=UTCDateTime)
    created_at: datetime = Field(default_factory=utc_now, sa_type=UTCDateTime)
    created_by: int = Field(foreign_key="users.id")


class Target(SQLModel, table=True):
    """A stimulation target of a subject: a coil pose in the head-marker frame.

    Attributes:
        registration_id: the registration it was placed with, or None (imported).
        label: a short name shown to the operator.
        method: a :class:`TargetMethod` value.
        inputs: what produced it (control.navigation's ``Target.inputs``).
        T_marker_target: (4, 4) target coil pose in the head-marker frame [m] (tool +z into
            the head).
        predicted_tre_m: predicted target registration error at the target [m], or None.
        confirmed_by / confirmed_at: the user who confirmed it and when, None until then.
    """

    __tablename__ = "targets"
    __table_args__ = (_one_of("method", TargetMethod),)

    id: int | None = Field(default=None, primary_key=True)
    subject_id: int = Field(foreign_key="subjects.id", index=True)
    registration_id: int | None = Field(default=None, foreign_key="registrations.id")
    label: str = Field(default="", sa_type=String(64))
    method: str = Field(sa_type=String(16))
    inputs: dict[str, Any] = Field(default_factory=dict, sa_type=JSON)
    T_marker_target: list[list[float]] = Field(sa_type=JSON)
    predicted_tre_m: float | None = Field(default=None, sa_type=Double)
    created_at: datetime = Field(default_factory=utc_now, sa_type=UTCDateTime)
    created_by: int = Field(foreign_key="users.id")
    confirmed_by: int | None = Field(default=None, foreign_key="users.id")
    confirmed_at: datetime | None = Field(default=None, sa_type=UTCDateTime)


class TreatmentSession(SQLModel, table=True):
    """One treatment session: what it used, how it went, and where its telemetry is.

    Attributes:
        subject_id: the subject treated.
        calibration_id / registration_id / target_id: what the session used (None until
            chosen during setup).
        operator_id: the user who ran it.
        parameters: the controller and session parameters used (JSON of their fields).
        state: the control.session.SessionState value it is in (or ended in).
        state_history: ``[{"t_utc": ISO 8601, "state": ..., "reason": ...}, ...]``.
        outcome: how it ended (e.g. ``"completed"``, ``"aborted"``), None while running.
        started_at / ended_at: UTC, None before the start / while running.
        interrupted: it did not end normally (the server stopped during it).
        first_seq / last_seq: the first and last telemetry sequence numbers that belong to
            it (set when recording begins / ends); :func:`server.db.telemetry.sequence_gaps`
            checks the stored rows against them.
        telemetry_ring: the worker's telemetry ring those numbers count on (its shared-memory
            name, one per server run): an orphaned worker's tail file carries it
            (server.tail_recovery).
    """

    __tablename__ = "treatment_sessions"

    id: int | None = Field(default=None, primary_key=True)
    subject_id: int = Field(foreign_key="subjects.id", index=True)
    calibration_id: int | None = Field(default=None, foreign_key="calibrations.id")
    registration_id: int | None = Field(default=None, foreign_key="registrations.id")
    target_id: int | None = Field(default=None, foreign_key="targets.id")
    operator_id: int = Field(foreign_key="users.id")
    parameters: dict[str, Any] = Field(default_factory=dict, sa_type=JSON)
    state: str = Field(default="idle", sa_type=String(32))
    state_history: list[dict[str, Any]] = Field(default_factory=list, sa_type=JSON)
    outcome: str | None = Field(default=None, sa_type=String(32))
    notes: str = Field(default="", sa_type=Text)
    created_at: datetime = Field(default_factory=utc_now, sa_type=UTCDateTime)
    started_at: datetime | None = Field(default=None, sa_type=UTCDateTime)
    ended_at: datetime | None = Field(default=None, sa_type=UTCDateTime)
    interrupted: bool = False
    first_seq: int | None = Field(default=None, sa_type=BigInteger)
    last_seq: int | None = Field(default=None, sa_type=BigInteger)
    telemetry_ring: str | None = Field(default=None, sa_type=String(64))


class EventLog(SQLModel, table=True):
    """One entry of the append-only, hash-chained audit and event log (server.db.events).

    Attributes:
        id: position in the chain, 1, 2, 3, ... (assigned by ``append_event``, not by the
            database).
        t_utc: wall-clock time, UTC.
        t_mono_ns: the server's monotonic clock [ns] (orders events within one boot).
        user_id / treatment_id: who and which session, when there is one.
        kind: what happened (e.g. ``"session.state"``, ``"safety.trip"``).
        payload: the details (JSON object).
        prev_hash: the previous entry's ``hash`` (64 zeros for the first).
        hash: SHA-256 hex of ``prev_hash`` and the canonical JSON of this entry's fields.
    """

    __tablename__ = "event_log"
    __table_args__ = (Index("ix_event_log_treatment_id", "treatment_id"),)

    id: int = Field(primary_key=True, sa_column_kwargs={"autoincrement": False})
    t_utc: datetime = Field(sa_type=UTCDateTime)
    t_mono_ns: int = Field(sa_type=BigInteger)
    user_id: int | None = Field(default=None, foreign_key="users.id")
    treatment_id: int | None = Field(default=None, foreign_key="treatment_sessions.id")
    kind: str = Field(sa_type=String(64), index=True)
    payload: dict[str, Any] = Field(default_factory=dict, sa_type=JSON)
    prev_hash: str = Field(sa_type=String(64))
    hash: str = Field(sa_type=String(64), unique=True)


class EventChainHead(SQLModel, table=True):
    """The event chain's end (one row, id 1): the lock appends serialize on, and the witness
    of rows removed from the end of the log.

    Attributes:
        last_id: the newest entry's id (0: empty log).
        last_hash: its hash (64 zeros: empty log).
    """

    __tablename__ = "event_chain_head"
    __table_args__ = (CheckConstraint("id = 1", name="single_row"),)

    id: int = Field(primary_key=True, sa_column_kwargs={"autoincrement": False})
    last_id: int
    last_hash: str = Field(sa_type=String(64))


class TelemetryChunk(SQLModel, table=True):
    """Consecutive telemetry rows of one session, compressed (format in server.db.telemetry).

    Attributes:
        seq_first / seq_last: the first and last row's sequence number (every one between is
            in the chunk).
        t_first / t_last: the earliest and latest row time ``t_s`` [s] (the robot's period
            clock).
        codec / layout: how ``data`` is encoded and the row layout's fingerprint.
        data: the rows, encoded.
        summary: two raw rows: field-wise minimum and maximum over the chunk (NaN ignored;
            ``flags``: bits set in every row / in any row), for overviews.
    """

    __tablename__ = "telemetry_chunks"
    __table_args__ = (
        UniqueConstraint("treatment_id", "seq_first"),
        Index("ix_telemetry_chunks_treatment_id_t_last", "treatment_id", "t_last"),
        CheckConstraint("seq_last >= seq_first", name="seq_order"),
    )

    id: int | None = Field(default=None, primary_key=True)
    treatment_id: int = Field(foreign_key="treatment_sessions.id")
    seq_first: int = Field(sa_type=BigInteger)
    seq_last: int = Field(sa_type=BigInteger)
    t_first: float = Field(sa_type=Double)
    t_last: float = Field(sa_type=Double)
    codec: str = Field(sa_type=String(32))
    layout: str = Field(sa_type=String(16))
    data: bytes = Field(sa_type=LargeBinary)
    summary: bytes = Field(sa_type=LargeBinary)
