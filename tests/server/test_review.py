"""Session review: telemetry export (CSV, JSON) read back row by row, decimation, time ranges,
NaN handling, the report's figures against values worked out by hand from a synthetic
signal (SQLite and PostgreSQL), and the review API (every role reads, 401 without a token,
404 and 422 that say why)."""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import uuid
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from typing import Any

import numpy as np
import pytest
import sqlalchemy as sa
from fastapi import FastAPI
from fastapi.testclient import TestClient
from hypothesis import given, settings
from hypothesis import strategies as st
from sqlmodel import Session
from support.postgres import database_fixture, postgres_fixture

from control.controller import Phase
from control.errors import InvalidInput
from control.session import SessionState
from control.supervisor import FORCE_FILTER
from control.telemetry import TELEMETRY_DTYPE, Flag
from control.worker import PHASE_CODES, SESSION_STATE_CODES
from server import review
from server.api.review import router
from server.db.engine import make_engine, migrate
from server.db.events import append_event
from server.db.models import ApiToken, Role, Subject, TreatmentSession, User
from server.db.telemetry import read_rows, write_chunk
from server.security import new_token
from server.viewproxy import RedactTokens

postgres_cluster = postgres_fixture()
empty_db_url = database_fixture()

# ----------------------------------------------------------------------------- the signal
# 3000 cycles at 500 Hz from t = 10 s; seq 2000..2099 are lost (never stored).
# seq 0..499      approach: no contact, metrics NaN, coil marker not seen
# seq 500..549    in contact, not yet in force mode, F_c = 4 N
# seq 550..2999   in contact and force mode, F_c = 10 N, one 30 N sample at seq 1500
# e = 10.005 mm − 0.01 mm per cycle from seq 500, floored at 1.5 mm: first below 3 mm at
# seq 1201; e_n = −0.5 mm, e_p = 1.4 mm; |τ_c|/F_c = 4 mm, 2 mm from seq 2400.
# The last row comes 2.5 ms after the one before it (so the last second in contact holds
# exactly seq 2500..2999). SAFETY_TRIP at seq 1500 and 1501.
N = 3000
GAP = (2000, 2099)
CONTACT, FORCE_MODE_FROM, SPIKE = 500, 550, 1500
T0, DT = 10.0, 0.002


def _t(seq: np.ndarray) -> np.ndarray:
    t = T0 + DT * seq.astype(np.float64)
    return np.where(seq == N - 1, t + 0.0005, t)


def _signal() -> np.ndarray:
    seq = np.arange(N)
    rows = np.zeros(N, dtype=TELEMETRY_DTYPE)
    rows["seq"] = rows["cycle"] = seq
    rows["t_s"] = _t(seq)
    rows["mono_s"] = 5000.0 + DT * seq
    contact = seq >= CONTACT
    approaching = SESSION_STATE_CODES.index(SessionState.APPROACHING)
    in_contact = SESSION_STATE_CODES.index(SessionState.IN_CONTACT)
    rows["session_state"] = np.where(contact, in_contact, approaching)
    rows["phase"] = np.where(
        contact, PHASE_CODES.index(Phase.CONTACT), PHASE_CODES.index(Phase.APPROACH)
    )
    flags = np.full(N, int(Flag.TRACKING_FRESH | Flag.HEAD_VISIBLE), dtype=np.uint32)
    flags[contact] |= int(Flag.IN_CONTACT | Flag.COIL_VISIBLE)
    flags[seq >= FORCE_MODE_FROM] |= int(Flag.FORCE_MODE)
    flags[[SPIKE, SPIKE + 1]] |= int(Flag.SAFETY_TRIP)
    rows["flags"] = flags
    rows["tcp_pose"] = np.array([0.4, -0.1, 0.3, 3.1, 0.1, -0.2]) + np.outer(
        seq, [0.0, 0.0, 1e-6, 0.0, 0.0, 1e-7]
    )
    rows["target_pose"] = [0.4, -0.1, 0.31, 3.1, 0.1, -0.2]
    rows["head_marker"] = [0.01, 0.02, 2.3, 1.0, 0.0, 0.0, 0.0]
    rows["coil_marker"] = np.nan
    rows["coil_marker"][contact] = [0.05, 0.02, 2.25, 0.0, 1.0, 0.0, 0.0]
    force = np.full(N, np.nan)
    force[contact] = 4.0
    force[seq >= FORCE_MODE_FROM] = 10.0
    force[SPIKE] = 30.0
    rows["force_meas_n"] = force
    rows["force_cmd_n"] = np.where(contact, 10.0, np.nan)
    rows["wrench_cmd"] = np.nan
    rows["wrench_cmd"][seq >= FORCE_MODE_FROM] = [0.0, 0.0, 10.0, 0.0, 0.0, 0.0]
    rows["wrench_meas"] = np.column_stack(
        [np.full(N, 0.1), np.full(N, -0.2), np.nan_to_num(force), np.full((N, 3), 0.01)]
    )
    e = np.maximum(0.010005 - 0.00001 * (seq - CONTACT), 0.0015)
    rows["e_m"] = np.where(contact, e, np.nan)
    rows["e_n_m"] = np.where(contact, -0.0005, np.nan)
    rows["e_p_m"] = np.where(contact, 0.0014, np.nan)
    rows["theta_rad"] = np.where(contact, 0.05, np.nan)
    rows["tau_over_fc_m"] = np.where(contact, np.where(seq >= 2400, 0.002, 0.004), np.nan)
    rows["cycle_s"] = DT
    rows["compute_s"] = 0.0003
    rows["late_s"] = 1e-5
    rows["tracker_frame"] = (seq * 60) // 500
    rows["tracker_to_command_s"] = np.where(seq % 8 == 0, 0.015, np.nan)
    stored = (seq < GAP[0]) | (seq > GAP[1])
    return rows[stored]


SIGNAL = _signal()


def _write_runs(db: Session, treatment_id: int, rows: np.ndarray, chunk_rows: int) -> None:
    """Chunks of at most ``chunk_rows`` consecutive rows (a gap starts a new chunk)."""
    breaks = np.flatnonzero(np.diff(rows["seq"]) != 1) + 1
    for run in np.split(rows, breaks):
        for start in range(0, len(run), chunk_rows):
            write_chunk(db, treatment_id, run[start : start + chunk_rows])


def _session(
    engine: sa.Engine,
    rows: np.ndarray | None,
    *,
    chunk_rows: int = 300,
    **record: Any,
) -> int:
    """A treatment session (of a new user and subject) with ``rows`` stored."""
    with Session(engine) as db:
        user = User(name=f"op-{uuid.uuid4().hex[:12]}", role=Role.OPERATOR.value)
        db.add(user)
        db.flush()
        subject = Subject(code=f"S-{user.id}", created_by=user.id)
        db.add(subject)
        db.flush()
        assert user.id is not None and subject.id is not None
        treatment = TreatmentSession(subject_id=subject.id, operator_id=user.id, **record)
        db.add(treatment)
        db.flush()
        assert treatment.id is not None
        if rows is not None:
            _write_runs(db, treatment.id, rows, chunk_rows)
        db.commit()
        return treatment.id


START = datetime(2025, 3, 4, 10, 0, 0, tzinfo=UTC)
COMPLETE = {
    "first_seq": 0,
    "last_seq": N - 1,
    "state": "done",
    "outcome": "completed",
    "started_at": START,
    "ended_at": START + timedelta(seconds=6.5),
}


def _migrated(url: str) -> Iterator[sa.Engine]:
    migrate(url)
    engine = make_engine(url)
    yield engine
    engine.dispose()


@pytest.fixture(scope="module")
def engine(tmp_path_factory: pytest.TempPathFactory) -> Iterator[sa.Engine]:
    """One SQLite file for the module (the export tests only read)."""
    yield from _migrated(f"sqlite:///{tmp_path_factory.mktemp('review') / 'coilpilot.db'}")


@pytest.fixture(scope="module")
def signal_id(engine: sa.Engine) -> int:
    return _session(engine, SIGNAL, **COMPLETE)


@pytest.fixture(scope="module")
def stored(engine: sa.Engine, signal_id: int) -> np.ndarray:
    """The signal as the database gives it back (read at once): the storage codec may round
    the measured values (server.db.telemetry); seq, clocks, codes and flags are exact."""
    with Session(engine) as db:
        rows = read_rows(db, signal_id)
    assert rows["seq"].tolist() == SIGNAL["seq"].tolist()
    assert rows["t_s"].tobytes() == SIGNAL["t_s"].tobytes()
    assert rows["flags"].tolist() == SIGNAL["flags"].tolist()
    for name in ("tcp_pose", "wrench_meas", "e_m", "force_meas_n", "tau_over_fc_m"):
        np.testing.assert_allclose(rows[name], SIGNAL[name], rtol=1e-7, atol=0)
    return rows


def _rows(engine: sa.Engine, treatment_id: int, selection: review.Selection, **kw: Any):
    blocks = list(review.session_rows(engine, treatment_id, selection, **kw))
    return np.concatenate(blocks) if blocks else np.empty(0, TELEMETRY_DTYPE)


def _same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == b


# ----------------------------------------------------------------------------- columns


def test_every_telemetry_value_has_one_column_whose_name_says_its_unit():
    elements = sum(math.prod(TELEMETRY_DTYPE[n].shape) for n in TELEMETRY_DTYPE.names or ())
    assert len(review.COLUMNS) == elements
    assert len({c.name for c in review.COLUMNS}) == elements
    suffix = {"m": "_m", "rad": "_rad", "N": "_n", "N·m": "_nm", "s": "_s"}
    for column in review.COLUMNS:
        if column.unit in suffix:
            assert column.name.endswith(suffix[column.unit]), column
        else:
            assert column.unit in ("1", None), column
    names = [c.name for c in review.COLUMNS]
    assert {"tcp_x_m", "tcp_rz_rad", "wrench_meas_fx_n", "wrench_meas_tz_nm", "e_m"} <= set(names)


def test_unknown_fields_are_refused_listing_the_allowed_ones():
    with pytest.raises(InvalidInput, match=r"fields: unknown 'e_mm', 'x'; allowed: seq, t_s"):
        review.resolve_fields(["e_mm", "t_s", "x"])
    with pytest.raises(InvalidInput, match="wrench_meas_fx_n"):
        review.resolve_fields(["bogus"])


def test_fields_select_columns_and_vector_groups_after_seq_and_time():
    names = [c.name for c in review.resolve_fields(["e_m", "tcp_pose", "t_s", "e_m"])]
    assert names == [
        "seq",
        "t_s",
        "e_m",
        "tcp_x_m",
        "tcp_y_m",
        "tcp_z_m",
        "tcp_rx_rad",
        "tcp_ry_rad",
        "tcp_rz_rad",
    ]


# ----------------------------------------------------------------------------- export


def _parse_csv(text: str) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO(text)))


def _check_csv_row(line: dict[str, str], row: np.void) -> None:
    """Every cell of a CSV line against the stored row, bit for bit."""
    for column in review.COLUMNS:
        cell = line[column.name]
        value = row[column.field] if column.index is None else row[column.field][column.index]
        if column.field == "session_state":
            assert cell == SESSION_STATE_CODES[int(value)].value
        elif column.field == "phase":
            phase = PHASE_CODES[int(value)]
            assert cell == ("" if phase is None else phase.value)
        elif column.field == "flags":
            assert cell == "|".join(f.name for f in Flag if f.name and int(value) & f.value)
        elif TELEMETRY_DTYPE[column.field].base.kind == "f":
            assert (cell == "") if math.isnan(value) else (float(cell) == float(value)), (
                column,
                cell,
                value,
            )
        else:
            assert int(cell) == int(value), column


def test_csv_export_reads_back_row_by_row_bit_for_bit(engine, signal_id, stored):
    chunks = list(
        review.export_rows(
            review.session_rows(engine, signal_id, review.Selection(), window_rows=700)
        )
    )
    lines = _parse_csv("".join(chunks))
    assert [c.name for c in review.COLUMNS] == list(lines[0].keys())
    assert len(lines) == len(SIGNAL) == N - 100
    for line, row in zip(lines, stored, strict=True):
        _check_csv_row(line, row)
    approach, contact = lines[0], lines[CONTACT]
    assert approach["phase"] == "approach" and approach["e_m"] == ""
    assert approach["coil_marker_qw"] == "" and float(contact["coil_marker_qx"]) == 1.0
    assert contact["flags"] == "TRACKING_FRESH|HEAD_VISIBLE|COIL_VISIBLE|IN_CONTACT"
    assert contact["session_state"] == "in_contact"


def test_a_long_export_is_streamed_in_bounded_chunks(engine, signal_id):
    chunks = list(review.export_rows(_rows(engine, signal_id, review.Selection())))
    assert len(chunks) == 1 + math.ceil(len(SIGNAL) / review.BLOCK_ROWS)
    assert max(chunk.count("\n") for chunk in chunks) == review.BLOCK_ROWS


def test_every_row_of_the_range_is_read_once_whatever_the_window(engine, signal_id, stored):
    whole = _rows(engine, signal_id, review.Selection())
    assert whole.tobytes() == stored.tobytes()
    for window_rows in (1, 299, 700, 100_000):
        part = _rows(engine, signal_id, review.Selection(11.0, 12.0), window_rows=window_rows)
        expected = stored[(stored["t_s"] >= 11.0) & (stored["t_s"] <= 12.0)]
        assert part.tobytes() == expected.tobytes()
        assert part["seq"][0] == 500 and part["seq"][-1] == 1000  # both ends included


@settings(max_examples=40, deadline=None)
@given(
    low=st.floats(9.0, 17.0),
    span=st.floats(1e-4, 8.0),
    window_rows=st.integers(1, 4000),
)
def test_a_time_range_gives_exactly_its_rows_in_order(
    engine, signal_id, stored, low, span, window_rows
):
    selection = review.Selection(low, low + span)
    got = _rows(engine, signal_id, selection, window_rows=window_rows)
    keep = (stored["t_s"] >= low) & (stored["t_s"] <= low + span)
    assert got.tobytes() == stored[keep].tobytes()


def test_every_n_keeps_every_nth_row_of_the_range(engine, signal_id):
    got = _rows(engine, signal_id, review.Selection(t_from=10.5, every=7), window_rows=400)
    assert got["seq"].tolist() == SIGNAL[SIGNAL["t_s"] >= 10.5]["seq"][::7].tolist()


def test_rate_decimation_keeps_the_first_row_of_every_period(engine, signal_id):
    got = _rows(engine, signal_id, review.Selection(rate_hz=100.0), window_rows=333)
    # 100 Hz on the 500 Hz grid from t = 10 s: every 5th cycle; the late last row shares the
    # period of seq 2995; the lost rows 2000..2099 are simply absent.
    expected = [s for s in SIGNAL["seq"].tolist() if s % 5 == 0]
    assert got["seq"].tolist() == expected
    every_row = _rows(engine, signal_id, review.Selection(rate_hz=500.0))
    assert every_row["seq"].tolist() == SIGNAL["seq"].tolist()


@given(
    every=st.integers(1, 50),
    cuts=st.lists(st.integers(0, len(SIGNAL)), max_size=6),
)
def test_decimation_does_not_depend_on_how_rows_are_split_into_blocks(every, cuts):
    blocks = np.split(SIGNAL, sorted(cuts))
    by_count = np.concatenate(list(review.decimate(blocks, review.Selection(every=every))))
    assert by_count.tobytes() == SIGNAL[::every].tobytes()
    rate = review.Selection(rate_hz=500.0 / every)
    split = np.concatenate(list(review.decimate(blocks, rate)))
    whole = np.concatenate(list(review.decimate([SIGNAL], rate)))
    assert split.tobytes() == whole.tobytes()


def test_json_export_has_units_and_nulls_for_nan(engine, signal_id):
    rows = _rows(engine, signal_id, review.Selection(t_from=10.9955, t_to=11.0025))
    text = "".join(review.export_rows(rows, ["e_m", "wrench_meas", "flags", "phase"], fmt="json"))
    document = json.loads(text)  # strict JSON: NaN would not parse back as null
    assert document["columns"][:4] == ["seq", "t_s", "e_m", "wrench_meas_fx_n"]
    assert document["units"]["wrench_meas_tz_nm"] == "N·m"
    assert document["units"]["e_m"] == "m" and document["units"]["flags"] is None
    assert [r[0] for r in document["rows"]] == [498, 499, 500, 501]
    first, contact = document["rows"][0], document["rows"][2]
    assert first[2] is None and first[-1] == "approach"
    assert contact[2] == pytest.approx(0.010005, rel=1e-7) and contact[-1] == "contact"
    assert contact[-2] == ["TRACKING_FRESH", "HEAD_VISIBLE", "COIL_VISIBLE", "IN_CONTACT"]


def test_an_empty_selection_is_a_header_only(engine, signal_id):
    assert _rows(engine, signal_id, review.Selection(t_from=100.0)).size == 0
    text = "".join(
        review.export_rows(
            review.session_rows(engine, signal_id, review.Selection(t_from=100.0)),
            ["e_m"],
        )
    )
    assert text == "seq,t_s,e_m\n"
    empty = json.loads("".join(review.export_rows(np.empty(0, TELEMETRY_DTYPE), fmt="json")))
    assert empty["rows"] == []


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"t_from": 5.0, "t_to": 5.0}, "t_from must be < t_to"),
        ({"t_from": math.nan}, "t_from must be a finite number"),
        ({"t_to": math.inf}, "t_to must be a finite number"),
        ({"every": 0}, r"every must be an integer >= 1"),
        ({"every": True}, r"every must be an integer >= 1"),
        ({"rate_hz": 501.0}, r"rate_hz must be in \(0, 500\] Hz"),
        ({"rate_hz": 0.0}, r"rate_hz must be in \(0, 500\] Hz"),
        ({"every": 2, "rate_hz": 50.0}, "give every or rate_hz, not both"),
    ],
)
def test_a_bad_selection_is_refused_naming_the_parameter(kwargs, message):
    with pytest.raises(InvalidInput, match=message):
        review.Selection(**kwargs)


def test_an_unknown_session_is_named(engine):
    with pytest.raises(review.UnknownSession, match="no treatment session with id 987654"):
        review.session_rows(engine, 987654, review.Selection())
    with pytest.raises(review.UnknownSession, match="id 987654"):
        review.session_report(engine, 987654)
    with Session(engine) as db, pytest.raises(review.UnknownSession, match="id 987654"):
        review.session_events(db, 987654)
    with Session(engine) as db, pytest.raises(review.UnknownSession, match="id 987654"):
        review.overview_message(db, 987654, 10)


def test_the_overview_covers_the_session_in_at_most_points_spans(engine, signal_id):
    with Session(engine) as db:
        view = review.overview_message(db, signal_id, 10)
        with pytest.raises(InvalidInput, match=r"points must be in \[10, 10000\], got 9"):
            review.overview_message(db, signal_id, 9)
    assert view["points"] == len(view["t_first_s"]) <= 10
    assert sum(view["samples"]) == len(SIGNAL)
    assert view["t_first_s"][0] == T0 and view["t_last_s"][-1] == SIGNAL["t_s"][-1]
    assert max(v for v in view["max"]["force_meas_n"] if v is not None) == 30.0
    assert view["min"]["force_meas_n"][0] is None  # the first span is all approach: NaN
    assert "FORCE_MODE" in view["flags_any_row"][-1]
    assert "SAFETY_TRIP" not in view["flags_every_row"][-1]
    assert view["units"]["tcp_x_m"] == "m" and "flags" not in view["units"]


# ----------------------------------------------------------------------------- report


@pytest.fixture
def any_engine(empty_db_url: str) -> Iterator[sa.Engine]:
    """A migrated SQLite file or PostgreSQL database."""
    yield from _migrated(empty_db_url)


def _expected_figures() -> dict[str, float]:
    """The report's figures worked out by hand from the signal's definition."""
    before_gap = (GAP[0] - 1 - CONTACT) * DT  # contact pairs 500..1999
    after_gap = (N - 2 - (GAP[1] + 1)) * DT + (DT + 0.0005)  # 2100..2999, the last 2.5 ms
    integral = (
        (FORCE_MODE_FROM - 1 - CONTACT) * 4.0 * DT  # 4 N pairs
        + (4.0 + 10.0) / 2 * DT  # the step to 10 N
        + (GAP[0] - 1 - FORCE_MODE_FROM) * 10.0 * DT  # 10 N pairs up to the gap
        + 2 * (30.0 - 10.0) / 2 * DT  # the spike's two trapezoids
        + 10.0 * after_gap
    )
    samples = (GAP[0] - FORCE_MODE_FROM) + (N - GAP[1] - 1)  # in force control
    share = 1 / samples  # of the 30 N sample
    alpha = 1 - math.exp(-DT / FORCE_FILTER.time_constant_s)
    return {
        "contact_time_s": before_gap + after_gap,
        "force_time_integral_n_s": integral,
        "force_control_samples": samples,
        "force_control_mean_n": 10.0 + 20.0 * share,
        "force_control_std_n": 20.0 * math.sqrt(share * (1 - share)),
        "max_contact_force_filtered_n": 10.0 + 20.0 * alpha,
        "time_to_e_below_3mm_s": (1201 - CONTACT) * DT,
        "duration_s": (N - 1) * DT + 0.0005,
    }


def test_the_report_figures_match_the_hand_computed_ones(any_engine):
    signal = _session(any_engine, SIGNAL, chunk_rows=500, **COMPLETE)
    other = _session(any_engine, SIGNAL[:10], first_seq=0, last_seq=9)
    with Session(any_engine) as db:
        append_event(db, kind="session.state", payload={"state": "in_contact"}, treatment_id=signal)
        trip = append_event(
            db,
            kind="safety.trip",
            payload={"kind": "force_abort", "value_n": 30.0},
            treatment_id=signal,
        )
        append_event(db, kind="safety.trip", payload={}, treatment_id=other)
        db.commit()
        trip_id = trip.id
    report = review.session_report(any_engine, signal)
    in_small_windows = review.session_report(any_engine, signal, window_rows=257)
    assert in_small_windows == report  # the figures do not depend on how rows are read
    expected = _expected_figures()
    for key, value in expected.items():
        assert report[key] == pytest.approx(value, rel=1e-6, abs=1e-12), key
    assert report["t_first_s"] == T0 and report["wall_duration_s"] == 6.5
    assert report["contact_samples"] == N - CONTACT - 100
    assert report["final_e_m"] == pytest.approx(0.0015)
    assert report["final_e_n_m"] == pytest.approx(-0.0005)
    assert report["final_e_p_m"] == pytest.approx(0.0014)
    assert report["final_tau_over_fc_m"] == pytest.approx(0.002)
    assert report["final_window_samples"] == 500
    assert report["max_contact_force_n"] == 30.0
    assert report["safety_trip_samples"] == 2
    assert report["safety_event_count"] == 1
    assert [e["id"] for e in report["safety_events"]] == [trip_id]
    assert report["safety_events"][0]["payload"] == {"kind": "force_abort", "value_n": 30.0}
    assert report["samples_stored"] == N - 100 and report["samples_expected"] == N
    assert report["samples_missing"] == 100 and report["lossy"] is True
    assert report["sequence_gaps"] == [{"seq_first": 2000, "seq_last": 2099, "samples": 100}]
    assert report["interrupted"] is False and report["outcome"] == "completed"
    assert len(report["notes"]) == 1 and "100 of 3000 samples missing" in report["notes"][0]
    json.dumps(report, allow_nan=False)  # strict JSON as it is


def test_figures_that_cannot_be_computed_are_none_with_the_reason(engine):
    approach_only = _session(engine, SIGNAL[:CONTACT], first_seq=0, interrupted=True)
    report = review.session_report(engine, approach_only)
    notes = " ".join(report["notes"])
    for key in (
        "time_to_e_below_3mm_s",
        "final_e_m",
        "final_tau_over_fc_m",
        "max_contact_force_n",
        "max_contact_force_filtered_n",
        "force_control_mean_n",
        "force_control_std_n",
        "wall_duration_s",
    ):
        assert report[key] is None, key
    assert report["contact_time_s"] == 0.0 and report["force_time_integral_n_s"] == 0.0
    assert "never in contact" in notes and "interrupted" in notes
    assert "last_seq is not set" in notes and "no start or no end time" in notes
    assert report["lossy"] is False and report["duration_s"] == pytest.approx((CONTACT - 1) * DT)


def test_a_session_that_never_reaches_3_mm_says_so(engine):
    rows = SIGNAL[CONTACT:1000].copy()
    rows["e_m"] = 0.005
    rows["tau_over_fc_m"] = np.nan  # F_c below the ratio's threshold throughout
    treatment = _session(engine, rows, **COMPLETE)
    report = review.session_report(engine, treatment)
    notes = " ".join(report["notes"])
    assert report["time_to_e_below_3mm_s"] is None and "never fell below 3 mm" in notes
    assert report["final_e_m"] == pytest.approx(0.005)
    assert report["final_tau_over_fc_m"] is None and "final_tau_over_fc_m: undefined" in notes
    # first_seq 0 .. last_seq 2999 recorded, only seq 500..999 stored: both ends are lost
    assert report["sequence_gaps"] == [
        {"seq_first": 0, "seq_last": 499, "samples": 500},
        {"seq_first": 1000, "seq_last": N - 1, "samples": N - 1000},
    ]


def test_a_session_without_telemetry_reports_only_what_it_has(engine):
    treatment = _session(engine, None, first_seq=100, last_seq=199, state="fault")
    report = review.session_report(engine, treatment)
    assert report["duration_s"] is None and report["samples_stored"] == 0
    assert report["samples_missing"] == 100 and report["lossy"] is True
    assert any("no telemetry is stored" in n for n in report["notes"])


def test_session_events_are_the_sessions_own_in_chain_order(engine, signal_id):
    other = _session(engine, None)
    with Session(engine) as db:
        first = append_event(db, kind="session.started", payload={}, treatment_id=signal_id)
        append_event(db, kind="safety.trip", payload={"x": 1}, treatment_id=other)
        last = append_event(
            db, kind="safety.hold", payload={"why": "occluded"}, treatment_id=signal_id
        )
        db.commit()
        ids = (first.id, last.id)
    with Session(engine) as db:
        events = review.session_events(db, signal_id)
        safety = review.session_events(db, signal_id, "safety")
    assert [e["id"] for e in events] == list(ids)
    assert [e["kind"] for e in safety] == ["safety.hold"]
    assert safety[0]["payload"] == {"why": "occluded"} and len(safety[0]["hash"]) == 64


# ----------------------------------------------------------------------------- the API


@pytest.fixture(scope="module")
def api(engine: sa.Engine) -> Iterator[TestClient]:
    app = FastAPI()
    app.include_router(router)
    app.state.engine = engine
    app.state.export_tickets = review.ExportTickets()
    with TestClient(app) as client:
        yield client


@pytest.fixture(scope="module")
def tokens(engine: sa.Engine) -> dict[str, dict[str, str]]:
    """A bearer header per role."""
    headers = {}
    with Session(engine) as db:
        for role in Role:
            user = User(name=f"api-{role.value}", role=role.value)
            db.add(user)
            db.flush()
            assert user.id is not None
            token = new_token()
            db.add(
                ApiToken(
                    user_id=user.id, name="review", token_hash=token.digest, prefix=token.prefix
                )
            )
            headers[role.value] = {"Authorization": f"Bearer {token.secret}"}
        db.commit()
    return headers


ENDPOINTS = ("telemetry", "overview", "report", "events")


def test_every_role_reads_every_endpoint_and_no_token_gets_401(api, tokens, signal_id):
    for role, header in tokens.items():
        for endpoint in ENDPOINTS:
            response = api.get(f"/api/v1/sessions/{signal_id}/{endpoint}", headers=header)
            assert response.status_code == 200, (role, endpoint, response.text)
    for endpoint in ENDPOINTS:
        response = api.get(f"/api/v1/sessions/{signal_id}/{endpoint}")
        assert response.status_code == 401 and "Bearer" in response.json()["detail"]
        wrong = api.get(
            f"/api/v1/sessions/{signal_id}/{endpoint}", headers={"Authorization": "Bearer cp_x"}
        )
        assert wrong.status_code == 401


def test_the_csv_download_is_the_export_with_its_filename(api, tokens, signal_id, stored):
    response = api.get(
        f"/api/v1/sessions/{signal_id}/telemetry",
        params={"t_from": 10.9, "t_to": 11.1, "every": 3},
        headers=tokens["reviewer"],
    )
    assert response.status_code == 200
    assert response.headers["content-type"].startswith("text/csv")
    assert response.headers["content-disposition"] == (
        f'attachment; filename="session-{signal_id}.csv"'
    )
    lines = _parse_csv(response.text)
    expected = stored[(stored["t_s"] >= 10.9) & (stored["t_s"] <= 11.1)][::3]
    assert len(lines) == len(expected) > 0
    for line, row in zip(lines, expected, strict=True):
        _check_csv_row(line, row)


def test_the_json_telemetry_selects_fields_and_rate(api, tokens, signal_id):
    response = api.get(
        f"/api/v1/sessions/{signal_id}/telemetry",
        params={
            "format": "json",
            "fields": "force_meas_n,tcp_pose",
            "rate_hz": 10,
            "t_from": 12.949,
            "t_to": 13.501,
        },
        headers=tokens["integration"],
    )
    assert response.status_code == 200 and response.headers["content-type"] == "application/json"
    document = response.json()
    assert document["columns"][:3] == ["seq", "t_s", "force_meas_n"]
    assert len(document["columns"]) == 9
    seqs = [r[0] for r in document["rows"]]
    assert seqs == list(range(1475, 1751, 50))  # 10 Hz from seq 1475 (t = 12.95 s)
    assert {r[2] for r in document["rows"]} == {10.0}


def test_the_report_and_overview_endpoints(api, tokens, signal_id):
    report = api.get(f"/api/v1/sessions/{signal_id}/report", headers=tokens["operator"]).json()
    assert report["samples_missing"] == 100 and report["max_contact_force_n"] == 30.0
    overview = api.get(
        f"/api/v1/sessions/{signal_id}/overview", params={"points": 10}, headers=tokens["admin"]
    ).json()
    assert overview["points"] <= 10 and sum(overview["samples"]) == len(SIGNAL)


def test_an_unknown_session_is_404_with_a_message(api, tokens):
    for endpoint in ENDPOINTS:
        response = api.get(f"/api/v1/sessions/424242/{endpoint}", headers=tokens["reviewer"])
        assert response.status_code == 404
        assert response.json()["detail"] == "no treatment session with id 424242"


def _locations(response: Any) -> list[str]:
    return [".".join(str(p) for p in problem["loc"]) for problem in response.json()["detail"]]


@pytest.mark.parametrize(
    ("endpoint", "params", "parameter"),
    [
        ("telemetry", {"every": 0}, "query.every"),
        ("telemetry", {"rate_hz": 501}, "query.rate_hz"),
        ("telemetry", {"t_from": "nan"}, "query.t_from"),
        ("telemetry", {"t_to": "inf"}, "query.t_to"),
        ("telemetry", {"format": "xml"}, "query.format"),
        ("overview", {"points": 9}, "query.points"),
        ("overview", {"points": 10_001}, "query.points"),
    ],
)
def test_out_of_range_parameters_are_422_naming_them(
    api, tokens, signal_id, endpoint, params, parameter
):
    response = api.get(
        f"/api/v1/sessions/{signal_id}/{endpoint}", params=params, headers=tokens["reviewer"]
    )
    assert response.status_code == 422
    assert parameter in _locations(response)


@pytest.mark.parametrize(
    ("params", "message"),
    [
        ({"t_from": 12.0, "t_to": 11.0}, "t_from must be < t_to"),
        ({"every": 2, "rate_hz": 50}, "give every or rate_hz, not both"),
        ({"fields": "e_m,e_mm"}, "fields: unknown 'e_mm'; allowed: seq, t_s,"),
    ],
)
def test_inconsistent_parameters_are_422_saying_what_is_allowed(
    api, tokens, signal_id, params, message
):
    response = api.get(
        f"/api/v1/sessions/{signal_id}/telemetry", params=params, headers=tokens["reviewer"]
    )
    assert response.status_code == 422
    assert message in response.json()["detail"]


def test_the_openapi_schema_has_examples_for_the_review_endpoints(api):
    paths = api.get("/openapi.json").json()["paths"]
    telemetry = paths["/api/v1/sessions/{session_id}/telemetry"]["get"]
    content = telemetry["responses"]["200"]["content"]
    assert content["text/csv"]["example"].startswith("seq,t_s")
    assert "rows" in content["application/json"]["example"]
    parameters = {p["name"]: p for p in telemetry["parameters"]}
    assert {"format", "t_from", "t_to", "every", "rate_hz", "fields"} <= set(parameters)
    assert parameters["fields"]["schema"]["examples"] == ["e_m,force_meas_n,tcp_pose"]
    for endpoint in ("overview", "report", "events"):
        responses = paths[f"/api/v1/sessions/{{session_id}}/{endpoint}"]["get"]["responses"]
        assert "example" in responses["200"]["content"]["application/json"]
        assert "404" in responses


def test_the_bids_export_has_the_coil_positions_their_sidecar_and_the_events(
    engine, signal_id, stored
):
    import csv
    import io
    import json
    import zipfile

    from server.bids import bids_archive

    with Session(engine) as db:
        append_event(
            db,
            kind="safety.trip",
            payload={"message": "contact force 30 N", "t_s": float(stored["t_s"][1500])},
            treatment_id=signal_id,
        )
        db.commit()
    archive = zipfile.ZipFile(io.BytesIO(bids_archive(engine, signal_id, rate_hz=50.0)))
    names = set(archive.namelist())
    tsv_name = next(n for n in names if n.endswith("_coilpos.tsv"))
    assert tsv_name.startswith("sub-S") and "/ses-" in tsv_name and "/tms/" in tsv_name
    assert {"dataset_description.json", "participants.tsv"} <= names
    sidecar = json.loads(archive.read(tsv_name.replace(".tsv", ".json")))
    assert sidecar["CoilDriver"] == "robot" and sidecar["SamplingFrequency"] == 50.0
    table = list(csv.DictReader(io.StringIO(archive.read(tsv_name).decode()), delimiter="\t"))
    # 50 Hz over 6 s with 0.2 s lost: one row per 20 ms period that has rows
    assert 280 <= len(table) <= 300
    assert float(table[0]["onset"]) == 0.0 and table[0]["t_s"] == repr(float(stored["t_s"][0]))
    assert table[0]["e_m"] == "n/a"  # NaN before contact: BIDS's n/a
    assert set(sidecar["Columns"]) >= {"onset", "t_s", "tcp_x_m", "force_meas_n"}
    assert sidecar["Columns"]["force_meas_n"]["Units"] == "N"
    events = list(
        csv.DictReader(
            io.StringIO(archive.read(tsv_name.replace("_coilpos.tsv", "_events.tsv")).decode()),
            delimiter="\t",
        )
    )
    trip = next(e for e in events if e["trial_type"] == "safety.trip")
    assert float(trip["onset"]) == pytest.approx(float(stored["t_s"][1500] - stored["t_s"][0]))


# ----------------------------------------------------------------------------- download links


def _link(api: TestClient, session_id: int, headers: dict[str, str], **body: Any) -> str:
    made = api.post(f"/api/v1/sessions/{session_id}/export/tickets", json=body, headers=headers)
    assert made.status_code == 201, made.text
    assert made.json()["expires_in_s"] == 60
    return str(made.json()["url"])


def test_a_download_link_streams_the_export_once_as_an_attachment(api, tokens, signal_id):
    params = {"t_from": 10.9, "t_to": 11.1, "every": 3}
    url = _link(api, signal_id, tokens["reviewer"], format="csv", **params)
    assert url.startswith(f"/api/v1/sessions/{signal_id}/export/download?ticket=")
    direct = api.get(
        f"/api/v1/sessions/{signal_id}/telemetry", params=params, headers=tokens["reviewer"]
    )
    downloaded = api.get(url)  # no bearer token: the ticket is the credential
    assert downloaded.status_code == 200
    assert downloaded.headers["content-disposition"] == (
        f'attachment; filename="session-{signal_id}.csv"'
    )
    assert downloaded.content == direct.content and len(_parse_csv(downloaded.text)) > 0
    again = api.get(url)
    assert again.status_code == 404 and "used already" in again.json()["detail"]


def test_json_and_bids_download_links_are_attachments_too(api, tokens, signal_id):
    as_json = api.get(_link(api, signal_id, tokens["integration"], format="json", rate_hz=5))
    assert as_json.status_code == 200
    assert as_json.headers["content-disposition"].endswith(f'filename="session-{signal_id}.json"')
    assert as_json.json()["rows"]
    bids = api.get(_link(api, signal_id, tokens["operator"], format="bids", rate_hz=10))
    assert bids.status_code == 200 and bids.headers["content-type"] == "application/zip"
    assert bids.headers["content-disposition"].endswith(f'filename="session-{signal_id}-bids.zip"')


def test_a_download_link_expires_after_its_lifetime(api, tokens, signal_id):
    now = [100.0]
    previous = getattr(api.app.state, "export_tickets", None)
    api.app.state.export_tickets = review.ExportTickets(lifetime_s=60.0, clock=lambda: now[0])
    try:
        soon, late = (_link(api, signal_id, tokens["admin"], rate_hz=1) for _ in range(2))
        now[0] += 59.9
        assert api.get(soon).status_code == 200
        now[0] += 0.1
        refused = api.get(late)
        assert refused.status_code == 404 and "expired (60 s" in refused.json()["detail"]
    finally:
        api.app.state.export_tickets = previous


def test_a_download_link_is_refused_for_another_session_and_is_spent_by_the_try(
    api, tokens, signal_id
):
    url = _link(api, signal_id, tokens["reviewer"], rate_hz=1)
    other = url.replace(f"/sessions/{signal_id}/", f"/sessions/{signal_id + 1000}/")
    refused = api.get(other)
    assert refused.status_code == 404
    assert f"for session {signal_id}, not {signal_id + 1000}" in refused.json()["detail"]
    assert api.get(url).status_code == 404  # a guessed-at link is not a second chance


def test_a_download_link_dies_with_the_login_that_made_it(api, engine, signal_id):
    with Session(engine) as db:
        user = User(name="leaving-reviewer", role=Role.REVIEWER.value)
        db.add(user)
        db.flush()
        assert user.id is not None
        token = new_token()
        row = ApiToken(user_id=user.id, name="login-x", token_hash=token.digest, prefix="x")
        db.add(row)
        db.commit()
        url = _link(api, signal_id, {"Authorization": f"Bearer {token.secret}"}, rate_hz=1)
        row.revoked = True
        db.add(row)
        db.commit()
    refused = api.get(url)
    assert refused.status_code == 401 and "no longer valid" in refused.json()["detail"]


def test_making_a_download_link_needs_a_login_and_valid_parameters(api, tokens, signal_id):
    path = f"/api/v1/sessions/{signal_id}/export/tickets"
    assert api.post(path, json={}).status_code == 401
    assert api.post(path, json={}, headers={"Authorization": "Bearer cp_x"}).status_code == 401
    for header in tokens.values():  # every role may export
        assert api.post(path, json={"format": "tsv"}, headers=header).status_code == 201
    reviewer = tokens["reviewer"]
    unknown = api.post(path, json={"fields": "e_mm"}, headers=reviewer)
    assert unknown.status_code == 422 and "unknown 'e_mm'" in unknown.json()["detail"]
    both = api.post(path, json={"every": 2, "rate_hz": 5}, headers=reviewer)
    assert both.status_code == 422 and "not both" in both.json()["detail"]
    assert api.post(path, json={"rate_hz": 600}, headers=reviewer).status_code == 422
    assert api.post(path, json={"format": "xml"}, headers=reviewer).status_code == 422
    missing = api.post("/api/v1/sessions/999999/export/tickets", json={}, headers=reviewer)
    assert missing.status_code == 404 and "999999" in missing.json()["detail"]
    missing = api.get(f"/api/v1/sessions/{signal_id}/export/download")
    assert missing.status_code == 401 and "ticket of a download link" in missing.json()["detail"]
    forged = api.get(f"/api/v1/sessions/{signal_id}/export/download", params={"ticket": "x" * 43})
    assert forged.status_code == 404


def test_tickets_are_kept_hashed_and_a_ticket_is_never_logged():
    store = review.ExportTickets(capacity=2)
    request = review.ExportRequest(7, "csv", review.Selection())
    first = store.issue(request, "cp_login")
    assert first not in repr(vars(store))  # only its SHA-256 is kept
    second, third = store.issue(request, "cp_login"), store.issue(request, "cp_login")
    with pytest.raises(review.TicketRefused):
        store.redeem(first, 7)  # the oldest was forgotten beyond the capacity
    assert store.redeem(second, 7) == (request, "cp_login")
    assert store.redeem(third, 7)[0] == request
    record = logging.LogRecord(
        "uvicorn.access", logging.INFO, __file__, 1, '%s - "%s %s HTTP/1.1" %d',
        ("127.0.0.1", "GET", f"/api/v1/sessions/7/export/download?ticket={first}", 200), None,
    )  # fmt: skip
    RedactTokens().filter(record)
    assert first not in record.getMessage()
    assert "ticket=[redacted]" in record.getMessage()


@pytest.mark.parametrize(("lifetime_s", "capacity"), [(0.0, 5), (61.0, 5), (30.0, 0)])
def test_a_ticket_store_refuses_lifetimes_beyond_60_s_or_no_capacity(lifetime_s, capacity):
    with pytest.raises(InvalidInput, match="must be"):
        review.ExportTickets(lifetime_s=lifetime_s, capacity=capacity)
