"""``coilpilot audit verify``: check the event log's hash chain of a database, offline or live.

It walks every entry (server.db.events.verify_chain: ids without gaps, each ``prev_hash`` the
previous entry's hash, each hash recomputed from the entry's content, the chain head equal to
the last entry), prints the verdict, and exits 0 when the chain is intact, 1 when it is not
or cannot be checked (no database, no event log, a database error: the line says which).

``--expect-head HASH`` also checks an anchor: a head hash written down earlier (printed by
this command, or by ``GET /api/v1/audit/verify``) must still be an entry of the chain. A
chain alone cannot reveal a rewrite that recomputed every hash after the change; an anchor
kept outside the database can (docs/deploy.md: record the head with each backup).

The check only reads, and never takes a write lock, so it may run against the database of a
running console:

* SQLite: the file is opened read-only (``mode=ro``) in one deferred read transaction, a
  consistent snapshot of the whole log and its head (WAL lets the console keep writing; the
  server's own engine would start with ``BEGIN IMMEDIATE`` and stall the recorder).
* PostgreSQL: one ``REPEATABLE READ``, read-only transaction.

Wiring (server.cli): :func:`add_parser` adds the subcommand to the ``coilpilot`` parser and
:func:`run` executes it.
"""

from __future__ import annotations

import argparse
import re
import sqlite3
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO
from urllib.parse import quote

from sqlalchemy import Engine, create_engine, event, select
from sqlalchemy.exc import DBAPIError, SQLAlchemyError
from sqlmodel import Session, col

from control.errors import CoilPilotError, InvalidInput
from server.db.engine import POSTGRESQL_DRIVERS, make_engine, parse_url
from server.db.events import ChainVerdict, verify_chain
from server.db.models import EventLog
from server.settings import load_settings

_HASH = re.compile(r"[0-9a-f]{64}")


@dataclass(frozen=True)
class AuditResult:
    """What ``audit verify`` found.

    Attributes:
        ok: the chain is intact (and holds the expected head, when one was given).
        lines: the report, verdict first (what the command prints).
        verdict: the chain check's own result (None when the log could not be read).
    """

    ok: bool
    lines: tuple[str, ...]
    verdict: ChainVerdict | None


def add_parser(commands: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``audit verify [--data-dir DIR] [--database-url URL] [--expect-head HASH]`` to
    the ``coilpilot`` command's subparsers."""
    audit = commands.add_parser("audit", help="check the audit and event log")
    actions = audit.add_subparsers(dest="audit_command", required=True, metavar="ACTION")
    check = actions.add_parser(
        "verify",
        help="verify the event log's hash chain (exit 0 intact, 1 not)",
        description="Walk the hash-chained event log of the console's database "
        "(COILPILOT_DATABASE_URL, or the data directory's SQLite file) read-only, print the "
        "verdict and the head hash; exit 0 when the chain is intact, 1 when it is not or "
        "cannot be checked. Safe on a running console.",
    )
    check.add_argument("--data-dir", type=Path, default=None, help="data directory")
    check.add_argument("--database-url", default=None, help="SQLAlchemy URL (default SQLite)")
    check.add_argument(
        "--expect-head",
        default=None,
        metavar="HASH",
        help="a head hash recorded earlier: it must still be an entry of the chain",
    )


def run(args: argparse.Namespace, out: TextIO | None = None) -> int:
    """Execute ``audit verify`` for parsed ``args``; print the report to ``out`` (stdout);
    return the exit code (0 intact, 1 not intact or not checkable)."""
    stream = sys.stdout if out is None else out
    try:
        settings = load_settings(data_dir=args.data_dir, database_url=args.database_url)
        result = verify_database(settings.resolved_database_url, expect_head=args.expect_head)
    except CoilPilotError as exc:
        stream.write(f"coilpilot audit verify: {exc}\n")
        return 1
    stream.write("".join(line + "\n" for line in result.lines))
    return 0 if result.ok else 1


def verify_database(url: str, *, expect_head: str | None = None) -> AuditResult:
    """Check the event log of the database at ``url`` read-only (module docstring).

    Args:
        url: ``sqlite:///<file>`` or ``postgresql+psycopg://...``.
        expect_head: a head hash recorded earlier (64 lowercase hex digits), or None.

    Raises:
        InvalidInput: a bad URL, an in-memory database, or a malformed ``expect_head``.
    """
    if expect_head is not None:
        expect_head = expect_head.strip().lower()
        if not _HASH.fullmatch(expect_head):
            raise InvalidInput(
                f"--expect-head must be a head hash of 64 hexadecimal digits, got {expect_head!r}"
            )
    parsed = parse_url(url)
    shown = parsed.render_as_string(hide_password=True)
    try:
        engine = _read_only_engine(url)
    except _NotCheckable as exc:
        return AuditResult(False, (f"audit log NOT checked: {exc} ({shown})",), None)
    try:
        with Session(engine) as db:
            verdict = verify_chain(db)
            anchor_id = None
            if verdict.ok and expect_head is not None:
                anchor_id = db.execute(
                    select(col(EventLog.id)).where(col(EventLog.hash) == expect_head)
                ).scalar_one_or_none()
    except SQLAlchemyError as exc:
        problem = str(exc.orig if isinstance(exc, DBAPIError) else exc)
        return AuditResult(
            False,
            (
                f"audit log NOT checked: the database could not be read "
                f"({problem.splitlines()[0][:300]}; is it a CoilPilot database the console "
                f"has started on?) ({shown})",
            ),
            None,
        )
    finally:
        engine.dispose()
    return _report(verdict, shown, expect_head, anchor_id)


def _report(
    verdict: ChainVerdict, shown: str, expect_head: str | None, anchor_id: int | None
) -> AuditResult:
    if not verdict.ok:
        return AuditResult(
            False,
            (
                f"audit log NOT intact: {verdict.reason}",
                f"first bad entry: {verdict.first_bad_id}; entries good before it: "
                f"{verdict.rows}; last good hash: {verdict.head_hash}",
                f"database: {shown}",
            ),
            verdict,
        )
    lines = [
        f"audit log intact: {verdict.reason}",
        f"head hash: {verdict.head_hash}",
        f"database: {shown}",
    ]
    if expect_head is None:
        return AuditResult(True, tuple(lines), verdict)
    if anchor_id is None:
        return AuditResult(
            False,
            (
                f"audit log NOT intact: the head recorded earlier ({expect_head}) is no entry "
                "of this chain: the log was rewritten, or this is another console's database",
                *lines[1:],
            ),
            verdict,
        )
    lines.insert(
        1,
        f"expected head found: entry {anchor_id} of {verdict.rows} (entries after it were "
        "appended since)",
    )
    return AuditResult(True, tuple(lines), verdict)


class _NotCheckable(Exception):
    """The database cannot be opened for the check (the message says why)."""


def _read_only_engine(url: str) -> Engine:
    parsed = parse_url(url)
    if parsed.drivername in POSTGRESQL_DRIVERS:
        return make_engine(url).execution_options(
            isolation_level="REPEATABLE READ", postgresql_readonly=True
        )
    database = parsed.database or ""
    if database in ("", ":memory:") or parsed.query.get("mode") == "memory":
        raise InvalidInput("an in-memory SQLite database has no event log to verify")
    path = Path(database).expanduser().resolve()
    if not path.is_file():
        raise _NotCheckable(f"there is no database file at {path}")
    uri = f"file:{quote(str(path))}?mode=ro"

    def connect() -> sqlite3.Connection:
        return sqlite3.connect(uri, uri=True, check_same_thread=False)

    engine = create_engine("sqlite://", creator=connect)
    event.listen(engine, "connect", _autocommit_driver)
    event.listen(engine, "begin", _begin_deferred)
    return engine


def _autocommit_driver(dbapi_connection: Any, _record: Any) -> None:
    # sqlite3 would begin no transaction for SELECTs: each query would see its own snapshot
    # and a concurrent append could look like a broken head. _begin_deferred emits BEGIN.
    dbapi_connection.isolation_level = None


def _begin_deferred(connection: Any) -> None:
    connection.exec_driver_sql("BEGIN")
