"""Session telemetry at the full 500 Hz: chunks of consecutive rows, compressed losslessly.

A chunk (:class:`~server.db.models.TelemetryChunk`) holds consecutive rows of
:data:`control.telemetry.TELEMETRY_DTYPE` of one treatment session (at most
:data:`MAX_CHUNK_ROWS`; the recorder writes about one per write interval). Its ``data``
(codec :data:`CODEC`) is zlib (level :data:`ZLIB_LEVEL`) of the rows laid out column by
column with the bytes of each value shuffled into planes: for every field, in the dtype's
order, for every element of the field (``tcp_pose`` has 6), for every byte of the value,
that byte of every row. Neighbouring samples share their sign, exponent and high mantissa
bytes, so the planes of those bytes compress to almost nothing; the low mantissa bytes of
measured values are noise and stay as they are. Decoding gives the rows back bit for bit
(NaN payloads included). ``layout`` is the fingerprint of the dtype (:data:`LAYOUT`): a chunk
written with another row layout is refused, not misread.

``summary`` holds two raw rows, the field-wise minimum and maximum over the chunk (NaN
ignored; for ``flags``: the bits set in every row and in any row), so that :func:`overview`
reads no chunk data at all. ``seq_first``/``seq_last`` and ``t_first``/``t_last`` are
indexed columns: the seq range finds overlaps and gaps, the time range finds the chunks of a
window.

Loss is visible: :func:`sequence_gaps` lists every missing sequence number range between the
session's ``first_seq`` and ``last_seq`` (or the stored ends).
"""

from __future__ import annotations

import hashlib
import math
import zlib
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from sqlalchemy import func, select
from sqlmodel import Session, col

from control.errors import CoilPilotError, InvalidInput
from control.telemetry import TELEMETRY_DTYPE
from server.db.models import TelemetryChunk, TreatmentSession

CODEC = "shuffle-zlib/1"
"""The encoding of :attr:`TelemetryChunk.data` written by this version (module docstring)."""

LAYOUT = hashlib.sha256(repr(TELEMETRY_DTYPE.descr).encode()).hexdigest()[:16]
"""Fingerprint of the row layout (:data:`TELEMETRY_DTYPE`'s fields, types, shapes)."""

MAX_CHUNK_ROWS = 10_000
"""Most rows in one chunk (20 s at 500 Hz)."""

ZLIB_LEVEL = 6

OVERVIEW_DTYPE = np.dtype(
    [
        ("seq_first", "<i8"),
        ("seq_last", "<i8"),
        ("t_first", "<f8"),
        ("t_last", "<f8"),
        ("rows", "<i8"),
        ("min", TELEMETRY_DTYPE),
        ("max", TELEMETRY_DTYPE),
    ]
)
"""One point of :func:`overview`: a span of stored rows and their field-wise envelope.

``seq_first``/``seq_last``, ``t_first``/``t_last`` [s]: the span; ``rows``: rows stored in it
(fewer than ``seq_last − seq_first + 1`` when rows are missing); ``min``/``max``: field-wise
minimum and maximum of those rows (NaN ignored, NaN when every row is NaN; ``flags``: ``min``
has the bits set in every row, ``max`` the bits set in any row)."""


class TelemetryFormatError(CoilPilotError):
    """A stored chunk cannot be decoded: unknown codec, another row layout, or damaged data."""


@dataclass(frozen=True)
class _Field:
    name: str
    base: np.dtype[np.generic]
    shape: tuple[int, ...]
    lanes: int


_FIELDS = tuple(
    _Field(
        name,
        TELEMETRY_DTYPE[name].base,
        TELEMETRY_DTYPE[name].shape,
        math.prod(TELEMETRY_DTYPE[name].shape),
    )
    for name in TELEMETRY_DTYPE.names or ()
)


def encode_rows(rows: npt.NDArray[np.void]) -> bytes:
    """The ``data`` of a chunk holding ``rows`` (a 1-D TELEMETRY_DTYPE array; module
    docstring)."""
    n = len(rows)
    planes = []
    for field in _FIELDS:
        values = np.ascontiguousarray(rows[field.name])
        planes.append(
            values.view(np.uint8).reshape(n, field.lanes, field.base.itemsize).transpose(1, 2, 0)
        )
    raw = b"".join(plane.tobytes() for plane in planes)
    return zlib.compress(raw, ZLIB_LEVEL)


def decode_rows(data: bytes, n_rows: int) -> npt.NDArray[np.void]:
    """The ``n_rows`` rows encoded in ``data`` by :func:`encode_rows`, bit for bit.

    Raises:
        TelemetryFormatError: ``data`` is not zlib or does not hold ``n_rows`` rows.
    """
    try:
        raw = zlib.decompress(data)
    except zlib.error as exc:
        raise TelemetryFormatError(f"telemetry chunk data is damaged: {exc}") from None
    if len(raw) != n_rows * TELEMETRY_DTYPE.itemsize:
        raise TelemetryFormatError(
            f"telemetry chunk data holds {len(raw)} bytes, {n_rows} rows need "
            f"{n_rows * TELEMETRY_DTYPE.itemsize}"
        )
    rows = np.empty(n_rows, dtype=TELEMETRY_DTYPE)
    offset = 0
    for field in _FIELDS:
        size = n_rows * field.lanes * field.base.itemsize
        planes = np.frombuffer(raw, dtype=np.uint8, count=size, offset=offset)
        values = planes.reshape(field.lanes, field.base.itemsize, n_rows).transpose(2, 0, 1)
        rows[field.name] = (
            np.ascontiguousarray(values).view(field.base).reshape((n_rows, *field.shape))
        )
        offset += size
    return rows


def summarize_rows(rows: npt.NDArray[np.void]) -> npt.NDArray[np.void]:
    """Two rows: the field-wise minimum and maximum of ``rows`` (the chunk ``summary``)."""
    summary = np.zeros(2, dtype=TELEMETRY_DTYPE)
    for field in _FIELDS:
        low, high = _reducers(field)
        summary[field.name][0] = low.reduce(rows[field.name], axis=0)
        summary[field.name][1] = high.reduce(rows[field.name], axis=0)
    return summary


def _reducers(field: _Field) -> tuple[np.ufunc, np.ufunc]:
    if field.name == "flags":
        return np.bitwise_and, np.bitwise_or
    if field.base.kind == "f":
        return np.fmin, np.fmax  # NaN ignored unless every value is NaN; never a warning
    return np.minimum, np.maximum


def _check_rows(rows: object) -> npt.NDArray[np.void]:
    if not isinstance(rows, np.ndarray) or rows.dtype != TELEMETRY_DTYPE or rows.ndim != 1:
        what = (
            f"dtype {rows.dtype}, shape {rows.shape}"
            if isinstance(rows, np.ndarray)
            else type(rows).__name__
        )
        raise InvalidInput(f"rows must be a 1-D array of TELEMETRY_DTYPE, got {what}")
    if not 1 <= len(rows) <= MAX_CHUNK_ROWS:
        raise InvalidInput(f"a chunk holds 1 to {MAX_CHUNK_ROWS} rows, got {len(rows)}")
    seq = rows["seq"]
    jumps = np.flatnonzero(np.diff(seq) != 1)
    if jumps.size:
        i = int(jumps[0])
        raise InvalidInput(
            f"rows must have consecutive seq: seq {int(seq[i])} is followed by "
            f"{int(seq[i + 1])} at row {i + 1} (write each consecutive run as its own chunk)"
        )
    if int(seq[0]) < 0:
        raise InvalidInput(f"seq must be >= 0, got {int(seq[0])}")
    if not np.all(np.isfinite(rows["t_s"])):
        raise InvalidInput("rows' t_s must be finite (the chunk's time range is indexed)")
    return rows


def _check_id(treatment_id: object) -> int:
    if isinstance(treatment_id, bool) or not isinstance(treatment_id, int):
        raise InvalidInput(f"treatment_id must be an integer id, got {treatment_id!r}")
    return treatment_id


def _require_session(session: Session, treatment_id: int, *, lock: bool = False) -> None:
    query = select(col(TreatmentSession.id)).where(col(TreatmentSession.id) == treatment_id)
    if session.execute(query.with_for_update() if lock else query).first() is None:
        raise InvalidInput(f"no treatment session with id {treatment_id}")


def write_chunk(session: Session, treatment_id: int, rows: npt.NDArray[np.void]) -> TelemetryChunk:
    """Store consecutive telemetry rows of a treatment session as one chunk (flushed; the
    caller commits).

    Chunk writes of one session serialize on its row (``FOR UPDATE`` on PostgreSQL; the write
    lock on SQLite), so the overlap check holds under concurrent writers.

    Args:
        session: the caller's session.
        treatment_id: the session the rows belong to.
        rows: (N,) TELEMETRY_DTYPE, 1 ≤ N ≤ MAX_CHUNK_ROWS, ``seq`` consecutive (+1 each),
            ``t_s`` finite.

    Raises:
        InvalidInput: not such an array, a gap in ``seq``, rows that overlap a stored chunk of
            the session, or no such session.
    """
    treatment_id = _check_id(treatment_id)
    rows = _check_rows(rows)
    first, last = int(rows["seq"][0]), int(rows["seq"][-1])
    _require_session(session, treatment_id, lock=True)
    # Stored chunks are disjoint: the one starting last at or before `last` is the only one
    # that can overlap [first, last].
    before = session.execute(
        select(col(TelemetryChunk.seq_first), col(TelemetryChunk.seq_last))
        .where(col(TelemetryChunk.treatment_id) == treatment_id)
        .where(col(TelemetryChunk.seq_first) <= last)
        .order_by(col(TelemetryChunk.seq_first).desc())
        .limit(1)
    ).first()
    if before is not None and before.seq_last >= first:
        raise InvalidInput(
            f"rows seq {first}..{last} overlap the stored chunk seq "
            f"{before.seq_first}..{before.seq_last} of treatment session {treatment_id}"
        )
    t_s = rows["t_s"]
    chunk = TelemetryChunk(
        treatment_id=treatment_id,
        seq_first=first,
        seq_last=last,
        t_first=float(t_s.min()),
        t_last=float(t_s.max()),
        codec=CODEC,
        layout=LAYOUT,
        data=encode_rows(rows),
        summary=summarize_rows(rows).tobytes(),
    )
    session.add(chunk)
    session.flush()
    return chunk


def _check_time(value: float | None, name: str) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise InvalidInput(f"{name} must be a finite time [s] or None, got {value!r}")
    return float(value)


def read_rows(
    session: Session,
    treatment_id: int,
    *,
    t_from: float | None = None,
    t_to: float | None = None,
) -> npt.NDArray[np.void]:
    """The stored rows of a session in sequence order, optionally those with
    ``t_from ≤ t_s ≤ t_to`` [s] only.

    Raises:
        InvalidInput: no such session, a non-finite bound, ``t_from > t_to``.
        TelemetryFormatError: a chunk that cannot be decoded (its id in the message).
    """
    treatment_id = _check_id(treatment_id)
    low, high = _check_time(t_from, "t_from"), _check_time(t_to, "t_to")
    if low is not None and high is not None and low > high:
        raise InvalidInput(f"t_from must be <= t_to, got {low} > {high}")
    _require_session(session, treatment_id)
    query = (
        select(
            col(TelemetryChunk.id),
            col(TelemetryChunk.seq_first),
            col(TelemetryChunk.seq_last),
            col(TelemetryChunk.codec),
            col(TelemetryChunk.layout),
            col(TelemetryChunk.data),
        )
        .where(col(TelemetryChunk.treatment_id) == treatment_id)
        .order_by(col(TelemetryChunk.seq_first))
    )
    if low is not None:
        query = query.where(col(TelemetryChunk.t_last) >= low)
    if high is not None:
        query = query.where(col(TelemetryChunk.t_first) <= high)
    parts = []
    for chunk in session.execute(query):
        if chunk.codec != CODEC or chunk.layout != LAYOUT:
            raise TelemetryFormatError(
                f"telemetry chunk {chunk.id} is {chunk.codec!r} with layout {chunk.layout!r}; "
                f"this version reads {CODEC!r} with layout {LAYOUT!r}"
            )
        try:
            rows = decode_rows(chunk.data, chunk.seq_last - chunk.seq_first + 1)
        except TelemetryFormatError as exc:
            raise TelemetryFormatError(f"telemetry chunk {chunk.id}: {exc}") from None
        if low is not None or high is not None:
            t_s = rows["t_s"]
            keep = np.ones(len(rows), dtype=bool)
            if low is not None:
                keep &= t_s >= low
            if high is not None:
                keep &= t_s <= high
            rows = rows[keep]
        parts.append(rows)
    if not parts:
        return np.empty(0, dtype=TELEMETRY_DTYPE)
    return np.concatenate(parts)


def overview(session: Session, treatment_id: int, points: int) -> npt.NDArray[np.void]:
    """A decimated view of a whole session: at most ``points`` spans with their envelope.

    Reads only the chunk summaries (no chunk data), so its cost grows with the number of
    chunks, not rows. The spans are groups of consecutive chunks in sequence order, as equal
    in count as they divide; with fewer chunks than ``points``, one span per chunk (for more
    detail, :func:`read_rows` of a time window).

    Returns:
        (M,) :data:`OVERVIEW_DTYPE`, M = min(points, chunks stored), in sequence order; the
        first span starts at the first stored row and the last ends at the last.

    Raises:
        InvalidInput: no such session, ``points`` not an integer ≥ 1.
    """
    treatment_id = _check_id(treatment_id)
    if isinstance(points, bool) or not isinstance(points, int) or points < 1:
        raise InvalidInput(f"points must be an integer >= 1, got {points!r}")
    _require_session(session, treatment_id)
    chunks = session.execute(
        select(
            col(TelemetryChunk.seq_first),
            col(TelemetryChunk.seq_last),
            col(TelemetryChunk.t_first),
            col(TelemetryChunk.t_last),
            col(TelemetryChunk.summary),
        )
        .where(col(TelemetryChunk.treatment_id) == treatment_id)
        .order_by(col(TelemetryChunk.seq_first))
    ).all()
    n = len(chunks)
    out = np.zeros(min(points, n), dtype=OVERVIEW_DTYPE)
    if n == 0:
        return out
    seq_first = np.array([c.seq_first for c in chunks], dtype=np.int64)
    seq_last = np.array([c.seq_last for c in chunks], dtype=np.int64)
    t_first = np.array([c.t_first for c in chunks], dtype=np.float64)
    t_last = np.array([c.t_last for c in chunks], dtype=np.float64)
    summaries = b"".join(c.summary for c in chunks)
    if len(summaries) != 2 * n * TELEMETRY_DTYPE.itemsize:
        raise TelemetryFormatError(
            f"telemetry summaries of treatment session {treatment_id} have another row layout"
        )
    envelope = np.frombuffer(summaries, dtype=TELEMETRY_DTYPE).reshape(n, 2)
    starts = (np.arange(len(out)) * n) // len(out)
    out["seq_first"] = np.minimum.reduceat(seq_first, starts)
    out["seq_last"] = np.maximum.reduceat(seq_last, starts)
    out["t_first"] = np.fmin.reduceat(t_first, starts)
    out["t_last"] = np.fmax.reduceat(t_last, starts)
    out["rows"] = np.add.reduceat(seq_last - seq_first + 1, starts)
    for field in _FIELDS:
        low, high = _reducers(field)
        out["min"][field.name] = low.reduceat(envelope[:, 0][field.name], starts, axis=0)
        out["max"][field.name] = high.reduceat(envelope[:, 1][field.name], starts, axis=0)
    return out


def stored_rows(session: Session, treatment_id: int) -> int:
    """How many telemetry rows of the session are stored.

    Raises:
        InvalidInput: no such session.
    """
    treatment_id = _check_id(treatment_id)
    _require_session(session, treatment_id)
    total = session.execute(
        select(
            func.coalesce(
                func.sum(col(TelemetryChunk.seq_last) - col(TelemetryChunk.seq_first) + 1), 0
            )
        ).where(col(TelemetryChunk.treatment_id) == treatment_id)
    ).scalar_one()
    return int(total)


def sequence_gaps(session: Session, treatment_id: int) -> list[tuple[int, int]]:
    """The missing sequence numbers of a session's telemetry, as inclusive ranges.

    The expected range is the session's ``first_seq``..``last_seq`` where set, else the first
    and last stored row; an empty list proves that every row of it is stored. With bounds set
    and nothing stored, the whole range is missing.

    Raises:
        InvalidInput: no such session.
    """
    treatment_id = _check_id(treatment_id)
    bounds = session.execute(
        select(col(TreatmentSession.first_seq), col(TreatmentSession.last_seq)).where(
            col(TreatmentSession.id) == treatment_id
        )
    ).first()
    if bounds is None:
        raise InvalidInput(f"no treatment session with id {treatment_id}")
    spans = session.execute(
        select(col(TelemetryChunk.seq_first), col(TelemetryChunk.seq_last))
        .where(col(TelemetryChunk.treatment_id) == treatment_id)
        .order_by(col(TelemetryChunk.seq_first))
    ).all()
    gaps: list[tuple[int, int]] = []
    expected: int | None = bounds.first_seq
    for span in spans:
        if expected is None:
            expected = span.seq_first
        if span.seq_first > expected:
            gaps.append((expected, span.seq_first - 1))
        expected = max(expected, span.seq_last + 1)
    if bounds.last_seq is not None:
        start = expected if expected is not None else bounds.last_seq + 1
        if start <= bounds.last_seq:
            gaps.append((start, bounds.last_seq))
    return gaps
