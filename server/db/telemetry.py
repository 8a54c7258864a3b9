"""Session telemetry at the full 500 Hz: chunks of consecutive rows, compressed.

A chunk (:class:`~server.db.models.TelemetryChunk`) holds consecutive rows of
:data:`control.telemetry.TELEMETRY_DTYPE` of one treatment session (at most
:data:`MAX_CHUNK_ROWS`; the recorder writes about one per write interval). Its ``codec`` names
how ``data`` is encoded; this version reads both codecs and writes :data:`CODEC`:

* :data:`CODEC` (``f32-delta-shuffle-xz/1``): the measured and derived float fields
  (:data:`ROUNDED_FIELDS`: poses, markers, wrenches, metrics, cycle times) are stored as
  float32, each value rounded to the nearest float32 (ties to even): a relative change of at
  most 2⁻²⁴ ≈ 6·10⁻⁸ (below float32's normal range, 1.2·10⁻³⁸, an absolute one of at most
  2⁻¹⁵⁰ ≈ 7·10⁻⁴⁶); NaN stays NaN (its payload is not kept), ±inf and ±0 stay. A finite value
  beyond float32's range (|x| ≥ 3.4028235·10³⁸ + half an ulp) is never turned into inf: encoding
  refuses it (:class:`TelemetryFormatError` naming the field). Every other field (sequence and
  cycle numbers, both clocks, the codes, flags, the tracker frame) is kept bit for bit; those in
  :data:`DELTA_FIELDS` are stored as the difference of their bit pattern from the previous
  row's (modulo 2⁶⁴; the first row's from 0). Then the byte shuffle below, then xz (LZMA2
  preset :data:`XZ_PRESET`, CRC-32 check, so damaged data is refused, not misread).
* :data:`LOSSLESS_CODEC` (``shuffle-zlib/1``, the first format): every field as it is, the
  byte shuffle, zlib level :data:`ZLIB_LEVEL`; decoding gives the rows back bit for bit (NaN
  payloads included). :func:`write_chunk` still writes it for a chunk that :data:`CODEC`
  cannot hold (a finite value beyond float32's range), so such a chunk is stored, exactly.

The byte shuffle lays the rows out column by column and within a column byte plane by byte
plane: for every field, in the dtype's order, for every element of the field (``tcp_pose`` has
6), for every byte of the stored value (little-endian), that byte of every row. Neighbouring
samples share their sign, exponent and high mantissa bytes, so the planes of those bytes
compress to almost nothing; the low mantissa bytes of measured values are noise and stay.
``layout`` is the fingerprint of the dtype (:data:`LAYOUT`): a chunk written with another row
layout is refused, not misread.

``summary`` holds two raw rows, the field-wise minimum and maximum over the chunk's values as
stored (NaN ignored; for ``flags``: the bits set in every row and in any row), so that
:func:`overview` reads no chunk data at all. With :data:`CODEC` these are the rounded values:
the envelope is exactly the extremes of what :func:`read_rows` returns, and since rounding is
monotone each is the float32 rounding of the true extreme. ``seq_first``/``seq_last`` and
``t_first``/``t_last`` (exact) are indexed columns: the seq range finds overlaps and gaps, the
time range finds the chunks of a window.

Loss is visible: :func:`sequence_gaps` lists every missing sequence number range between the
session's ``first_seq`` and ``last_seq`` (or the stored ends).
"""

from __future__ import annotations

import hashlib
import logging
import lzma
import math
import zlib
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from sqlalchemy import func, select
from sqlmodel import Session, col

from control.errors import CoilPilotError, InvalidInput
from control.telemetry import TELEMETRY_DTYPE
from server.db.models import TelemetryChunk, TreatmentSession

_log = logging.getLogger(__name__)

CODEC = "f32-delta-shuffle-xz/1"
"""The encoding of :attr:`TelemetryChunk.data` written by this version (module docstring)."""

LOSSLESS_CODEC = "shuffle-zlib/1"
"""The bit-exact encoding: read, and written for a chunk :data:`CODEC` cannot hold."""

ROUNDED_FIELDS = (
    "tcp_pose",
    "coil_marker",
    "head_marker",
    "target_pose",
    "wrench_cmd",
    "wrench_meas",
    "e_m",
    "e_n_m",
    "e_p_m",
    "theta_rad",
    "force_cmd_n",
    "force_meas_n",
    "tau_over_fc_m",
    "cycle_s",
    "compute_s",
    "late_s",
    "tracker_to_command_s",
)
"""The float64 fields :data:`CODEC` stores as float32; every other field is kept exactly."""

DELTA_FIELDS = ("seq", "t_s", "mono_s", "cycle", "tracker_frame")
"""The exact fields :data:`CODEC` stores as bit-pattern differences from the previous row."""

LAYOUT = hashlib.sha256(repr(TELEMETRY_DTYPE.descr).encode()).hexdigest()[:16]
"""Fingerprint of the row layout (:data:`TELEMETRY_DTYPE`'s fields, types, shapes)."""

MAX_CHUNK_ROWS = 10_000
"""Most rows in one chunk (20 s at 500 Hz)."""

ZLIB_LEVEL = 6
"""zlib level of :data:`LOSSLESS_CODEC`."""

XZ_PRESET = 0
"""xz (LZMA2) preset of :data:`CODEC` (the fastest; higher ones gain little, docs/storage.md)."""

_FLOAT32 = np.dtype("<f4")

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
minimum and maximum of those rows as stored (NaN ignored, NaN when every row is NaN; ``flags``:
``min`` has the bits set in every row, ``max`` the bits set in any row)."""


class TelemetryFormatError(CoilPilotError):
    """Telemetry a codec cannot hold, or a stored chunk that cannot be decoded.

    Raised for a finite value beyond float32's range in a rounded field (encoding with
    :data:`CODEC`), an unknown codec, another row layout, or damaged data.
    """


@dataclass(frozen=True)
class _Column:
    """One field as a codec stores it: ``lanes`` values of ``stored`` per row."""

    name: str
    shape: tuple[int, ...]
    lanes: int
    stored: np.dtype[np.generic]
    delta: bool


@dataclass(frozen=True)
class _Codec:
    """A chunk format: its columns, then its compressor."""

    columns: tuple[_Column, ...]
    compress: Callable[[bytes], bytes]
    decompress: Callable[[bytes], bytes]

    @property
    def row_bytes(self) -> int:
        return sum(column.lanes * column.stored.itemsize for column in self.columns)


def _columns(rounded: tuple[str, ...], delta: tuple[str, ...]) -> tuple[_Column, ...]:
    columns = []
    for name in TELEMETRY_DTYPE.names or ():
        field = TELEMETRY_DTYPE[name]
        stored = _FLOAT32 if name in rounded else field.base
        columns.append(_Column(name, field.shape, math.prod(field.shape), stored, name in delta))
    return tuple(columns)


def _zlib(raw: bytes) -> bytes:
    return zlib.compress(raw, ZLIB_LEVEL)


def _unzlib(data: bytes) -> bytes:
    try:
        return zlib.decompress(data)
    except zlib.error as exc:
        raise TelemetryFormatError(f"telemetry chunk data is damaged: {exc}") from None


def _xz(raw: bytes) -> bytes:
    return lzma.compress(raw, format=lzma.FORMAT_XZ, check=lzma.CHECK_CRC32, preset=XZ_PRESET)


def _unxz(data: bytes) -> bytes:
    try:
        return lzma.decompress(data, format=lzma.FORMAT_XZ)
    except lzma.LZMAError as exc:
        raise TelemetryFormatError(f"telemetry chunk data is damaged: {exc}") from None


_LOSSLESS_COLUMNS = _columns((), ())
_CODECS = {
    CODEC: _Codec(_columns(ROUNDED_FIELDS, DELTA_FIELDS), _xz, _unxz),
    LOSSLESS_CODEC: _Codec(_LOSSLESS_COLUMNS, _zlib, _unzlib),
}


def _codec(name: str, error: type[CoilPilotError]) -> _Codec:
    codec = _CODECS.get(name)
    if codec is None:
        raise error(f"unknown telemetry codec {name!r}; known: {', '.join(map(repr, _CODECS))}")
    return codec


def _bits(itemsize: int) -> np.dtype[np.generic]:
    return np.dtype(f"<u{itemsize}")


def _to_float32(
    values: npt.NDArray[np.float64], name: str, seq: npt.NDArray[np.int64]
) -> npt.NDArray[np.float32]:
    """``values`` (rows first) rounded to the nearest float32; a finite value that would
    become inf is refused."""
    # Overflow is checked below; underflow is the documented rounding; NaN stays NaN.
    with np.errstate(over="ignore", under="ignore", invalid="ignore"):
        narrow = values.astype(_FLOAT32)
    beyond = np.isinf(narrow) & np.isfinite(values)
    if beyond.any():
        where = tuple(int(i) for i in np.argwhere(beyond)[0])
        raise TelemetryFormatError(
            f"telemetry field {name} holds {float(values[where])!r} at seq {int(seq[where[0]])}, "
            f"beyond float32's range (±{float(np.finfo(np.float32).max):.8g}): codec {CODEC!r} "
            f"stores {name} as float32 and would turn it into inf"
        )
    return narrow


def round_rows(rows: npt.NDArray[np.void]) -> npt.NDArray[np.void]:
    """``rows`` as :data:`CODEC` stores them: a copy with every value of
    :data:`ROUNDED_FIELDS` rounded to the nearest float32 (and widened back), the rest as is.

    Raises:
        TelemetryFormatError: a finite value beyond float32's range (its field and seq named).
    """
    stored = rows.copy()
    for name in ROUNDED_FIELDS:
        stored[name] = _to_float32(rows[name], name, rows["seq"])
    return stored


def encode_rows(rows: npt.NDArray[np.void], codec: str = CODEC) -> bytes:
    """The ``data`` of a chunk holding ``rows`` (a 1-D TELEMETRY_DTYPE array) in ``codec``
    (module docstring).

    Raises:
        InvalidInput: an unknown codec.
        TelemetryFormatError: with :data:`CODEC`, a finite value beyond float32's range in a
            rounded field (its field and seq named).
    """
    spec = _codec(codec, InvalidInput)
    n = len(rows)
    planes = []
    for column in spec.columns:
        values = rows[column.name].reshape(n, column.lanes)
        if values.dtype != column.stored:
            values = _to_float32(values, column.name, rows["seq"])
        bits = np.ascontiguousarray(values).view(_bits(column.stored.itemsize))
        if column.delta:  # modulo 2**bits: unsigned array arithmetic wraps, exactly reversible
            bits = np.concatenate([bits[:1], bits[1:] - bits[:-1]])
        planes.append(
            bits.view(np.uint8).reshape(n, column.lanes, column.stored.itemsize).transpose(1, 2, 0)
        )
    return spec.compress(b"".join(plane.tobytes() for plane in planes))


def decode_rows(data: bytes, n_rows: int, codec: str = CODEC) -> npt.NDArray[np.void]:
    """The ``n_rows`` rows encoded in ``data`` by :func:`encode_rows` with ``codec``.

    Returns:
        (n_rows,) TELEMETRY_DTYPE: bit for bit what was encoded, but for :data:`CODEC`'s
        rounded fields, which hold the float32 values widened to float64.

    Raises:
        TelemetryFormatError: an unknown codec, or ``data`` damaged or not holding ``n_rows``
            rows.
    """
    spec = _codec(codec, TelemetryFormatError)
    raw = spec.decompress(data)
    if len(raw) != n_rows * spec.row_bytes:
        raise TelemetryFormatError(
            f"telemetry chunk data holds {len(raw)} bytes, {n_rows} rows need "
            f"{n_rows * spec.row_bytes}"
        )
    rows = np.empty(n_rows, dtype=TELEMETRY_DTYPE)
    offset = 0
    for column in spec.columns:
        itemsize = column.stored.itemsize
        size = n_rows * column.lanes * itemsize
        planes = np.frombuffer(raw, dtype=np.uint8, count=size, offset=offset)
        bits = (
            np.ascontiguousarray(planes.reshape(column.lanes, itemsize, n_rows).transpose(2, 0, 1))
            .view(_bits(itemsize))
            .reshape(n_rows, column.lanes)
        )
        if column.delta:
            bits = np.cumsum(bits, axis=0, dtype=bits.dtype)
        with np.errstate(invalid="ignore"):  # float32 -> float64 is exact; a NaN stays NaN
            rows[column.name] = bits.view(column.stored).reshape((n_rows, *column.shape))
        offset += size
    return rows


def summarize_rows(rows: npt.NDArray[np.void]) -> npt.NDArray[np.void]:
    """Two rows: the field-wise minimum and maximum of ``rows`` (the chunk ``summary``)."""
    summary = np.zeros(2, dtype=TELEMETRY_DTYPE)
    for column in _LOSSLESS_COLUMNS:
        low, high = _reducers(column)
        summary[column.name][0] = low.reduce(rows[column.name], axis=0)
        summary[column.name][1] = high.reduce(rows[column.name], axis=0)
    return summary


def _reducers(column: _Column) -> tuple[np.ufunc, np.ufunc]:
    if column.name == "flags":
        return np.bitwise_and, np.bitwise_or
    if column.stored.kind == "f":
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

    The chunk is written with :data:`CODEC` (the rounded fields as float32, module docstring);
    a chunk holding a finite value beyond float32's range in a rounded field is written with
    :data:`LOSSLESS_CODEC` instead (logged as a warning), so it is kept exactly rather than
    refused or turned into inf. Chunk writes of one session serialize on its row (``FOR
    UPDATE`` on PostgreSQL; the write lock on SQLite), so the overlap check holds under
    concurrent writers.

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
    try:
        stored, codec = round_rows(rows), CODEC
    except TelemetryFormatError as exc:
        _log.warning(
            "telemetry seq %d..%d of treatment session %d written as %r: %s",
            first,
            last,
            treatment_id,
            LOSSLESS_CODEC,
            exc,
        )
        stored, codec = rows, LOSSLESS_CODEC
    t_s = rows["t_s"]
    chunk = TelemetryChunk(
        treatment_id=treatment_id,
        seq_first=first,
        seq_last=last,
        t_first=float(t_s.min()),
        t_last=float(t_s.max()),
        codec=codec,
        layout=LAYOUT,
        data=encode_rows(stored, codec),
        summary=summarize_rows(stored).tobytes(),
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

    Rows of :data:`CODEC` chunks hold their rounded fields as the float32 values widened to
    float64 (module docstring); everything else is as written.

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
        if chunk.codec not in _CODECS or chunk.layout != LAYOUT:
            raise TelemetryFormatError(
                f"telemetry chunk {chunk.id} is {chunk.codec!r} with layout {chunk.layout!r}; "
                f"this version reads {' or '.join(map(repr, _CODECS))} with layout {LAYOUT!r}"
            )
        try:
            rows = decode_rows(chunk.data, chunk.seq_last - chunk.seq_first + 1, chunk.codec)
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
    for column in _LOSSLESS_COLUMNS:
        low, high = _reducers(column)
        out["min"][column.name] = low.reduceat(envelope[:, 0][column.name], starts, axis=0)
        out["max"][column.name] = high.reduceat(envelope[:, 1][column.name], starts, axis=0)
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
