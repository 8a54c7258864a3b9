"""server/tail_recovery.py on a real SQLite database, real tail files and real processes: an
orphaned worker's rows go to the sessions of their ring that lack them, exactly once, and
nothing is ever thrown away."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import Engine
from sqlmodel import Session, select
from support.db import subject_database

from control import tail
from control.telemetry import TELEMETRY_DTYPE
from server import tail_recovery
from server.db.events import verify_chain
from server.db.models import EventLog, Subject, TreatmentSession, User
from server.db.telemetry import read_rows, sequence_gaps, stored_rows, write_chunk


def rows(first: int, end: int) -> np.ndarray:
    out = np.zeros(end - first, TELEMETRY_DTYPE)
    out["seq"] = np.arange(first, end)
    out["t_s"] = out["seq"] * 0.002
    out["force_meas_n"] = 5.0
    return out


@pytest.fixture
def engine(tmp_path: Path):
    (tmp_path / "db").mkdir()  # the tails are tmp_path's only other files
    engine, _, _ = subject_database(tmp_path / "db" / "tails.db")
    yield engine
    engine.dispose()


def session(
    engine: Engine,
    ring: str | None,
    first: int,
    stored: tuple[int, int] | None,
    *,
    last: int | None = None,
    interrupted: bool = True,
) -> int:
    with Session(engine) as db:
        subject = db.exec(select(Subject)).one()
        user = db.exec(select(User)).one()
        treatment = TreatmentSession(
            subject_id=subject.id,
            operator_id=user.id,
            first_seq=first,
            last_seq=last,
            telemetry_ring=ring,
            interrupted=interrupted,
        )
        db.add(treatment)
        db.commit()
        assert treatment.id is not None
        if stored is not None:
            for start in range(stored[0], stored[1], 500):
                write_chunk(db, treatment.id, rows(start, min(start + 500, stored[1])))
            db.commit()
        return treatment.id


def test_an_interrupted_sessions_lost_tail_is_stored_and_its_range_closed(engine, tmp_path):
    killed = session(engine, "psm_run1", first=100, stored=(100, 1350))
    np.save(tmp_path / f"psm_run1{tail.TAIL_SUFFIX}", rows(0, 6000))
    (tmp_path / f"psm_run1{tail.WORKER_SUFFIX}").write_text("{}")
    (recovered,) = tail_recovery.recover_tails(engine, tmp_path)
    assert recovered == tail_recovery.Recovered(
        killed, 6000 - 1350, 1350, 5999, f"psm_run1{tail.TAIL_SUFFIX}"
    )
    with Session(engine) as db:
        treatment = db.get(TreatmentSession, killed)
        assert treatment is not None and treatment.last_seq == 5999
        assert sequence_gaps(db, killed) == []
        assert stored_rows(db, killed) == 5900
        np.testing.assert_array_equal(read_rows(db, killed)["seq"], np.arange(100, 6000))
        (event,) = db.exec(select(EventLog).where(EventLog.kind == "session.tail_recovered"))
        assert event.treatment_id == killed
        assert event.payload == {
            "rows": 4650,
            "seq_first": 1350,
            "seq_last": 5999,
            "source": f"psm_run1{tail.TAIL_SUFFIX}",
        }
        assert verify_chain(db).ok
    assert list(tmp_path.glob("psm_run1*")) == []  # taken: the files go
    assert tail_recovery.recover_tails(engine, tmp_path) == []  # and nothing is taken twice


def test_only_the_sessions_of_the_tails_ring_and_only_what_they_lack_are_filled(engine, tmp_path):
    ended = session(engine, "psm_run1", 0, (0, 400), last=449, interrupted=False)  # 50 lost
    killed = session(engine, "psm_run1", 450, (450, 900))
    other = session(engine, "psm_run0", 0, (0, 300))  # an older run: seq counts another ring
    np.save(tmp_path / f"psm_run1{tail.TAIL_SUFFIX}", rows(200, 1000))
    taken = {r.treatment_id: r for r in tail_recovery.recover_tails(engine, tmp_path)}
    assert set(taken) == {ended, killed}
    assert (taken[ended].rows, taken[ended].seq_first, taken[ended].seq_last) == (50, 400, 449)
    assert (taken[killed].rows, taken[killed].seq_first, taken[killed].seq_last) == (100, 900, 999)
    with Session(engine) as db:
        assert sequence_gaps(db, ended) == [] and db.get(TreatmentSession, ended).last_seq == 449
        assert db.get(TreatmentSession, killed).last_seq == 999
        assert stored_rows(db, other) == 300 and db.get(TreatmentSession, other).last_seq is None


def test_a_tail_with_no_session_of_its_ring_is_removed_having_changed_nothing(engine, tmp_path):
    kept = session(engine, "psm_run0", 0, (0, 300))
    np.save(tmp_path / f"psm_none{tail.TAIL_SUFFIX}", rows(0, 1000))
    assert tail_recovery.recover_tails(engine, tmp_path) == []
    assert list(tmp_path.glob("*.*")) == []
    with Session(engine) as db:
        assert stored_rows(db, kept) == 300


def test_a_tail_that_cannot_be_read_is_kept_aside_and_the_others_still_taken(engine, tmp_path):
    killed = session(engine, "psm_good", 0, (0, 500))
    (tmp_path / f"psm_bad{tail.TAIL_SUFFIX}").write_bytes(b"\x93NUMPY truncated")
    np.save(tmp_path / f"psm_good{tail.TAIL_SUFFIX}", rows(0, 800))
    (recovered,) = tail_recovery.recover_tails(engine, tmp_path)
    assert (recovered.treatment_id, recovered.rows) == (killed, 300)
    assert [p.name for p in tmp_path.glob("*.*")] == [f"psm_bad{tail.TAIL_SUFFIX}.bad"]
    assert (tmp_path / f"psm_bad{tail.TAIL_SUFFIX}.bad").read_bytes() == b"\x93NUMPY truncated"


def test_a_failed_database_write_keeps_the_tail_for_the_next_start(engine, tmp_path, monkeypatch):
    killed = session(engine, "psm_run1", 0, (0, 500))
    path = tmp_path / f"psm_run1{tail.TAIL_SUFFIX}"
    np.save(path, rows(0, 900))

    def refuse(*args: object) -> None:
        raise OSError("disk I/O error")

    monkeypatch.setattr(tail_recovery, "write_chunk", refuse)
    with pytest.raises(OSError, match="disk I/O error"):
        tail_recovery.recover_tails(engine, tmp_path)
    assert path.exists()
    monkeypatch.undo()
    (recovered,) = tail_recovery.recover_tails(engine, tmp_path)
    assert (recovered.treatment_id, recovered.rows) == (killed, 400)


def test_a_live_orphan_is_waited_for_and_one_that_outlives_the_wait_is_killed(tmp_path):
    quick = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(0.5)"])
    stuck = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    try:
        tail.record_worker(tmp_path, "psm_quick", quick.pid)
        tail.record_worker(tmp_path, "psm_stuck", stuck.pid)
        tail.record_worker(tmp_path, "psm_gone", 2**22 + 7)  # above pid_max: never runs
        messages = tail_recovery.wait_for_orphans(tmp_path, timeout_s=3.0)
        assert stuck.wait(5) == -9
        assert messages == [
            f"the orphaned worker {quick.pid} ended",
            f"the orphaned worker {stuck.pid} outlived 3 s: killed",
        ]
        assert tail.worker_records(tmp_path) == []  # none ran or left a tail: all removed
    finally:
        for child in (quick, stuck):
            child.kill()
            child.wait(5)


def test_the_record_of_a_worker_that_left_a_tail_stays_until_the_tail_is_taken(engine, tmp_path):
    tail.record_worker(tmp_path, "psm_run1", 2**22 + 7)
    np.save(tmp_path / f"psm_run1{tail.TAIL_SUFFIX}", rows(0, 10))
    assert tail_recovery.wait_for_orphans(tmp_path, timeout_s=1.0) == []
    assert len(tail.worker_records(tmp_path)) == 1
    tail_recovery.recover_tails(engine, tmp_path)
    assert list(tmp_path.glob("*.*")) == []


def test_a_worker_record_that_cannot_be_read_is_kept_aside_and_the_start_goes_on(tmp_path):
    (tmp_path / f"psm_x{tail.WORKER_SUFFIX}").write_text("not json")
    (message,) = tail_recovery.wait_for_orphans(tmp_path, timeout_s=1.0)
    assert "is not a worker record" in message and "kept as" in message
    assert [p.name for p in tmp_path.glob("*.*")] == [f"psm_x{tail.WORKER_SUFFIX}.bad"]
