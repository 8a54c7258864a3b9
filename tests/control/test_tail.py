"""control/tail.py: the orphaned worker's tail file and the link's worker records, on a real
shared-memory ring, real files and real processes."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from control import tail
from control.errors import InvalidInput
from control.telemetry import TELEMETRY_DTYPE, TelemetryRing


def _row(seq: int) -> tuple[object, ...]:
    row = np.zeros(1, TELEMETRY_DTYPE)
    row["seq"], row["t_s"], row["e_m"] = seq, seq * 0.002, np.nan
    return tuple(row[0].tolist())


@pytest.fixture
def ring():
    ring = TelemetryRing.create(64)
    yield ring
    ring.close()


def test_the_tail_is_every_row_the_ring_still_holds_in_sequence_order(ring, tmp_path: Path):
    for seq in range(150):  # lapped twice: rows 86..149 remain
        ring.write(seq, _row(seq))
    path = tail.tail_path(tmp_path, ring.name)
    assert tail.write_tail(ring, path) == 64
    rows = tail.read_tail(path)
    assert rows["seq"].tolist() == list(range(86, 150))
    assert np.allclose(rows["t_s"], rows["seq"] * 0.002) and np.isnan(rows["e_m"]).all()
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temporary left


def test_an_empty_ring_leaves_an_empty_tail(ring, tmp_path: Path):
    path = tmp_path / "x.tail.npy"
    assert tail.write_tail(ring, path) == 0
    assert len(tail.read_tail(path)) == 0


def test_a_failed_write_leaves_no_file_and_raises(ring, tmp_path: Path):
    with pytest.raises(OSError):
        tail.write_tail(ring, tmp_path / "gone" / "x.tail.npy")
    assert list(tmp_path.iterdir()) == []


def _save(path: Path, array: np.ndarray) -> Path:
    np.save(path, array, allow_pickle=True)
    return path


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda p: _save(p, np.zeros(3)), "dtype float64"),
        (lambda p: _save(p, np.zeros((2, 2), TELEMETRY_DTYPE)), r"shape \(2, 2\)"),
        (lambda p: _save(p, np.array([{"seq": 1}], dtype=object)), "not a telemetry tail"),
        (lambda p: p.write_bytes(b"\x93NUMPY half a header"), "not a telemetry tail"),
        (lambda p: p.write_bytes(b""), "not a telemetry tail"),
    ],
)
def test_a_file_that_is_not_a_tail_is_refused_with_what_is_wrong(tmp_path: Path, make, message):
    path = tmp_path / "x.tail.npy"
    make(path)
    with pytest.raises(InvalidInput, match=message):
        tail.read_tail(path)


@pytest.mark.parametrize(
    ("seq", "t_s", "message"),
    [
        ([3, 2, 4], [0.0, 0.1, 0.2], "not increasing"),
        ([1, 1, 2], [0.0, 0.1, 0.2], "not increasing"),
        ([-1, 0, 1], [0.0, 0.1, 0.2], "not increasing"),
        ([1, 2, 3], [0.0, np.nan, 0.2], "t_s is not finite"),
        ([1, 2, 3], [0.0, np.inf, 0.2], "t_s is not finite"),
    ],
)
def test_rows_out_of_order_or_without_a_time_are_refused(tmp_path: Path, seq, t_s, message):
    rows = np.zeros(3, TELEMETRY_DTYPE)
    rows["seq"], rows["t_s"] = seq, t_s
    path = _save(tmp_path / "x.tail.npy", rows)
    with pytest.raises(InvalidInput, match=message):
        tail.read_tail(path)


def test_a_recorded_worker_is_live_while_it_runs_and_forgotten_on_request(tmp_path: Path):
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        tail.record_worker(tmp_path / "tails", "psm_a", child.pid)
        (record,) = tail.worker_records(tmp_path / "tails")
        assert (record.ring, record.pid) == ("psm_a", child.pid)
        assert record.start_ticks == tail.process_start_ticks(child.pid) is not None
        assert tail.live_orphans(tmp_path / "tails") == [record]
        child.kill()
        child.wait(5)
        assert tail.process_start_ticks(child.pid) is None
        assert tail.live_orphans(tmp_path / "tails") == []
    finally:
        child.kill()
        child.wait(5)
    tail.forget_worker(tmp_path / "tails", "psm_a")
    tail.forget_worker(tmp_path / "tails", "psm_a")  # twice: nothing to do
    assert tail.worker_records(tmp_path / "tails") == []


def test_a_process_that_reuses_the_id_is_not_the_recorded_worker(tmp_path: Path):
    path = tail.record_worker(tmp_path, "psm_b", os.getpid())
    (record,) = tail.worker_records(tmp_path)
    assert record.running()
    path.write_text(f'{{"ring": "psm_b", "pid": {os.getpid()}, "start_ticks": 1}}')
    (other,) = tail.worker_records(tmp_path)
    assert not other.running()


@pytest.mark.parametrize(
    "text",
    [
        "not json",
        "{}",
        '{"ring": 3, "pid": 1, "start_ticks": null}',
        '{"ring": "r", "pid": true, "start_ticks": null}',
        '{"ring": "r", "pid": 1, "start_ticks": "soon"}',
        "[]",
    ],
)
def test_a_worker_record_that_is_not_one_is_refused_naming_the_file(tmp_path: Path, text):
    (tmp_path / f"r{tail.WORKER_SUFFIX}").write_text(text)
    with pytest.raises(InvalidInput, match=f"r{tail.WORKER_SUFFIX} is not a worker record"):
        tail.worker_records(tmp_path)


def test_no_directory_means_no_records(tmp_path: Path):
    assert tail.worker_records(tmp_path / "never made") == []
