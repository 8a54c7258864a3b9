"""Review of a recorded treatment session: telemetry export (CSV, JSON), overview, report.

Everything here reads what :mod:`server.db.telemetry` stored (through its public functions)
and the session's rows of the event log; nothing is written. Units stay SI as stored; every
column and every figure carries its unit in its name (``tcp_x_m``, ``wrench_meas_fx_n``,
``force_time_integral_n_s``). docs/review.md defines the columns and the figures.

Large outputs are streamed: :func:`session_rows` reads a session window by window (about
:data:`WINDOW_ROWS` rows, each window in its own short transaction: on SQLite every
transaction, a reading one too, holds the database's write lock, and the recorder must not
wait for a slow download), :func:`export_rows` turns blocks of rows into text chunks of at
most :data:`BLOCK_ROWS` rows. A 30-minute session (900 000 rows) never exists as one string
or one array.

Downloads: :class:`ExportTickets` hands out one-time download tickets (the browser downloads
an export through a plain link, never holding it in memory).

Errors: :class:`UnknownSession` for an id with no session; :class:`~control.errors.InvalidInput`
naming the parameter and what is allowed for a bad selection, field list or point count.
"""

from __future__ import annotations

import csv
import hashlib
import hmac
import io
import json
import math
import secrets
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
from sqlalchemy import Engine
from sqlmodel import Session, col, select

from control.errors import CoilPilotError, InvalidInput
from control.safety import low_pass
from control.supervisor import FORCE_FILTER
from control.telemetry import TELEMETRY_DTYPE, Flag
from control.worker import PHASE_CODES, SESSION_STATE_CODES
from server.db.models import EventLog, TreatmentSession
from server.db.telemetry import overview, read_rows, sequence_gaps, stored_rows

ExportFormat = Literal["csv", "json", "tsv"]
EXPORT_FORMATS: tuple[ExportFormat, ...] = ("csv", "json", "tsv")

MAX_RATE_HZ = 500.0
"""Highest ``rate_hz`` of a decimated export: the loop's rate."""
MIN_POINTS, MAX_POINTS = 10, 10_000
"""Allowed ``points`` of an overview."""
WINDOW_ROWS = 5_000
"""Rows read per window (10 s at 500 Hz, ≈ 2 MB decoded)."""
BLOCK_ROWS = 1_000
"""Most rows in one yielded text chunk of an export."""
E_THRESHOLD_M = 0.003
"""The error of ``time_to_e_below_3mm_s`` [m]."""
FINAL_WINDOW_S = 1.0
"""The final figures average the last in-contact second [s]."""
SAFETY_KIND_PREFIX = "safety"
"""Event-log kinds that count as safety events start with this."""
GRID_TOLERANCE = 1e-6
"""``rate_hz`` decimation: a row this fraction of a period before a grid point counts as on
it (float rounding of ``t_s``, never a different row)."""

Rows = npt.NDArray[np.void]


class UnknownSession(InvalidInput):
    """No treatment session has the id asked for (HTTP 404)."""


# --------------------------------------------------------------------------- tickets

TICKET_LIFETIME_S = 60.0
"""A download ticket is refused this long after it was made [s]."""
MAX_TICKETS = 1024
"""Tickets kept at once; making one more forgets the oldest."""
MAX_TICKET_CHARS = 64
"""Longer ticket strings are refused without a lookup (tickets have 43 characters)."""
ExportKind = Literal["csv", "json", "tsv", "bids"]


@dataclass(frozen=True)
class ExportRequest:
    """What one ticket downloads: a session's rows in a format (see ``GET .../telemetry``),
    or its BIDS zip at ``rate_hz``.

    Attributes:
        treatment_id: the session.
        kind: ``csv``, ``tsv``, ``json`` (the telemetry export) or ``bids`` (the zip).
        selection: the rows (for ``bids`` only its ``rate_hz`` counts, 50 Hz if None).
        fields: the column names asked for; None: every column.
    """

    treatment_id: int
    kind: ExportKind
    selection: Selection
    fields: tuple[str, ...] | None = None


@dataclass(frozen=True)
class _Ticket:
    request: ExportRequest
    login_token: str
    expires_mono_s: float


class TicketRefused(InvalidInput):
    """A download ticket that is unknown, used, expired, or for another session (HTTP 404)."""


class ExportTickets:
    """One-time download tickets, in this process's memory only, by their SHA-256.

    A ticket is 32 random bytes (URL-safe text), made for one :class:`ExportRequest` by one
    login (its bearer token, kept to check that login again at download), used at most once
    and refused after ``lifetime_s``.

    Args:
        lifetime_s: a ticket's life [s], in (0, 60].
        capacity: most tickets kept (the oldest forgotten first), >= 1.
        clock: the monotonic clock [s] (tests pass their own).

    Raises:
        InvalidInput: a lifetime outside (0, 60] s or a capacity below 1.
    """

    def __init__(
        self,
        lifetime_s: float = TICKET_LIFETIME_S,
        capacity: int = MAX_TICKETS,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not 0.0 < lifetime_s <= TICKET_LIFETIME_S:
            raise InvalidInput(
                f"lifetime_s must be in (0, {TICKET_LIFETIME_S:g}] s, got {lifetime_s!r}"
            )
        if capacity < 1:
            raise InvalidInput(f"capacity must be >= 1, got {capacity!r}")
        self.lifetime_s = float(lifetime_s)
        self._capacity = capacity
        self._clock = clock
        self._tickets: dict[bytes, _Ticket] = {}
        self._lock = threading.Lock()

    def issue(self, request: ExportRequest, login_token: str) -> str:
        """A new ticket for ``request`` made by the login ``login_token`` (returned once)."""
        ticket = secrets.token_urlsafe(32)
        with self._lock:
            self._forget_expired()
            while len(self._tickets) >= self._capacity:
                del self._tickets[next(iter(self._tickets))]
            self._tickets[_sha256(ticket)] = _Ticket(
                request, login_token, self._clock() + self.lifetime_s
            )
        return ticket

    def redeem(self, ticket: str, treatment_id: int) -> tuple[ExportRequest, str]:
        """Use ``ticket`` for session ``treatment_id``: its request and the login token that
        made it. The ticket is gone afterwards, whatever the outcome.

        Raises:
            TicketRefused: unknown, used already, expired, or made for another session.
        """
        found = None
        if ticket and len(ticket) <= MAX_TICKET_CHARS:
            wanted = _sha256(ticket)
            with self._lock:
                self._forget_expired()
                for digest in self._tickets:
                    if hmac.compare_digest(digest, wanted):
                        found = self._tickets.pop(digest)
                        break
        if found is None:
            raise TicketRefused(
                "this download link is not valid: it was used already, it expired "
                f"({self.lifetime_s:g} s after it was made), or it was never made; "
                "export again"
            )
        if found.request.treatment_id != treatment_id:
            raise TicketRefused(
                f"this download link is for session {found.request.treatment_id}, "
                f"not {treatment_id}; export again"
            )
        return found.request, found.login_token

    def _forget_expired(self) -> None:
        now = self._clock()
        for digest in [d for d, t in self._tickets.items() if t.expires_mono_s <= now]:
            del self._tickets[digest]


def _sha256(text: str) -> bytes:
    return hashlib.sha256(text.encode()).digest()


# --------------------------------------------------------------------------- columns


@dataclass(frozen=True)
class Column:
    """One exported column.

    Attributes:
        name: the column name, unit last (``tcp_x_m``).
        unit: the SI unit (``"m"``, ``"N·m"``, ``"1"`` for a dimensionless number), None for
            a text column (``session_state``, ``phase``, ``flags``).
        field: the :data:`~control.telemetry.TELEMETRY_DTYPE` field it comes from.
        index: the element of a vector field, None for a scalar field.
    """

    name: str
    unit: str | None
    field: str
    index: int | None = None


_SCALAR_UNITS: dict[str, str | None] = {
    "seq": "1",
    "t_s": "s",
    "mono_s": "s",
    "cycle": "1",
    "session_state": None,
    "phase": None,
    "flags": None,
    "e_m": "m",
    "e_n_m": "m",
    "e_p_m": "m",
    "theta_rad": "rad",
    "force_cmd_n": "N",
    "force_meas_n": "N",
    "tau_over_fc_m": "m",
    "cycle_s": "s",
    "compute_s": "s",
    "late_s": "s",
    "tracker_frame": "1",
    "tracker_to_command_s": "s",
}
_POSE = (("x_m", "m"), ("y_m", "m"), ("z_m", "m"), ("rx_rad", "rad"), ("ry_rad", "rad"),
         ("rz_rad", "rad"))  # fmt: skip
_MARKER = (("x_m", "m"), ("y_m", "m"), ("z_m", "m"), ("qw", "1"), ("qx", "1"), ("qy", "1"),
           ("qz", "1"))  # fmt: skip
_WRENCH = (("fx_n", "N"), ("fy_n", "N"), ("fz_n", "N"), ("tx_nm", "N·m"), ("ty_nm", "N·m"),
           ("tz_nm", "N·m"))  # fmt: skip
_VECTOR_PARTS: dict[str, tuple[str, tuple[tuple[str, str], ...]]] = {
    "tcp_pose": ("tcp", _POSE),
    "coil_marker": ("coil_marker", _MARKER),
    "head_marker": ("head_marker", _MARKER),
    "target_pose": ("target", _POSE),
    "wrench_cmd": ("wrench_cmd", _WRENCH),
    "wrench_meas": ("wrench_meas", _WRENCH),
}


def _columns() -> tuple[Column, ...]:
    out: list[Column] = []
    for name in TELEMETRY_DTYPE.names or ():
        shape = TELEMETRY_DTYPE[name].shape
        if not shape and name in _SCALAR_UNITS:
            out.append(Column(name, _SCALAR_UNITS[name], name))
        elif name in _VECTOR_PARTS and len(_VECTOR_PARTS[name][1]) == math.prod(shape):
            prefix, parts = _VECTOR_PARTS[name]
            out.extend(
                Column(f"{prefix}_{part}", unit, name, i) for i, (part, unit) in enumerate(parts)
            )
        else:  # an export with a column unnamed or in an unknown unit would mislead
            raise CoilPilotError(
                f"server.review has no column names and units for the telemetry field {name!r} "
                f"{shape}: add it to _SCALAR_UNITS or _VECTOR_PARTS"
            )
    return tuple(out)


COLUMNS: tuple[Column, ...] = _columns()
"""Every column of a full export, in the row layout's order (docs/review.md)."""
_BY_NAME = {c.name: c for c in COLUMNS}
_GROUPS = {name: tuple(c for c in COLUMNS if c.field == name) for name in _VECTOR_PARTS}
KEY_COLUMNS = ("seq", "t_s")
"""Always exported first: the row's identity and time."""


def resolve_fields(fields: Sequence[str] | None) -> tuple[Column, ...]:
    """The columns of an export of ``fields`` (column names or vector field names such as
    ``tcp_pose``); None: every column. ``seq`` and ``t_s`` always come first.

    Raises:
        InvalidInput: an unknown name (the message lists them and every allowed name), or an
            empty list.
    """
    if fields is None:
        return COLUMNS
    names = [f.strip() for f in fields]
    unknown = [n for n in names if n not in _BY_NAME and n not in _GROUPS]
    if unknown or not names:
        allowed = ", ".join([*(c.name for c in COLUMNS), *_GROUPS])
        what = f"unknown {', '.join(repr(n) for n in unknown)}" if unknown else "none given"
        raise InvalidInput(f"fields: {what}; allowed: {allowed}")
    chosen: dict[str, Column] = {n: _BY_NAME[n] for n in KEY_COLUMNS}
    for name in names:
        for column in _GROUPS.get(name) or (_BY_NAME[name],):
            chosen.setdefault(column.name, column)
    return tuple(chosen.values())


def _word_table(words: Sequence[str | None]) -> tuple[str | None, ...]:
    return tuple(words[code] if code < len(words) else f"unknown-{code}" for code in range(256))


_STATE_WORDS = _word_table([s.value for s in SESSION_STATE_CODES])
_PHASE_WORDS = _word_table([None if p is None else p.value for p in PHASE_CODES])


def flag_names(flags: int) -> list[str]:
    """The :class:`~control.telemetry.Flag` names set in ``flags``, in bit order (a bit no
    flag names shows as ``BIT<n>``)."""
    known = [f.name for f in Flag if f.name and flags & f.value]
    spare = flags & ~sum(f.value for f in Flag)
    return [*known, *(f"BIT{n}" for n in range(32) if spare >> n & 1)]


def _cells(block: Rows, column: Column, *, joined_flags: bool) -> list[Any]:
    """One column of ``block`` as Python values: NaN as None, codes as words."""
    values = block[column.field]
    if column.index is not None:
        values = values[:, column.index]
    if column.field == "session_state":
        return [_STATE_WORDS[code] for code in values.tolist()]
    if column.field == "phase":
        return [_PHASE_WORDS[code] for code in values.tolist()]
    if column.field == "flags":
        unique, inverse = np.unique(values, return_inverse=True)
        named = [flag_names(int(u)) for u in unique]
        labels: list[Any] = ["|".join(n) for n in named] if joined_flags else named
        return [labels[i] for i in inverse.tolist()]
    if values.dtype.kind == "f":
        cells = values.astype(object)
        cells[np.isnan(values)] = None
        return list(cells.tolist())
    return list(values.tolist())


def export_rows(
    rows: Rows | Iterable[Rows],
    fields: Sequence[str] | None = None,
    *,
    fmt: ExportFormat = "csv",
) -> Iterator[str]:
    """Telemetry rows as CSV or JSON text, in chunks (join them for the whole document).

    The fields are checked now (the error comes before the first chunk); the rows are
    converted as the chunks are taken. Values are SI as stored, written so that they read
    back bit for bit (shortest round-trip decimal); NaN is an empty cell (CSV) or null
    (JSON); ``session_state`` and ``phase`` are words (``phase`` empty/null without a
    controller); ``flags`` are the set flag names, ``|``-joined (CSV) or a list (JSON).

    * CSV: a header of the column names, then one line per row.
    * TSV: the same, tab-separated, with ``n/a`` for a missing value (BIDS' convention).
    * JSON: ``{"columns": [...], "units": {column: unit or null}, "rows": [[...], ...]}``.

    Args:
        rows: a (N,) TELEMETRY_DTYPE array, or an iterable of them (blocks, in order).
        fields: the columns (:func:`resolve_fields`); None: every column.
        fmt: ``"csv"`` or ``"json"``.

    Raises:
        InvalidInput: unknown fields or format (now); rows that are not TELEMETRY_DTYPE
            arrays (when their chunk is taken).
    """
    if fmt not in EXPORT_FORMATS:
        raise InvalidInput(f"format must be one of {', '.join(EXPORT_FORMATS)}, got {fmt!r}")
    columns = resolve_fields(fields)
    blocks: Iterable[Rows] = [rows] if isinstance(rows, np.ndarray) else rows
    if fmt == "csv":
        return _csv_chunks(blocks, columns)
    if fmt == "tsv":
        return _csv_chunks(blocks, columns, delimiter="\t", missing="n/a")
    return _json_chunks(blocks, columns)


def _split(blocks: Iterable[Rows]) -> Iterator[Rows]:
    for block in blocks:
        if not isinstance(block, np.ndarray) or block.dtype != TELEMETRY_DTYPE:
            raise InvalidInput("rows must be arrays of TELEMETRY_DTYPE (server.db.telemetry)")
        for start in range(0, len(block), BLOCK_ROWS):
            yield block[start : start + BLOCK_ROWS]


def _csv_chunks(
    blocks: Iterable[Rows],
    columns: tuple[Column, ...],
    *,
    delimiter: str = ",",
    missing: str | None = None,
) -> Iterator[str]:
    """CSV (or, with ``delimiter`` and ``missing``, TSV) text; ``missing`` replaces None
    (csv writes None as an empty cell)."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n", delimiter=delimiter)
    writer.writerow([c.name for c in columns])
    yield buffer.getvalue()
    for block in _split(blocks):
        buffer.seek(0)
        buffer.truncate()
        cells = [_cells(block, c, joined_flags=True) for c in columns]
        if missing is not None:
            cells = [[missing if v is None else v for v in column] for column in cells]
        writer.writerows(zip(*cells, strict=True))
        yield buffer.getvalue()


def _json_chunks(blocks: Iterable[Rows], columns: tuple[Column, ...]) -> Iterator[str]:
    head = {"columns": [c.name for c in columns], "units": {c.name: c.unit for c in columns}}
    yield json.dumps(head, ensure_ascii=False)[:-1] + ', "rows": ['
    separator = ""
    for block in _split(blocks):
        cells = zip(*(_cells(block, c, joined_flags=False) for c in columns), strict=True)
        yield separator + json.dumps(list(cells), allow_nan=False, ensure_ascii=False)[1:-1]
        separator = ", "
    yield "]}"


# --------------------------------------------------------------------------- selection


@dataclass(frozen=True)
class Selection:
    """Which rows of a session to export.

    Attributes:
        t_from / t_to: keep rows with ``t_from ≤ t_s ≤ t_to`` [s] (session time as stored);
            None: from the first / to the last row.
        every: keep the first and then every ``every``-th row of the time range; None: all.
        rate_hz: or keep the first row of every ``1/rate_hz`` period, counted from the first
            row of the range (0 < rate_hz ≤ 500 Hz); None: no rate decimation.

    Raises:
        InvalidInput: a non-finite bound, ``t_from ≥ t_to``, ``every`` not an integer ≥ 1,
            ``rate_hz`` outside (0, 500], or both ``every`` and ``rate_hz``.
    """

    t_from: float | None = None
    t_to: float | None = None
    every: int | None = None
    rate_hz: float | None = None

    def __post_init__(self) -> None:
        for name in ("t_from", "t_to"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, _finite(value, name))
        if self.t_from is not None and self.t_to is not None and not self.t_from < self.t_to:
            raise InvalidInput(
                f"t_from must be < t_to, got t_from={self.t_from:g} s, t_to={self.t_to:g} s"
            )
        every = self.every
        if every is not None and (
            isinstance(every, bool) or not isinstance(every, int) or every < 1
        ):
            raise InvalidInput(f"every must be an integer >= 1, got {every!r}")
        if self.rate_hz is not None:
            rate = _finite(self.rate_hz, "rate_hz")
            if not 0.0 < rate <= MAX_RATE_HZ:
                raise InvalidInput(f"rate_hz must be in (0, {MAX_RATE_HZ:g}] Hz, got {rate:g}")
            object.__setattr__(self, "rate_hz", rate)
            if every is not None:
                raise InvalidInput("give every or rate_hz, not both")


def _finite(value: object, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise InvalidInput(f"{name} must be a finite number, got {value!r}")
    return float(value)


def require_session(db: Session, treatment_id: int) -> TreatmentSession:
    """The treatment session ``treatment_id``.

    Raises:
        UnknownSession: there is none.
    """
    found = db.get(TreatmentSession, treatment_id)
    if found is None:
        raise UnknownSession(f"no treatment session with id {treatment_id}")
    return found


Window = tuple[float, float, bool]
"""``(start, end, end_included)`` [s]: the rows with ``start ≤ t_s < end`` (``≤ end``)."""


def _windows(
    db: Session, treatment_id: int, t_from: float | None, t_to: float | None, window_rows: int
) -> list[Window]:
    """Time windows of about ``window_rows`` rows that tile ``[t_from, t_to]``: every row of
    the range falls in exactly one (the chunk spans of the overview place the bounds)."""
    if isinstance(window_rows, bool) or not isinstance(window_rows, int) or window_rows < 1:
        raise InvalidInput(f"window_rows must be an integer >= 1, got {window_rows!r}")
    stored = stored_rows(db, treatment_id)
    if stored == 0:
        return []
    spans = overview(db, treatment_id, max(1, math.ceil(stored / window_rows)))
    low = float(spans["t_first"].min()) if t_from is None else t_from
    high = float(spans["t_last"].max()) if t_to is None else t_to
    if low > high:
        return []
    bounds = [low, *sorted({float(t) for t in spans["t_first"] if low < t <= high})]
    ends = [*bounds[1:], high]
    last = len(bounds) - 1
    pairs = zip(bounds, ends, strict=True)
    return [(start, end, i == last) for i, (start, end) in enumerate(pairs)]


def _read_windows(engine: Engine, treatment_id: int, windows: list[Window]) -> Iterator[Rows]:
    for start, end, end_included in windows:
        with Session(engine) as db:  # one short transaction per window
            rows = read_rows(db, treatment_id, t_from=start, t_to=end)
        if not end_included:
            rows = rows[rows["t_s"] < end]
        if len(rows):
            yield rows


def session_rows(
    engine: Engine,
    treatment_id: int,
    selection: Selection,
    *,
    window_rows: int = WINDOW_ROWS,
) -> Iterator[Rows]:
    """The selected rows of a session as blocks in sequence order, read window by window.

    The session is checked and the windows planned now; each window (about ``window_rows``
    rows, ≥ 1) is then read when the iterator gets to it, in a transaction of its own.

    Raises:
        UnknownSession: no such session (now, not while iterating).
        InvalidInput: ``window_rows`` < 1.
        TelemetryFormatError: a chunk that cannot be decoded (while iterating).
    """
    with Session(engine) as db:
        require_session(db, treatment_id)
        windows = _windows(db, treatment_id, selection.t_from, selection.t_to, window_rows)
    return decimate(_read_windows(engine, treatment_id, windows), selection)


def decimate(blocks: Iterable[Rows], selection: Selection) -> Iterator[Rows]:
    """The rows of ``blocks`` (in sequence order) that ``selection.every`` or
    ``selection.rate_hz`` keep; the same rows however the input is split into blocks."""
    index = 0  # rows of the range seen before this block
    t0: float | None = None
    last_bin = -math.inf
    for block in blocks:
        if not len(block):
            continue
        if selection.rate_hz is not None:
            if t0 is None:
                t0 = float(block["t_s"][0])
            bins = np.floor((block["t_s"] - t0) * selection.rate_hz + GRID_TOLERANCE)
            before = np.maximum.accumulate(np.concatenate(([last_bin], bins[:-1])))
            kept = block[bins > before]
            last_bin = max(last_bin, float(bins.max()))
        else:
            step = selection.every or 1
            kept = block[(-index) % step :: step]
        index += len(block)
        if len(kept):
            yield kept


# --------------------------------------------------------------------------- overview


def overview_message(db: Session, treatment_id: int, points: int) -> dict[str, Any]:
    """A whole session at most ``points`` spans wide, for plotting: per span its seq and time
    range, rows stored, and the min/max of every numeric column; NaN as None.

    Returns:
        ``{"treatment_id", "points", "columns", "units", "seq_first", "seq_last",
        "t_first_s", "t_last_s", "samples", "min": {column: [...]}, "max": {column: [...]},
        "flags_every_row": [[names]], "flags_any_row": [[names]]}`` (lists: one entry per
        span).

    Raises:
        UnknownSession: no such session.
        InvalidInput: ``points`` not an integer in [MIN_POINTS, MAX_POINTS].
    """
    if isinstance(points, bool) or not isinstance(points, int):
        raise InvalidInput(f"points must be an integer, got {points!r}")
    if not MIN_POINTS <= points <= MAX_POINTS:
        raise InvalidInput(f"points must be in [{MIN_POINTS}, {MAX_POINTS}], got {points}")
    require_session(db, treatment_id)
    spans = overview(db, treatment_id, points)
    numeric = [c for c in COLUMNS if c.unit is not None]
    return {
        "treatment_id": treatment_id,
        "points": len(spans),
        "columns": [c.name for c in numeric],
        "units": {c.name: c.unit for c in numeric},
        "seq_first": spans["seq_first"].tolist(),
        "seq_last": spans["seq_last"].tolist(),
        "t_first_s": spans["t_first"].tolist(),
        "t_last_s": spans["t_last"].tolist(),
        "samples": spans["rows"].tolist(),
        "min": {c.name: _cells(spans["min"], c, joined_flags=False) for c in numeric},
        "max": {c.name: _cells(spans["max"], c, joined_flags=False) for c in numeric},
        "flags_every_row": [flag_names(int(f)) for f in spans["min"]["flags"]],
        "flags_any_row": [flag_names(int(f)) for f in spans["max"]["flags"]],
    }


# --------------------------------------------------------------------------- events


def _event_view(event: EventLog) -> dict[str, Any]:
    return {
        "id": event.id,
        "t_utc": event.t_utc.isoformat(),
        "t_mono_ns": event.t_mono_ns,
        "user_id": event.user_id,
        "kind": event.kind,
        "payload": event.payload,
        "hash": event.hash,
    }


def session_events(db: Session, treatment_id: int, kind_prefix: str = "") -> list[dict[str, Any]]:
    """The session's event-log entries (those whose kind starts with ``kind_prefix``), in
    chain order: id, t_utc (ISO 8601 UTC), t_mono_ns, user_id, kind, payload, hash.

    Raises:
        UnknownSession: no such session.
    """
    require_session(db, treatment_id)
    query = (
        select(EventLog)
        .where(col(EventLog.treatment_id) == treatment_id)
        .order_by(col(EventLog.id))
    )
    if kind_prefix:
        query = query.where(col(EventLog.kind).startswith(kind_prefix, autoescape=True))
    return [_event_view(e) for e in db.exec(query)]


# --------------------------------------------------------------------------- report


@dataclass(frozen=True)
class SessionReport:
    """The summary figures of one session (docs/review.md defines each); None: not
    computable, with the reason in ``notes``.

    Attributes:
        treatment_id / state / outcome / interrupted: the session's record.
        wall_duration_s: ``ended_at − started_at`` [s].
        t_first_s / t_last_s / duration_s: first and last stored ``t_s`` and their
            difference [s].
        contact_time_s: time in contact (IN_CONTACT flag) [s].
        contact_samples: rows in contact.
        time_to_e_below_3mm_s: from the first contact row to the first contact row with
            e < 3 mm [s].
        final_e_m / final_e_n_m / final_e_p_m / final_tau_over_fc_m: means over the last
            second in contact [m].
        final_window_samples: the rows those means are over.
        force_time_integral_n_s: ∫ F_c dt over contact [N·s].
        max_contact_force_n / max_contact_force_filtered_n: maximum F_c in contact, raw and
            through the supervisor's 5 ms low-pass [N].
        force_control_mean_n / force_control_std_n / force_control_samples: F_c over the
            rows in force control (IN_CONTACT and FORCE_MODE) [N].
        safety_events / safety_event_count: the session's event-log entries of kind
            ``safety*``.
        safety_trip_samples: rows with the SAFETY_TRIP flag.
        samples_stored / samples_expected / samples_missing: telemetry rows.
        sequence_gaps: the missing seq ranges ``{"seq_first", "seq_last", "samples"}``.
        lossy: rows are missing.
        notes: why a figure is None, and what limits the figures.
    """

    treatment_id: int
    state: str
    outcome: str | None
    interrupted: bool
    wall_duration_s: float | None
    t_first_s: float | None
    t_last_s: float | None
    duration_s: float | None
    contact_time_s: float
    contact_samples: int
    time_to_e_below_3mm_s: float | None
    final_e_m: float | None
    final_e_n_m: float | None
    final_e_p_m: float | None
    final_tau_over_fc_m: float | None
    final_window_samples: int
    force_time_integral_n_s: float
    max_contact_force_n: float | None
    max_contact_force_filtered_n: float | None
    force_control_mean_n: float | None
    force_control_std_n: float | None
    force_control_samples: int
    safety_events: list[dict[str, Any]]
    safety_event_count: int
    safety_trip_samples: int
    samples_stored: int
    samples_expected: int
    samples_missing: int
    sequence_gaps: list[dict[str, int]]
    lossy: bool
    notes: list[str]


_IN_CONTACT, _FORCE_MODE = Flag.IN_CONTACT.value, Flag.FORCE_MODE.value
_SAFETY_TRIP = Flag.SAFETY_TRIP.value
_TAIL_DTYPE = np.dtype(
    [("t", "<f8"), ("e", "<f8"), ("e_n", "<f8"), ("e_p", "<f8"), ("ratio", "<f8")]
)


class _Figures:
    """Accumulates the report's telemetry figures over blocks of rows in sequence order."""

    def __init__(self) -> None:
        self.rows = 0
        self.t_first, self.t_last = math.inf, -math.inf
        self.contact_time_s = self.force_integral_n_s = 0.0
        self.contact_samples = self.trip_samples = 0
        self.first_contact_t: float | None = None
        self.below_t: float | None = None
        self.max_force = self.max_filtered = -math.inf
        self.fc_count, self.fc_mean, self.fc_m2 = 0, 0.0, 0.0
        self.tail = np.empty(0, dtype=_TAIL_DTYPE)
        self.previous: Rows | None = None  # the last row of the previous block, (1,)
        self.filtered: tuple[int, float, float] | None = None  # seq, t_s, low-passed F_c

    def add(self, block: Rows) -> None:
        """Take the next rows (sequence order, after those added before)."""
        self.rows += len(block)
        t, seq, f_c, flags = block["t_s"], block["seq"], block["force_meas_n"], block["flags"]
        self.t_first = min(self.t_first, float(t.min()))
        self.t_last = max(self.t_last, float(t.max()))
        contact = (flags & _IN_CONTACT) != 0
        self.contact_samples += int(contact.sum())
        self.trip_samples += int(((flags & _SAFETY_TRIP) != 0).sum())
        self._pairs(block, contact)
        self._time_to_threshold(block, contact)
        usable = contact & np.isfinite(f_c)
        if usable.any():
            self.max_force = max(self.max_force, float(f_c[usable].max()))
            self._low_pass(seq[usable].tolist(), t[usable].tolist(), f_c[usable].tolist())
        controlled = usable & ((flags & _FORCE_MODE) != 0)
        if controlled.any():
            self._merge_stats(f_c[controlled])
        self._keep_tail(block, contact)
        self.previous = block[-1:]

    def _pairs(self, block: Rows, contact: npt.NDArray[np.bool_]) -> None:
        """Contact time and the force-time integral over consecutive rows both in contact."""
        rows, both = block, contact
        if self.previous is not None:
            rows = np.concatenate((self.previous, block))
            both = np.concatenate(((self.previous["flags"] & _IN_CONTACT) != 0, contact))
        pair = (np.diff(rows["seq"]) == 1) & both[:-1] & both[1:]
        dt = np.diff(rows["t_s"])
        self.contact_time_s += float(dt[pair].sum())
        f_c = rows["force_meas_n"]
        force_pair = pair & np.isfinite(f_c[:-1]) & np.isfinite(f_c[1:])
        trapezoids = 0.5 * (f_c[:-1] + f_c[1:]) * dt
        self.force_integral_n_s += float(trapezoids[force_pair].sum())

    def _time_to_threshold(self, block: Rows, contact: npt.NDArray[np.bool_]) -> None:
        if self.below_t is not None or not contact.any():
            return
        start = 0
        if self.first_contact_t is None:
            start = int(np.flatnonzero(contact)[0])
            self.first_contact_t = float(block["t_s"][start])
        below = np.flatnonzero(contact[start:] & (block["e_m"][start:] < E_THRESHOLD_M))
        if below.size:
            self.below_t = float(block["t_s"][start + int(below[0])])

    def _low_pass(self, seq: list[int], t: list[float], f_c: list[float]) -> None:
        """The supervisor's force filter over each run of consecutive rows in contact."""
        state = self.filtered
        best = self.max_filtered
        for n, time_s, force in zip(seq, t, f_c, strict=True):
            if state is None or n != state[0] + 1:
                value = force  # a new run: the filter starts at the sample
            else:
                value = low_pass(FORCE_FILTER, state[2], force, time_s - state[1])
                if math.isnan(value):  # t_s ran backwards: restart rather than lose the max
                    value = force
            best = max(best, value)
            state = (n, time_s, value)
        self.filtered, self.max_filtered = state, best

    def _merge_stats(self, values: npt.NDArray[np.float64]) -> None:
        """Chan's parallel update of count, mean and sum of squared deviations."""
        count, mean = len(values), float(values.mean())
        m2 = float(((values - mean) ** 2).sum())
        total = self.fc_count + count
        delta = mean - self.fc_mean
        self.fc_mean += delta * count / total
        self.fc_m2 += m2 + delta * delta * self.fc_count * count / total
        self.fc_count = total

    def _keep_tail(self, block: Rows, contact: npt.NDArray[np.bool_]) -> None:
        """The contact rows of the last FINAL_WINDOW_S before the newest contact row."""
        if not contact.any():
            return
        rows = block[contact]
        new = np.empty(len(rows), dtype=_TAIL_DTYPE)
        new["t"], new["e"], new["e_n"] = rows["t_s"], rows["e_m"], rows["e_n_m"]
        new["e_p"], new["ratio"] = rows["e_p_m"], rows["tau_over_fc_m"]
        tail = np.concatenate((self.tail, new))
        self.tail = tail[tail["t"] >= tail["t"].max() - FINAL_WINDOW_S]


def _mean(values: npt.NDArray[np.float64]) -> float | None:
    finite = values[np.isfinite(values)]
    return float(finite.mean()) if finite.size else None


def session_report(
    engine: Engine, treatment_id: int, *, window_rows: int = WINDOW_ROWS
) -> dict[str, Any]:
    """The summary figures of a session from its stored rows and events (docs/review.md).

    The session's record, gaps, safety events and row count are read in one transaction, the
    telemetry then window by window (about ``window_rows`` rows each; the figures do not
    depend on it), each in a short transaction of its own: on SQLite a transaction holds the
    write lock, and a 30-minute session takes seconds to read, which the recorder and the
    event log must not wait for. Rows stored after the first transaction are not included.

    Returns:
        :class:`SessionReport` as a JSON-ready dict (no NaN; None where a figure cannot be
        computed, with the reason in ``notes``).

    Raises:
        UnknownSession: no such session.
        InvalidInput: ``window_rows`` < 1.
        TelemetryFormatError: a stored chunk that cannot be decoded.
    """
    with Session(engine) as db:
        treatment = require_session(db, treatment_id)
        windows = _windows(db, treatment_id, None, None, window_rows)
        gaps = sequence_gaps(db, treatment_id)
        events = session_events(db, treatment_id, SAFETY_KIND_PREFIX)
        stored = stored_rows(db, treatment_id)
    figures = _Figures()
    for block in _read_windows(engine, treatment_id, windows):
        figures.add(block)
    missing = sum(last - first + 1 for first, last in gaps)
    notes = _notes(treatment, figures, stored, missing, len(gaps))

    wall: float | None = None
    if treatment.started_at is not None and treatment.ended_at is not None:
        wall = (treatment.ended_at - treatment.started_at).total_seconds()
    has_rows = figures.rows > 0
    to_threshold = None
    if figures.first_contact_t is not None and figures.below_t is not None:
        to_threshold = figures.below_t - figures.first_contact_t
    tail = figures.tail
    std = math.sqrt(figures.fc_m2 / figures.fc_count) if figures.fc_count else None
    report = SessionReport(
        treatment_id=treatment_id,
        state=treatment.state,
        outcome=treatment.outcome,
        interrupted=treatment.interrupted,
        wall_duration_s=wall,
        t_first_s=figures.t_first if has_rows else None,
        t_last_s=figures.t_last if has_rows else None,
        duration_s=figures.t_last - figures.t_first if has_rows else None,
        contact_time_s=figures.contact_time_s,
        contact_samples=figures.contact_samples,
        time_to_e_below_3mm_s=to_threshold,
        final_e_m=_mean(tail["e"]),
        final_e_n_m=_mean(tail["e_n"]),
        final_e_p_m=_mean(tail["e_p"]),
        final_tau_over_fc_m=_mean(tail["ratio"]),
        final_window_samples=len(tail),
        force_time_integral_n_s=figures.force_integral_n_s,
        max_contact_force_n=figures.max_force if figures.max_force > -math.inf else None,
        max_contact_force_filtered_n=(
            figures.max_filtered if figures.max_filtered > -math.inf else None
        ),
        force_control_mean_n=figures.fc_mean if figures.fc_count else None,
        force_control_std_n=std,
        force_control_samples=figures.fc_count,
        safety_events=events,
        safety_event_count=len(events),
        safety_trip_samples=figures.trip_samples,
        samples_stored=stored,
        samples_expected=stored + missing,
        samples_missing=missing,
        sequence_gaps=[
            {"seq_first": first, "seq_last": last, "samples": last - first + 1}
            for first, last in gaps
        ],
        lossy=missing > 0,
        notes=notes,
    )
    result: dict[str, Any] = asdict(report)
    return result


def _notes(
    treatment: TreatmentSession, figures: _Figures, stored: int, missing: int, gaps: int
) -> list[str]:
    notes: list[str] = []
    if figures.rows != stored:
        notes.append(
            f"{stored} samples were stored when the report began, {figures.rows} were read: "
            "the telemetry changed while the report was computed"
        )
    if missing:
        notes.append(
            f"telemetry is incomplete: {missing} of {stored + missing} samples missing in "
            f"{gaps} gap(s) (sequence_gaps); contact time, the force-time integral and the "
            "filtered force skip the gaps, and nothing is known of what happened in them"
        )
    if treatment.first_seq is None:
        notes.append(
            "the session's first_seq is not set: samples lost before the first stored one "
            "cannot be detected"
        )
    if treatment.last_seq is None:
        notes.append(
            "the session's last_seq is not set (still recording, or the recording did not end "
            "normally): samples lost after the last stored one cannot be detected"
        )
    if treatment.interrupted:
        notes.append("the session was interrupted: it did not end normally")
    if treatment.started_at is None or treatment.ended_at is None:
        notes.append("wall_duration_s: the session has no start or no end time")
    if figures.rows == 0:
        notes.append("no telemetry is stored: no figure from telemetry can be computed")
        return notes
    if figures.first_contact_t is None:
        notes.append(
            "the session was never in contact: the contact figures (time to 3 mm, final "
            "errors, contact forces) cannot be computed"
        )
        return notes
    if figures.below_t is None:
        notes.append("time_to_e_below_3mm_s: e never fell below 3 mm in contact")
    for key, name in (("e", "final_e_m"), ("e_n", "final_e_n_m"), ("e_p", "final_e_p_m")):
        if not np.isfinite(figures.tail[key]).any():
            notes.append(f"{name}: no finite value in the last second in contact")
    if not np.isfinite(figures.tail["ratio"]).any():
        notes.append(
            "final_tau_over_fc_m: undefined in the whole last second in contact (F_c below "
            "its threshold, control.metrics.MIN_CONTACT_FORCE_FOR_RATIO)"
        )
    if figures.max_force == -math.inf:
        notes.append("max_contact_force_n: no finite measured contact force in contact")
    if figures.fc_count == 0:
        notes.append(
            "force_control_mean_n, force_control_std_n: no row in force control (IN_CONTACT "
            "and FORCE_MODE) with a finite F_c"
        )
    return notes
