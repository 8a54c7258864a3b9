"""The telemetry ring: rows come back in sequence order, a reader that falls behind is told
how many rows it lost, an overwritten row is never returned as the one asked for, and the
block outlives a writer that attached to it."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from control.errors import InvalidInput
from control.telemetry import TELEMETRY_DTYPE, TelemetryRing


def _row(seq: int) -> tuple[object, ...]:
    row = np.zeros(1, TELEMETRY_DTYPE)[0]
    row["seq"], row["t_s"], row["e_m"] = seq, seq * 0.002, seq * 1e-3
    return row.item()


def _write(ring: TelemetryRing, start: int, count: int) -> None:
    for seq in range(start, start + count):
        ring.write(seq, _row(seq))


@pytest.fixture
def ring():
    r = TelemetryRing.create(64)
    yield r
    r.close()


@settings(max_examples=60, deadline=None)
@given(written=st.integers(0, 300), since=st.integers(0, 300), limit=st.none() | st.integers(1, 80))
def test_a_read_returns_contiguous_rows_and_counts_what_was_overwritten(written, since, limit):
    ring = TelemetryRing.create(64)
    try:
        _write(ring, 0, written)
        if since > written:
            with pytest.raises(InvalidInput, match="seq must be"):
                ring.read_since(since, limit)
            return
        read = ring.read_since(since, limit)
        oldest = max(since, written - 64)
        assert read.lost == oldest - since
        expected_end = written if limit is None else min(written, oldest + limit)
        assert read.next_seq == expected_end
        np.testing.assert_array_equal(read.rows["seq"], np.arange(oldest, expected_end))
        np.testing.assert_allclose(read.rows["t_s"], read.rows["seq"] * 0.002)
    finally:
        ring.close()


def test_a_row_overwritten_while_being_read_is_dropped_and_counted(ring):
    _write(ring, 0, 64)
    # The writer laps the reader between its load of `published` and its copy: simulate by
    # overwriting slot 0 with row 64 without publishing it yet.
    ring._rows[0] = _row(64)
    read = ring.read_since(0)
    assert read.rows["seq"][0] == 1 and read.lost == 1
    assert read.next_seq == 64


def test_a_reader_attached_by_name_sees_the_writers_rows_after_it_closes(ring):
    writer = TelemetryRing.attach(ring.name)
    _write(writer, 0, 10)
    writer.close()
    writer.close()  # twice is safe
    assert ring.published == 10
    latest = ring.latest()
    assert latest is not None and int(latest["seq"][0]) == 9


def test_latest_is_none_before_the_first_row(ring):
    assert ring.latest() is None
    assert ring.read_since(0).rows.dtype == TELEMETRY_DTYPE


@pytest.mark.parametrize("capacity", [0, 1, -5, 2.5, True, "64"])
def test_bad_capacities_are_refused(capacity):
    with pytest.raises(InvalidInput, match="capacity must be an integer >= 2"):
        TelemetryRing.create(capacity)


def test_attaching_to_nothing_is_a_clear_error():
    with pytest.raises(InvalidInput, match="no telemetry ring named"):
        TelemetryRing.attach("coilpilot-no-such-ring")


def test_a_bad_limit_is_refused(ring):
    with pytest.raises(InvalidInput, match="limit must be >= 1"):
        ring.read_since(0, 0)
