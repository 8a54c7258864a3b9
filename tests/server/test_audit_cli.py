"""``coilpilot audit verify`` (server.audit_cli): an intact chain exits 0 with its head; an
entry edited in the SQLite file, a re-hashed edit, a removed last entry or a whole rewrite
(with an anchor) exits 1 naming the first bad entry; the check only reads and works while
the console holds the write lock."""

from __future__ import annotations

import argparse
import datetime
import io
import json
import sqlite3
from pathlib import Path

import pytest
from sqlmodel import Session

from control.errors import InvalidInput
from server import audit_cli
from server.db.engine import make_engine, migrate
from server.db.events import GENESIS_HASH, append_event, entry_hash
from server.db.models import UTCDateTime

ENTRIES = 6


@pytest.fixture
def database(tmp_path: Path) -> Path:
    path = tmp_path / "coilpilot.db"
    url = f"sqlite:///{path}"
    migrate(url)
    engine = make_engine(url)
    with Session(engine) as db:
        for index in range(ENTRIES):
            append_event(db, kind="test.entry", payload={"index": index, "force_n": 4.5})
        db.commit()
    engine.dispose()
    return path


def _verify(path: Path, *extra: str) -> tuple[int, str]:
    parser = argparse.ArgumentParser(prog="coilpilot")
    audit_cli.add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["audit", "verify", "--database-url", f"sqlite:///{path}", *extra])
    out = io.StringIO()
    code = audit_cli.run(args, out)
    return code, out.getvalue()


def _head(path: Path) -> str:
    with sqlite3.connect(path) as raw:
        return str(raw.execute("SELECT last_hash FROM event_chain_head").fetchone()[0])


def _tamper(path: Path, *statements: str) -> None:
    """Edit the file as someone with write access to it would: drop the append-only triggers,
    change rows."""
    raw = sqlite3.connect(path)
    try:
        triggers = [
            r[0] for r in raw.execute("SELECT name FROM sqlite_master WHERE type = 'trigger'")
        ]
        assert triggers, "the log is expected to carry append-only triggers"
        for name in triggers:
            raw.execute(f"DROP TRIGGER {name}")
        for statement in statements:
            raw.execute(statement)
        raw.commit()
    finally:
        raw.close()


def test_an_intact_chain_exits_0_with_its_head_hash(database):
    code, text = _verify(database)
    assert code == 0, text
    assert text.splitlines()[0] == f"audit log intact: {ENTRIES} entries, chain intact"
    assert f"head hash: {_head(database)}" in text


def test_an_entry_edited_in_the_file_is_detected(database):
    _tamper(database, 'UPDATE event_log SET payload = \'{"force_n":45.5,"index":2}\' WHERE id = 3')
    code, text = _verify(database)
    assert code == 1
    assert text.startswith("audit log NOT intact: entry 3's hash does not match its content")
    assert "first bad entry: 3; entries good before it: 2" in text


def test_an_edit_with_its_hash_recomputed_breaks_the_next_link(database):
    with sqlite3.connect(database) as raw:
        row = raw.execute(
            "SELECT t_utc, t_mono_ns, kind, prev_hash FROM event_log WHERE id = 3"
        ).fetchone()
    t_utc = UTCDateTime().process_result_value(datetime.datetime.fromisoformat(row[0]), None)
    forged = {"force_n": 45.5, "index": 2}
    rehashed = entry_hash(
        row[3],
        id=3,
        t_utc=t_utc,
        t_mono_ns=row[1],
        user_id=None,
        treatment_id=None,
        kind=row[2],
        payload=forged,
    )
    _tamper(
        database,
        f"UPDATE event_log SET payload = '{json.dumps(forged)}', hash = '{rehashed}' WHERE id = 3",
    )
    code, text = _verify(database)
    assert code == 1
    assert "entry 4's prev_hash is not entry 3's hash" in text


def test_a_removed_last_entry_is_detected_by_the_head(database):
    _tamper(database, f"DELETE FROM event_log WHERE id = {ENTRIES}")
    code, text = _verify(database)
    assert code == 1
    assert "the chain head records 6 entries" in text and f"first bad entry: {ENTRIES}" in text


def test_a_rewritten_chain_is_caught_only_by_the_recorded_head(database):
    anchor = _head(database)
    with sqlite3.connect(database) as raw:
        rows = raw.execute(
            "SELECT id, t_utc, t_mono_ns, kind, payload FROM event_log ORDER BY id"
        ).fetchall()
    prev = GENESIS_HASH
    statements = []
    for entry_id, t_text, t_mono_ns, kind, payload_text in rows:
        payload = json.loads(payload_text)
        if entry_id == 2:
            payload["force_n"] = 0.5
        t_utc = UTCDateTime().process_result_value(datetime.datetime.fromisoformat(t_text), None)
        digest = entry_hash(
            prev,
            id=entry_id,
            t_utc=t_utc,
            t_mono_ns=t_mono_ns,
            user_id=None,
            treatment_id=None,
            kind=kind,
            payload=payload,
        )
        statements.append(
            f"UPDATE event_log SET payload = '{json.dumps(payload)}', prev_hash = '{prev}', "
            f"hash = '{digest}' WHERE id = {entry_id}"
        )
        prev = digest
    statements.append(f"UPDATE event_chain_head SET last_hash = '{prev}'")
    _tamper(database, *statements)
    assert _verify(database)[0] == 0  # a consistent forgery: the chain alone cannot tell
    code, text = _verify(database, "--expect-head", anchor)
    assert code == 1
    assert f"the head recorded earlier ({anchor}) is no entry of this chain" in text


def test_an_anchor_in_the_chain_passes_after_more_entries(database):
    anchor = _head(database)
    engine = make_engine(f"sqlite:///{database}")
    with Session(engine) as db:
        append_event(db, kind="test.entry", payload={"index": 99})
        db.commit()
    engine.dispose()
    code, text = _verify(database, "--expect-head", anchor.upper())
    assert code == 0, text
    assert f"expected head found: entry {ENTRIES} of {ENTRIES + 1}" in text


def test_the_check_reads_only_and_works_while_the_console_holds_the_write_lock(database):
    before = database.read_bytes()
    writer = sqlite3.connect(database, isolation_level=None)
    try:
        writer.execute("BEGIN IMMEDIATE")
        writer.execute("UPDATE event_chain_head SET last_id = last_id")
        code, text = _verify(database)
    finally:
        writer.execute("ROLLBACK")
        writer.close()
    assert code == 0, text
    assert database.read_bytes() == before


def test_a_missing_file_or_a_database_without_a_log_is_not_checkable(tmp_path):
    code, text = _verify(tmp_path / "nothing.db")
    assert code == 1
    assert text.startswith("audit log NOT checked: there is no database file at")
    empty = tmp_path / "empty.db"
    sqlite3.connect(empty).close()
    code, text = _verify(empty)
    assert code == 1
    assert "could not be read (no such table: event_log" in text


def test_a_malformed_anchor_or_an_in_memory_database_is_refused(database):
    code, text = _verify(database, "--expect-head", "abc")
    assert code == 1 and "64 hexadecimal digits" in text
    with pytest.raises(InvalidInput, match="in-memory"):
        audit_cli.verify_database("sqlite://")
