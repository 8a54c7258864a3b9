"""What an orphaned worker leaves behind: its telemetry ring as a file, for the next start.

A server killed mid-session (SIGKILL, a crash) takes with it the recorder's not yet written
rows (up to ~1.2 s, server.recorder) and everything the worker produced after it, while the
worker, orphaned, stops the robot and ends (control.worker: 1 s and 10 s without the server's
heartbeat). The rows are still in the worker's mapping of the shared ring. So:

* the link records each worker it starts in a *tail directory* (:func:`record_worker`:
  ``<ring>.worker.json`` with the process id and its start time, so that a later process
  with the same id is never taken for it) and forgets it when the worker is stopped
  normally (:func:`forget_worker`);
* a worker that ends orphaned writes the rows its ring still holds to ``<ring>.tail.npy``
  (:func:`write_tail`: a temporary file, flushed to disk, then renamed, so that a reader never
  sees half a file);
* the next server start waits for orphans still running (server.tail_recovery reads each
  record with :func:`read_worker_record`, so that one it cannot read is set aside instead of
  stopping the start), then stores the tails' rows that its database lacks into their
  sessions and removes the files. :func:`worker_records` and :func:`live_orphans` are the
  strict forms (any unreadable record raises), for tools and tests.

The file is NumPy's ``.npy`` format of :data:`control.telemetry.TELEMETRY_DTYPE` rows in
sequence order (no pickle), ``seq`` numbering the ring of the server run that was killed.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np
import numpy.typing as npt

from control.errors import InvalidInput
from control.telemetry import TELEMETRY_DTYPE, TelemetryRing

TAIL_SUFFIX = ".tail.npy"
"""``<ring name><TAIL_SUFFIX>``: an orphaned worker's rows."""
WORKER_SUFFIX = ".worker.json"
"""``<ring name><WORKER_SUFFIX>``: a worker the link started and has not stopped."""


@dataclass(frozen=True)
class WorkerRecord:
    """A worker process the link started (:func:`record_worker`).

    Attributes:
        ring: the shared-memory name of its telemetry ring (names the files).
        pid: its process id.
        start_ticks: its start time in clock ticks after boot (``/proc/<pid>/stat`` field
            22), None where /proc does not say; a process with the same id and another
            start time is another process.
        path: the record's file.
    """

    ring: str
    pid: int
    start_ticks: int | None
    path: Path

    def running(self) -> bool:
        """Whether this very process still runs (not a zombie, not a reused id)."""
        ticks = process_start_ticks(self.pid)
        if ticks is None:
            return False
        return self.start_ticks is None or ticks == self.start_ticks


def process_start_ticks(pid: int) -> int | None:
    """The start time of process ``pid`` [clock ticks after boot], or None when it does not
    run (no such process, a zombie) or /proc cannot tell."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat.rsplit(")", 1)[-1].split()  # after the command name, which may hold spaces
    if len(fields) < 20 or fields[0] in ("Z", "X"):
        return None
    return int(fields[19])  # field 22 of the whole line: starttime


def tail_path(directory: Path, ring: str) -> Path:
    """Where the worker of ``ring`` writes its tail."""
    return Path(directory) / f"{ring}{TAIL_SUFFIX}"


def record_worker(directory: Path, ring: str, pid: int) -> Path:
    """Record that the worker ``pid`` of ``ring`` runs (the directory is created)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{ring}{WORKER_SUFFIX}"
    record = {"ring": ring, "pid": pid, "start_ticks": process_start_ticks(pid)}
    _replace(path, lambda out: out.write(json.dumps(record).encode()))
    return path


def forget_worker(directory: Path, ring: str) -> None:
    """The worker of ``ring`` was stopped normally: it is no orphan (no file: nothing to do)."""
    (Path(directory) / f"{ring}{WORKER_SUFFIX}").unlink(missing_ok=True)


def worker_records(directory: Path) -> list[WorkerRecord]:
    """Every worker record in ``directory`` (none when it does not exist).

    Raises:
        InvalidInput: a record that is not one (the message names the file).
    """
    return [read_worker_record(path) for path in record_paths(directory)]


def record_paths(directory: Path) -> list[Path]:
    """The worker record files in ``directory``, sorted (none when it does not exist)."""
    return sorted(Path(directory).glob(f"*{WORKER_SUFFIX}"))


def read_worker_record(path: Path) -> WorkerRecord:
    """One worker record file.

    Raises:
        InvalidInput: it is not one (the message names the file and what is wrong).
    """
    try:
        data = json.loads(Path(path).read_text())
        ring, pid, ticks = data["ring"], data["pid"], data["start_ticks"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InvalidInput(f"{path} is not a worker record: {exc}") from None
    if not isinstance(ring, str) or isinstance(pid, bool) or not isinstance(pid, int):
        raise InvalidInput(f"{path} is not a worker record: ring {ring!r}, pid {pid!r}")
    if ticks is not None and (isinstance(ticks, bool) or not isinstance(ticks, int)):
        raise InvalidInput(f"{path} is not a worker record: start_ticks {ticks!r}")
    return WorkerRecord(ring, pid, ticks, Path(path))


def live_orphans(directory: Path) -> list[WorkerRecord]:
    """The recorded workers that still run: orphans of a server that did not stop them
    (this server's own worker is recorded only once it starts)."""
    return [record for record in worker_records(directory) if record.running()]


def write_tail(ring: TelemetryRing, path: Path) -> int:
    """Write every row ``ring`` still holds to ``path`` (module docstring); returns how many.

    Raises:
        OSError: the file could not be written (the directory is gone, the disk is full).
    """
    rows = ring.read_since(max(0, ring.published - ring.capacity)).rows
    _replace(Path(path), lambda out: np.save(out, rows, allow_pickle=False))
    return len(rows)


def read_tail(path: Path) -> npt.NDArray[np.void]:
    """The rows of a tail file, checked: TELEMETRY_DTYPE, one dimension, ``seq`` strictly
    increasing, ``t_s`` finite.

    Raises:
        InvalidInput: the file is not such a tail (the message names it and what is wrong).
    """
    try:
        rows: npt.NDArray[np.void] = np.load(Path(path), allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise InvalidInput(f"{path} is not a telemetry tail: {exc}") from None
    if rows.dtype != TELEMETRY_DTYPE or rows.ndim != 1:
        raise InvalidInput(
            f"{path} is not a telemetry tail: dtype {rows.dtype}, shape {rows.shape}; a "
            "one-dimensional array of control.telemetry.TELEMETRY_DTYPE rows is expected"
        )
    if len(rows) and (np.any(np.diff(rows["seq"]) <= 0) or rows["seq"][0] < 0):
        raise InvalidInput(f"{path} is not a telemetry tail: seq is not increasing from >= 0")
    if not np.isfinite(rows["t_s"]).all():
        raise InvalidInput(f"{path} is not a telemetry tail: a row's t_s is not finite")
    return rows


def _replace(path: Path, write: Callable[[BinaryIO], object]) -> None:
    """Write ``path`` whole or not at all: ``write`` fills a temporary file, which is flushed
    to disk and then renamed."""
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(temporary, "wb") as out:
            write(out)
            out.flush()
            os.fsync(out.fileno())
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)
