"""The append-only, hash-chained event log: every entry carries the hash of the one before.

Entry ``n`` (ids 1, 2, 3, ... without gaps) stores ``prev_hash`` = entry ``n − 1``'s hash
(:data:`GENESIS_HASH` for entry 1) and::

    hash = sha256(prev_hash + canonical_json({"id", "t_utc", "t_mono_ns", "user_id",
                                              "treatment_id", "kind", "payload"})).hexdigest()

(:func:`entry_hash`; canonical JSON: sorted keys, no spaces, UTF-8, no NaN; ``t_utc`` as
ISO 8601 UTC with microseconds). Changing any field of any entry, removing or reordering
entries breaks the chain at that entry; the one-row table ``event_chain_head`` records the
newest id and hash, so rows removed from the end show too (:func:`verify_chain`). The chain
proves the log consistent, not authentic: someone able to rewrite every row and the head can
rebuild it; export :attr:`ChainVerdict.head_hash` somewhere else (a signed report, a second
system) to anchor it.

Appends serialize on the head row: ``SELECT ... FOR UPDATE`` on PostgreSQL; on SQLite every
transaction already holds the write lock from its ``BEGIN IMMEDIATE`` (server.db.engine).
The entry becomes part of the caller's transaction: it is stored when the caller commits,
together with the change it records, or not at all. The migrations also make the database
refuse UPDATE and DELETE on ``event_log`` (and TRUNCATE on PostgreSQL).
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import select, update
from sqlmodel import Session, col

from control.errors import InvalidInput
from server.db.models import EventChainHead, EventLog, utc_now

GENESIS_HASH = "0" * 64
"""``prev_hash`` of the first entry."""

HEAD_ID = 1
"""The id of the single ``event_chain_head`` row."""

MAX_KIND_LENGTH = 64

_VERIFY_BATCH = 1000


@dataclass(frozen=True)
class ChainVerdict:
    """What :func:`verify_chain` found.

    Attributes:
        ok: every entry is intact, in order, and the head matches the last one.
        rows: entries checked and found good (all of them when ``ok``).
        first_bad_id: the id of the first entry that fails (for rows missing at the end: the
            first missing id), None when ``ok``.
        reason: what is wrong, or a one-line summary when ``ok``.
        head_hash: the hash of the last good entry (:data:`GENESIS_HASH` for none).
    """

    ok: bool
    rows: int
    first_bad_id: int | None
    reason: str
    head_hash: str


def canonical_json(value: Any) -> str:
    """``value`` as canonical JSON (sorted keys, no spaces, UTF-8, NaN and inf refused).

    Raises:
        InvalidInput: ``value`` is not JSON (an unsupported type, a non-finite float, mixed
            key types).
    """
    try:
        return json.dumps(
            value, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False
        )
    except (TypeError, ValueError) as exc:
        raise InvalidInput(f"event payload must be JSON with finite numbers: {exc}") from None


def entry_hash(
    prev_hash: str,
    *,
    id: int,
    t_utc: datetime,
    t_mono_ns: int,
    user_id: int | None,
    treatment_id: int | None,
    kind: str,
    payload: dict[str, Any],
) -> str:
    """The chain hash of one entry (module docstring), lowercase hex SHA-256."""
    body = canonical_json(
        {
            "id": id,
            "t_utc": t_utc.astimezone(UTC).isoformat(timespec="microseconds"),
            "t_mono_ns": t_mono_ns,
            "user_id": user_id,
            "treatment_id": treatment_id,
            "kind": kind,
            "payload": payload,
        }
    )
    return hashlib.sha256((prev_hash + body).encode("utf-8")).hexdigest()


def append_event(
    session: Session,
    *,
    kind: str,
    payload: dict[str, Any],
    user_id: int | None = None,
    treatment_id: int | None = None,
    t_mono_ns: int | None = None,
) -> EventLog:
    """Append one entry to the chain in ``session``'s transaction (the caller commits).

    Args:
        session: the caller's session; the entry is flushed, not committed.
        kind: what happened, 1-64 characters (e.g. ``"session.state"``).
        payload: the details, a JSON object (stored as its canonical JSON round trip: tuples
            become lists).
        user_id / treatment_id: who and which session, if any (foreign keys).
        t_mono_ns: the monotonic time of the event [ns]; None: ``time.monotonic_ns()`` now.

    Raises:
        InvalidInput: an empty or too long ``kind``, a payload that is not a JSON object, a
            negative ``t_mono_ns``.
    """
    if not isinstance(kind, str) or not 1 <= len(kind) <= MAX_KIND_LENGTH:
        raise InvalidInput(f"kind must be a string of 1-{MAX_KIND_LENGTH} characters: {kind!r}")
    if not isinstance(payload, dict):
        raise InvalidInput(f"payload must be a dict (a JSON object), got {type(payload).__name__}")
    stored_payload: dict[str, Any] = json.loads(canonical_json(payload))
    for name, value in (("user_id", user_id), ("treatment_id", treatment_id)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, int)):
            raise InvalidInput(f"{name} must be an integer id or None, got {value!r}")
    if t_mono_ns is None:
        t_mono_ns = time.monotonic_ns()
    elif isinstance(t_mono_ns, bool) or not isinstance(t_mono_ns, int) or t_mono_ns < 0:
        raise InvalidInput(f"t_mono_ns must be an integer >= 0 [ns], got {t_mono_ns!r}")

    head = session.execute(
        select(col(EventChainHead.last_id), col(EventChainHead.last_hash))
        .where(col(EventChainHead.id) == HEAD_ID)
        .with_for_update()
    ).one_or_none()
    if head is None:  # a schema made by metadata.create_all instead of the migrations
        session.add(EventChainHead(id=HEAD_ID, last_id=0, last_hash=GENESIS_HASH))
        session.flush()
        last_id, last_hash = 0, GENESIS_HASH
    else:
        last_id, last_hash = int(head.last_id), str(head.last_hash)

    entry = EventLog(
        id=last_id + 1,
        t_utc=utc_now(),
        t_mono_ns=t_mono_ns,
        user_id=user_id,
        treatment_id=treatment_id,
        kind=kind,
        payload=stored_payload,
        prev_hash=last_hash,
        hash="",
    )
    entry.hash = entry_hash(
        last_hash,
        id=entry.id,
        t_utc=entry.t_utc,
        t_mono_ns=t_mono_ns,
        user_id=user_id,
        treatment_id=treatment_id,
        kind=kind,
        payload=stored_payload,
    )
    session.add(entry)
    session.flush()
    session.execute(
        update(EventChainHead)
        .where(col(EventChainHead.id) == HEAD_ID)
        .values(last_id=entry.id, last_hash=entry.hash)
    )
    return entry


def verify_chain(session: Session) -> ChainVerdict:
    """Check every entry of the log in id order, and the head (module docstring).

    Reads the stored rows (never the session's cached objects), in batches.
    """
    expected_id, prev_hash = 1, GENESIS_HASH
    rows = session.execute(
        select(
            col(EventLog.id),
            col(EventLog.t_utc),
            col(EventLog.t_mono_ns),
            col(EventLog.user_id),
            col(EventLog.treatment_id),
            col(EventLog.kind),
            col(EventLog.payload),
            col(EventLog.prev_hash),
            col(EventLog.hash),
        )
        .order_by(col(EventLog.id))
        .execution_options(yield_per=_VERIFY_BATCH)
    )
    for row in rows:
        good = expected_id - 1
        if row.id != expected_id:
            rows.close()
            return ChainVerdict(
                False,
                good,
                row.id,
                f"entry {row.id} follows entry {good}: entries {expected_id}..{row.id - 1} "
                "are missing or the entries were renumbered",
                prev_hash,
            )
        if row.prev_hash != prev_hash:
            rows.close()
            return ChainVerdict(
                False,
                good,
                row.id,
                f"entry {row.id}'s prev_hash is not entry {good}'s hash "
                "(entries changed, swapped or inserted)",
                prev_hash,
            )
        recomputed = entry_hash(
            row.prev_hash,
            id=row.id,
            t_utc=row.t_utc,
            t_mono_ns=row.t_mono_ns,
            user_id=row.user_id,
            treatment_id=row.treatment_id,
            kind=row.kind,
            payload=row.payload,
        )
        if recomputed != row.hash:
            rows.close()
            return ChainVerdict(
                False,
                good,
                row.id,
                f"entry {row.id}'s hash does not match its content (a field or the hash was "
                "changed)",
                prev_hash,
            )
        expected_id, prev_hash = expected_id + 1, row.hash
    count = expected_id - 1
    head = session.execute(
        select(col(EventChainHead.last_id), col(EventChainHead.last_hash)).where(
            col(EventChainHead.id) == HEAD_ID
        )
    ).one_or_none()
    head_id, head_hash = (0, GENESIS_HASH) if head is None else (head.last_id, head.last_hash)
    if head_id != count or head_hash != prev_hash:
        if head_id > count:  # the first entry the head counts but the log lacks
            first_bad = count + 1
        elif head_id < count:  # the first entry beyond the head
            first_bad = head_id + 1
        else:  # the last entry is not the one the head recorded
            first_bad = count
        return ChainVerdict(
            False,
            min(count, first_bad - 1),
            first_bad,
            f"the chain head records {head_id} entries ending in {head_hash[:12]}..., the log "
            f"has {count} ending in {prev_hash[:12]}... (entries removed from the end, or the "
            "head changed)",
            prev_hash,
        )
    return ChainVerdict(True, count, None, f"{count} entries, chain intact", prev_hash)
