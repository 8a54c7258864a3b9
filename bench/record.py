"""The recorder's figures with a real worker and a real database, as JSON (not a timed test).

Starts the worker on the paced twin and the recorder (server.recorder) on a fresh SQLite file
(or ``--database-url``), runs a full session from the start pose into force control for
``--seconds`` of wall time while recording, then reports:

* ``samples_expected``: rows the worker produced while the session was recorded;
* ``samples_stored``, ``lost_samples`` (expected − stored), ``sequence_gaps`` (missing seq
  ranges in the database), ``ring_lost`` (rows the ring overwrote before the recorder read
  them);
* ``bytes_stored`` and ``mb_per_30min`` (the database's growth scaled to 30 minutes);
* ``overview_ms``: a 2000-point overview of what was stored; ``overview_30min_ms``: the same
  only when the run lasted 30 minutes or more (otherwise null: docs/storage.md has the
  30-minute measurement on synthetic rows).

Run: ``.venv/bin/python -m bench.record [--seconds S] [--out FILE]`` or
``coilpilot bench record``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

from sqlmodel import Session

from bench.report import emit
from bench.session import prepare_and_plan, twin_setup
from control import controller as ctl
from control import session
from control.errors import CoilPilotError
from control.link import WorkerLink
from server import backends
from server.db.engine import make_engine, migrate
from server.db.models import Subject, TreatmentSession, User
from server.db.telemetry import overview, sequence_gaps, stored_rows
from server.recorder import Recorder
from sim.twin import TwinParams


def main(argv: list[str] | None = None) -> None:
    """Record for ``--seconds`` and print (and optionally write) the figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="wall time [s]")
    parser.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = parser.parse_args(argv)
    if not 2.0 <= args.seconds <= 7200.0:
        parser.error("--seconds must be in [2, 7200]")
    emit(measure(args.seconds), args.out)


def _treatment(engine: Any) -> int:
    """A user, a subject and a treatment session to record into; the session's id."""
    with Session(engine) as db:
        user = User(name="bench", role="operator")
        db.add(user)
        db.flush()
        subject = Subject(code="BENCH", created_by=_id(user.id))
        db.add(subject)
        db.flush()
        treatment = TreatmentSession(subject_id=_id(subject.id), operator_id=_id(user.id))
        db.add(treatment)
        db.commit()
        return _id(treatment.id)


def _id(value: int | None) -> int:
    if value is None:
        raise CoilPilotError("a stored row got no id")
    return value


def measure(seconds: float, database_url: str | None = None) -> dict[str, Any]:
    """The figures of one recorded run (module docstring)."""
    with tempfile.TemporaryDirectory() as folder:
        db_file = Path(folder) / "record.db"
        url = database_url or f"sqlite:///{db_file}"
        migrate(url)
        engine = make_engine(url)
        treatment_id = _treatment(engine)
        size_before = db_file.stat().st_size if db_file.exists() else 0
        params = TwinParams()
        setup = twin_setup(params)
        link = WorkerLink(backends.factory(backends.BackendSpec(twin=params, paced=True)))
        link.start()
        recorder = Recorder(engine, link)
        try:
            recorder.start()
            started = time.monotonic()
            prepare_and_plan(link, setup)
            first = recorder.begin(treatment_id)
            link.request(session.Confirm("bench", 1))
            time.sleep(max(0.0, seconds - (time.monotonic() - started)))
            end = recorder.end()
        finally:
            recorder.stop()
            link.close()
        stats = recorder.stats
        with Session(engine) as db:
            stored = stored_rows(db, treatment_id)
            gaps = sequence_gaps(db, treatment_id)
            t0 = time.perf_counter()
            points = overview(db, treatment_id, 2000)
            overview_ms = (time.perf_counter() - t0) * 1e3
        engine.dispose()
        expected = end - first
        duration_s = expected * ctl.ControllerParams().period_s
        grown = (
            sum(p.stat().st_size for p in Path(folder).glob("record.db*")) - size_before
            if database_url is None
            else None
        )
        return {
            "database": "sqlite" if database_url is None else "url",
            "seconds": round(duration_s, 3),
            "samples_expected": expected,
            "samples_stored": stored,
            "lost_samples": expected - stored,
            "sequence_gaps": len(gaps),
            "ring_lost": stats.lost,
            "write_errors": stats.errors,
            "bytes_stored": grown,
            "mb_per_30min": None
            if grown is None or duration_s <= 0
            else round(grown / duration_s * 1800 / 1e6, 1),
            "overview_points": len(points),
            "overview_ms": round(overview_ms, 1),
            "overview_30min_ms": round(overview_ms, 1) if duration_s >= 1800 else None,
        }


if __name__ == "__main__":
    main()
