"""At start: wait for orphaned workers, then store the telemetry they left behind.

A server killed mid-session loses the recorder's unwritten rows and everything after; its
worker, orphaned, stops the robot, ends, and writes the rows its ring still holds to a tail
file (control.tail). The next start, before its own worker:

1. :func:`wait_for_orphans`: a recorded worker that still runs is waited for (it ends
   :data:`control.worker.ORPHAN_AFTER_S` after the server's last heartbeat, its clean-up
   bounded by :data:`control.worker.CLEANUP_LIMIT_S`); one that outlives that is killed
   (SIGKILL, logged: it has stopped the robot long before, and the robot's watchdog stops the
   program) so that it never drives the robot next to the new worker;
2. :func:`recover_tails`: each tail's rows are matched to the sessions recorded on that ring
   (``TreatmentSession.telemetry_ring``, within ``first_seq``..``last_seq``); the rows the
   database lacks are stored as chunks, an interrupted session's ``last_seq`` becomes the
   last row's, and ``session.tail_recovered`` is logged. The file is removed only after the
   commit; a file that cannot be read is renamed ``*.bad`` and logged, never deleted.

Nothing here moves the robot; a worker record whose process is gone is removed.
"""

from __future__ import annotations

import logging
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
from sqlalchemy import Engine
from sqlmodel import Session, col, select

from control import tail
from control.errors import CoilPilotError
from control.worker import CLEANUP_LIMIT_S, ORPHAN_AFTER_S
from server.db.events import append_event
from server.db.models import TelemetryChunk, TreatmentSession
from server.db.telemetry import write_chunk

_log = logging.getLogger("uvicorn.error")

TAIL_DIR_NAME = "worker-tails"
"""The tail directory inside the console's data directory."""
ORPHAN_WAIT_S = ORPHAN_AFTER_S + CLEANUP_LIMIT_S + 5.0
"""[s] the longest an orphan may still run at start before it is killed: its own end
(10 s after the last heartbeat), its bounded clean-up (15 s) and 5 s for the tail file."""
KILL_WAIT_S = 2.0
"""[s] how long a killed orphan is given to be gone before its record is judged (a process
that SIGKILL has not ended by then keeps its record for the next start)."""
CHUNK_ROWS = 500
"""Rows per stored chunk (as the recorder: 1 s at 500 Hz)."""


@dataclass(frozen=True)
class Recovered:
    """One session's rows taken from a tail file.

    Attributes:
        treatment_id: the session.
        rows: rows stored (0: it lacked none).
        seq_first, seq_last: the first and last stored sequence numbers (None if no row).
        source: the tail file's name.
    """

    treatment_id: int
    rows: int
    seq_first: int | None
    seq_last: int | None
    source: str


def wait_for_orphans(directory: Path, timeout_s: float = ORPHAN_WAIT_S) -> list[str]:
    """Wait for the recorded workers that still run (module docstring, step 1); returns what
    happened to each, in words (logged too). Records of workers that ended without a tail
    are removed; a record that cannot be read is kept as ``*.bad`` and the start goes on.
    """
    messages = []
    deadline = time.monotonic() + timeout_s
    records = []
    for path in tail.record_paths(directory):
        try:
            records.append(tail.read_worker_record(path))
        except CoilPilotError as exc:  # kept aside, never deleted, and the start goes on
            path.replace(path.with_name(f"{path.name}.bad"))
            messages.append(f"{exc} (kept as {path.name}.bad)")
            _log.error("%s", messages[-1])
    for record in (r for r in records if r.running()):
        _log.warning(
            "the worker %d of the last run (ring %s) still runs: waiting up to %.0f s for it "
            "to stop the robot and end",
            record.pid,
            record.ring,
            max(0.0, deadline - time.monotonic()),
        )
        while record.running() and time.monotonic() < deadline:
            time.sleep(0.1)
        if record.running():
            try:
                os.kill(record.pid, signal.SIGKILL)
            except ProcessLookupError:  # it ended just now
                message = f"the orphaned worker {record.pid} ended"
            except PermissionError as exc:
                message = (
                    f"the orphaned worker {record.pid} outlived {timeout_s:.0f} s and could "
                    f"not be killed ({exc}): stop it by hand before moving the robot"
                )
            else:
                message = f"the orphaned worker {record.pid} outlived {timeout_s:.0f} s: killed"
                # SIGKILL is delivered asynchronously: on a loaded machine the process ran on
                # for a moment, and its record was then kept although it had been killed.
                killed_by = time.monotonic() + KILL_WAIT_S
                while record.running() and time.monotonic() < killed_by:
                    time.sleep(0.01)
            _log.error("%s", message)
        else:
            message = f"the orphaned worker {record.pid} ended"
            _log.info("%s", message)
        messages.append(message)
    for record in records:
        if not record.running() and not tail.tail_path(directory, record.ring).exists():
            record.path.unlink(missing_ok=True)
    return messages


def recover_tails(engine: Engine, directory: Path) -> list[Recovered]:
    """Store what the tail files in ``directory`` hold that the database lacks (module
    docstring, step 2); returns what was taken, per session."""
    recovered: list[Recovered] = []
    for path in sorted(Path(directory).glob(f"*{tail.TAIL_SUFFIX}")):
        ring = path.name.removesuffix(tail.TAIL_SUFFIX)
        try:
            rows = tail.read_tail(path)
            taken = _store(engine, ring, rows, path.name)
        except CoilPilotError as exc:
            bad = path.with_name(f"{path.name}.bad")
            path.replace(bad)
            _log.error("telemetry tail %s not recovered (kept as %s): %s", path, bad.name, exc)
            continue
        for item in taken:
            _log.warning(
                "treatment session %d: %d telemetry rows recovered from the orphaned worker's "
                "tail %s (seq %s..%s)",
                item.treatment_id,
                item.rows,
                path.name,
                item.seq_first,
                item.seq_last,
            )
        recovered.extend(taken)
        path.unlink()
        (Path(directory) / f"{ring}{tail.WORKER_SUFFIX}").unlink(missing_ok=True)
    return recovered


def _store(engine: Engine, ring: str, rows: npt.NDArray[np.void], source: str) -> list[Recovered]:
    """Store the missing rows of every session of ``ring`` in one transaction."""
    taken: list[Recovered] = []
    with Session(engine) as db:
        sessions = db.exec(
            select(TreatmentSession)
            .where(col(TreatmentSession.telemetry_ring) == ring)
            .where(col(TreatmentSession.first_seq).is_not(None))
            .order_by(col(TreatmentSession.id))
        ).all()
        for treatment in sessions:
            if treatment.id is None:  # a stored row always has one (for the type checker)
                continue
            missing = _missing(db, treatment, rows)
            for part in _runs(missing):
                write_chunk(db, treatment.id, part)
            first = int(missing["seq"][0]) if len(missing) else None
            last = int(missing["seq"][-1]) if len(missing) else None
            if last is not None and treatment.last_seq is None and treatment.interrupted:
                treatment.last_seq = last  # the orphan's last row: the recording's real end
                db.add(treatment)
            if len(missing):
                append_event(
                    db,
                    kind="session.tail_recovered",
                    payload={
                        "rows": len(missing),
                        "seq_first": first,
                        "seq_last": last,
                        "source": source,
                    },
                    treatment_id=treatment.id,
                )
            taken.append(Recovered(treatment.id, len(missing), first, last, source))
        db.commit()
    return taken


def _missing(
    db: Session, treatment: TreatmentSession, rows: npt.NDArray[np.void]
) -> npt.NDArray[np.void]:
    """The rows of ``treatment``'s range that no stored chunk of it holds."""
    seq = rows["seq"]
    high = np.inf if treatment.last_seq is None else treatment.last_seq
    keep = (seq >= treatment.first_seq) & (seq <= high)
    spans = db.exec(
        select(col(TelemetryChunk.seq_first), col(TelemetryChunk.seq_last)).where(
            col(TelemetryChunk.treatment_id) == treatment.id
        )
    ).all()
    if spans:  # stored chunks are disjoint: the last one starting at or before each row
        firsts = np.array([first for first, _ in spans])
        order = np.argsort(firsts)
        firsts, lasts = firsts[order], np.array([last for _, last in spans])[order]
        index = np.searchsorted(firsts, seq, side="right") - 1
        covered = (index >= 0) & (seq <= lasts[np.maximum(index, 0)])
        keep &= ~covered
    return rows[keep]


def _runs(rows: npt.NDArray[np.void]) -> list[npt.NDArray[np.void]]:
    """``rows`` cut into consecutive runs of at most :data:`CHUNK_ROWS`."""
    if not len(rows):
        return []
    breaks = np.flatnonzero(np.diff(rows["seq"]) != 1) + 1
    return [
        part[start : start + CHUNK_ROWS]
        for part in np.split(rows, breaks)
        for start in range(0, len(part), CHUNK_ROWS)
    ]
