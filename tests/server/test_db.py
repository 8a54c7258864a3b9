"""The storage layer on SQLite and on a real PostgreSQL: entities, the event chain, telemetry."""

from __future__ import annotations

import hashlib
import itertools
import logging
import math
import threading
import zlib
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta, timezone

import numpy as np
import pytest
import sqlalchemy as sa
from hypothesis import given, settings
from hypothesis import strategies as st
from sqlalchemy.exc import IntegrityError, StatementError
from sqlmodel import Session, select
from support.postgres import PostgresCluster, database_fixture, postgres_fixture

from control.errors import InvalidInput
from control.telemetry import TELEMETRY_DTYPE, Flag
from server.db import events, telemetry
from server.db.engine import make_engine, migrate
from server.db.models import (
    ApiToken,
    Calibration,
    CalibrationStatus,
    EventLog,
    Registration,
    Role,
    Subject,
    Target,
    TargetMethod,
    TelemetryChunk,
    TreatmentSession,
    User,
)

postgres_cluster = postgres_fixture()
empty_db_url = database_fixture()

IDENTITY = np.eye(4).tolist()


@pytest.fixture
def engine(empty_db_url: str) -> Iterator[sa.Engine]:
    """A migrated database."""
    migrate(empty_db_url)
    db = make_engine(empty_db_url)
    yield db
    db.dispose()


def _user(db: Session, name: str = "op", role: Role = Role.OPERATOR) -> User:
    user = User(name=name, role=role, password_hash="$argon2id$placeholder")
    db.add(user)
    db.commit()
    db.refresh(user)
    return user


def _subject(db: Session, user: User, code: str = "S-001") -> Subject:
    subject = Subject(code=code, head_measurements={"nasion_inion_m": 0.36}, created_by=user.id)
    db.add(subject)
    db.commit()
    db.refresh(subject)
    return subject


def _treatment(db: Session, user: User | None = None) -> TreatmentSession:
    user = user or _user(db, "treatment-op")
    subject = _subject(db, user, f"S-{user.id}")
    treatment = TreatmentSession(subject_id=subject.id, operator_id=user.id)
    db.add(treatment)
    db.commit()
    db.refresh(treatment)
    return treatment


def _rows(first_seq: int, n: int, seed: int = 0) -> np.ndarray:
    """Synthetic in-contact telemetry rows (noisy measurements, 60 Hz markers, NaN gaps)."""
    rng = np.random.default_rng(seed)
    rows = np.zeros(n, dtype=TELEMETRY_DTYPE)
    seq = np.arange(first_seq, first_seq + n)
    rows["seq"] = rows["cycle"] = seq
    rows["t_s"] = 100.0 + seq * 0.002 + rng.normal(0.0, 5e-6, n)
    rows["session_state"], rows["phase"] = 7, 3
    rows["flags"] = int(Flag.IN_CONTACT | Flag.FORCE_MODE | Flag.HEAD_VISIBLE)
    rows["tcp_pose"] = np.array([0.42, -0.11, 0.31, 2.9, 1.1, 0.05]) + rng.normal(0.0, 2e-5, (n, 6))
    frame = (seq * 60) // 500
    rows["tracker_frame"] = frame
    rows["head_marker"] = np.sin(frame[:, None] * 0.01 + np.arange(7))
    rows["coil_marker"] = np.nan  # not seen
    rows["target_pose"] = rows["tcp_pose"]
    rows["wrench_cmd"] = [0.0, 0.0, 5.0, 0.0, 0.0, 0.0]
    rows["wrench_meas"] = np.array([0.3, -0.2, -5.0, 0.0, 0.0, 0.0]) + rng.normal(0.0, 0.5, (n, 6))
    rows["force_meas_n"] = 5.0 + rng.normal(0.0, 0.5, n)
    rows["e_m"] = np.abs(rng.normal(1e-3, 2e-4, n))
    rows["tau_over_fc_m"] = np.nan
    rows["cycle_s"] = 0.002 + rng.normal(0.0, 2e-6, n)
    rows["mono_s"] = 86_400.0 + seq * 0.002 + rng.normal(0.0, 2e-5, n)
    return rows


def _write(engine: sa.Engine, treatment_id: int, rows: np.ndarray) -> None:
    with Session(engine) as db:
        telemetry.write_chunk(db, treatment_id, rows)
        db.commit()


# --------------------------------------------------------------------------- entities


def test_every_entity_round_trips_with_json_and_utc_timestamps(engine: sa.Engine) -> None:
    valid_until = datetime(2027, 1, 2, 3, 4, 5, 678901, tzinfo=timezone(timedelta(hours=2)))
    with Session(engine) as db:
        user = _user(db)
        token = ApiToken(
            user_id=user.id, name="lab", token_hash="ab" * 32, prefix="cp_1234", revoked=False
        )
        subject = _subject(db, user)
        registration = Registration(
            subject_id=subject.id,
            method="ear-line",
            landmarks={"nasion": [0.1, 0.0, 0.02], "lpa": [0.0, 0.07, 0.0]},
            scalp_points=[[0.01, 0.02, 0.09]],
            T_marker_head=IDENTITY,
            fre_m=0.0012,
            fle_m=0.001,
            predicted_tre_m=0.0015,
            created_by=user.id,
        )
        calibration = Calibration(
            method="multi-pose",
            samples=[{"T_base_flange": IDENTITY, "T_cam_marker": IDENTITY}],
            matrices={"T_base_cam": IDENTITY},
            residuals={"residuals_mm": [0.1, 0.2], "rms_mm": 0.16},
            status=CalibrationStatus.ACCEPTED,
            valid_until=valid_until,
            created_by=user.id,
        )
        db.add_all([token, registration, calibration])
        db.commit()
        target = Target(
            subject_id=subject.id,
            registration_id=registration.id,
            label="left DLPFC",
            method=TargetMethod.BEAM_F3,
            inputs={"head_model": "ellipsoid", "fit_rms": 0.002},
            T_marker_target=IDENTITY,
            created_by=user.id,
            confirmed_by=user.id,
            confirmed_at=datetime.now(UTC),
        )
        db.add(target)
        db.commit()
        treatment = TreatmentSession(
            subject_id=subject.id,
            calibration_id=calibration.id,
            registration_id=registration.id,
            target_id=target.id,
            operator_id=user.id,
            parameters={"force_n": 5.0},
            state="in_contact",
            state_history=[{"t_utc": "2026-01-01T00:00:00+00:00", "state": "idle"}],
            started_at=datetime.now(UTC),
            first_seq=10,
        )
        db.add(treatment)
        db.commit()
        ids = {
            ApiToken: token.id,
            Registration: registration.id,
            Calibration: calibration.id,
            Target: target.id,
            TreatmentSession: treatment.id,
        }
    with Session(engine) as db:  # a fresh session reads what the database stored
        stored_calibration = db.get(Calibration, ids[Calibration])
        assert stored_calibration is not None
        assert stored_calibration.valid_until == valid_until
        assert stored_calibration.valid_until.tzinfo == UTC
        assert stored_calibration.matrices == {"T_base_cam": IDENTITY}
        assert stored_calibration.residuals["residuals_mm"] == [0.1, 0.2]
        assert stored_calibration.status == CalibrationStatus.ACCEPTED
        stored_registration = db.get(Registration, ids[Registration])
        assert stored_registration is not None
        assert stored_registration.landmarks["nasion"] == [0.1, 0.0, 0.02]
        assert stored_registration.fre_m == 0.0012
        stored_target = db.get(Target, ids[Target])
        assert stored_target is not None
        assert stored_target.method == "beam-f3"
        assert stored_target.confirmed_at is not None
        assert stored_target.confirmed_at.tzinfo == UTC
        stored_token = db.get(ApiToken, ids[ApiToken])
        assert stored_token is not None
        assert stored_token.token_hash == "ab" * 32
        assert stored_token.created_at.tzinfo == UTC
        stored = db.get(TreatmentSession, ids[TreatmentSession])
        assert stored is not None
        assert stored.parameters == {"force_n": 5.0}
        assert stored.state_history[0]["state"] == "idle"
        assert (stored.first_seq, stored.last_seq, stored.interrupted) == (10, None, False)
        # Update: JSON columns change by assignment.
        stored.state_history = [*stored.state_history, {"state": "done"}]
        stored.outcome, stored.ended_at, stored.last_seq = "completed", datetime.now(UTC), 99
        stored_token.revoked = True
        db.commit()
    with Session(engine) as db:
        stored = db.get(TreatmentSession, ids[TreatmentSession])
        assert stored is not None
        assert [entry["state"] for entry in stored.state_history] == ["idle", "done"]
        assert (stored.outcome, stored.last_seq) == ("completed", 99)
        token_row = db.get(ApiToken, ids[ApiToken])
        assert token_row is not None
        assert token_row.revoked
        # Delete: a token can go; the user it belonged to stays.
        db.delete(token_row)
        db.commit()
        assert db.get(ApiToken, ids[ApiToken]) is None
        assert db.exec(select(User)).one().name == "op"


def test_a_user_is_found_by_name_and_a_token_by_its_hash(engine: sa.Engine) -> None:
    secret = "cp_" + "x" * 40
    with Session(engine) as db:
        user = _user(db, "integration-bot", Role.INTEGRATION)
        digest = hashlib.sha256(secret.encode()).hexdigest()
        db.add(ApiToken(user_id=user.id, name="ci", token_hash=digest, prefix=secret[:7]))
        db.commit()
    with Session(engine) as db:
        found = db.exec(
            select(ApiToken).where(
                ApiToken.token_hash == hashlib.sha256(secret.encode()).hexdigest()
            )
        ).one()
        owner = db.exec(select(User).where(User.name == "integration-bot")).one()
        assert found.user_id == owner.id
        assert owner.role == Role.INTEGRATION


@pytest.mark.parametrize(
    "duplicate",
    ["user name", "subject code", "token hash", "token name of one user"],
)
def test_unique_names_are_refused_twice(engine: sa.Engine, duplicate: str) -> None:
    with Session(engine) as db:
        user = _user(db)
        other = _user(db, "other")
        _subject(db, user, "S-1")
        db.add(ApiToken(user_id=user.id, name="a", token_hash="1" * 64, prefix="p"))
        db.commit()
        second: User | Subject | ApiToken = {
            "user name": lambda: User(name="op", role=Role.REVIEWER),
            "subject code": lambda: Subject(code="S-1", created_by=other.id),
            "token hash": lambda: ApiToken(
                user_id=other.id, name="b", token_hash="1" * 64, prefix="p"
            ),
            "token name of one user": lambda: ApiToken(
                user_id=user.id, name="a", token_hash="2" * 64, prefix="p"
            ),
        }[duplicate]()
        db.add(second)
        with pytest.raises(IntegrityError):
            db.commit()


def test_the_same_token_name_is_allowed_for_two_users(engine: sa.Engine) -> None:
    with Session(engine) as db:
        first, second = _user(db, "a"), _user(db, "b")
        db.add(ApiToken(user_id=first.id, name="laptop", token_hash="1" * 64, prefix="p"))
        db.add(ApiToken(user_id=second.id, name="laptop", token_hash="2" * 64, prefix="p"))
        db.commit()
        assert len(db.exec(select(ApiToken)).all()) == 2


def test_foreign_keys_are_enforced(engine: sa.Engine) -> None:
    with Session(engine) as db:
        db.add(ApiToken(user_id=12345, name="orphan", token_hash="3" * 64, prefix="p"))
        with pytest.raises(IntegrityError):
            db.commit()


def test_a_user_with_records_cannot_be_deleted(engine: sa.Engine) -> None:
    with Session(engine) as db:
        user = _user(db)
        _subject(db, user)
        db.delete(user)
        with pytest.raises(IntegrityError):
            db.commit()


@pytest.mark.parametrize(
    ("model", "column"),
    [("user", "role"), ("calibration", "status"), ("target", "method")],
)
def test_values_outside_their_set_are_refused(engine: sa.Engine, model: str, column: str) -> None:
    with Session(engine) as db:
        user = _user(db)
        subject = _subject(db, user)
        row: User | Calibration | Target = {
            "user": lambda: User(name="x", role="superuser"),
            "calibration": lambda: Calibration(
                method="m", matrices={}, status="maybe", created_by=user.id
            ),
            "target": lambda: Target(
                subject_id=subject.id,
                method="guessed",
                T_marker_target=IDENTITY,
                created_by=user.id,
            ),
        }[model]()
        db.add(row)
        with pytest.raises(IntegrityError, match=column):
            db.commit()


def test_naive_timestamps_are_refused(engine: sa.Engine) -> None:
    with Session(engine) as db:
        db.add(User(name="naive", role=Role.ADMIN, created_at=datetime(2026, 1, 1)))
        with pytest.raises(StatementError, match="timezone-aware") as refused:
            db.commit()
        assert isinstance(refused.value.orig, InvalidInput)


def test_json_columns_refuse_nan(engine: sa.Engine) -> None:
    with Session(engine) as db:
        user = _user(db)
        db.add(Subject(code="nan", head_measurements={"x_m": float("nan")}, created_by=user.id))
        # SQLAlchemy wraps the serializer's error on SQLite; psycopg serializes in the driver.
        with pytest.raises((StatementError, ValueError), match="not JSON compliant"):
            db.commit()


# --------------------------------------------------------------------------- event chain


def _append_some(engine: sa.Engine, n: int) -> list[int]:
    with Session(engine) as db:
        user = _user(db, "auditor")
        treatment = _treatment(db, user)
        ids = []
        for i in range(n):
            entry = events.append_event(
                db,
                kind="test.event",
                payload={"i": i, "values": (0.1, 2.5e-9), "name": "é"},
                user_id=user.id if i % 2 else None,
                treatment_id=treatment.id if i % 3 else None,
            )
            ids.append(entry.id)
        db.commit()
    return ids


def _allow_tampering(engine: sa.Engine) -> None:
    """Remove the append-only triggers: what someone with DDL rights could do."""
    with engine.begin() as connection:
        if connection.dialect.name == "postgresql":
            connection.exec_driver_sql("DROP TRIGGER event_log_append_only ON event_log")
        else:
            connection.exec_driver_sql("DROP TRIGGER event_log_no_update")
            connection.exec_driver_sql("DROP TRIGGER event_log_no_delete")


def _verify(engine: sa.Engine) -> events.ChainVerdict:
    with Session(engine) as db:
        return events.verify_chain(db)


def test_an_empty_log_verifies(engine: sa.Engine) -> None:
    verdict = _verify(engine)
    assert (verdict.ok, verdict.rows, verdict.first_bad_id) == (True, 0, None)
    assert verdict.head_hash == events.GENESIS_HASH


def test_appended_events_form_a_verifiable_chain(engine: sa.Engine) -> None:
    ids = _append_some(engine, 7)
    assert ids == list(range(1, 8))
    verdict = _verify(engine)
    assert (verdict.ok, verdict.rows, verdict.first_bad_id) == (True, 7, None)
    with Session(engine) as db:
        entries = db.exec(select(EventLog).order_by(EventLog.id)).all()
        assert entries[0].prev_hash == events.GENESIS_HASH
        assert all(b.prev_hash == a.hash for a, b in itertools.pairwise(entries))
        assert entries[0].payload["values"] == [0.1, 2.5e-9]  # stored as its JSON round trip
        assert entries[0].t_utc.tzinfo == UTC
        assert verdict.head_hash == entries[-1].hash


def test_an_event_commits_or_rolls_back_with_the_callers_transaction(engine: sa.Engine) -> None:
    with Session(engine) as db:
        events.append_event(db, kind="kept", payload={})
        db.commit()
        events.append_event(db, kind="rolled.back", payload={})
        db.rollback()
        events.append_event(db, kind="kept.too", payload={})
        db.commit()
        kinds = db.exec(select(EventLog.kind).order_by(EventLog.id)).all()
    assert kinds == ["kept", "kept.too"]
    assert _verify(engine).ok


def test_the_database_refuses_to_change_or_delete_events(engine: sa.Engine) -> None:
    _append_some(engine, 2)
    for statement in (
        "UPDATE event_log SET kind = 'edited' WHERE id = 1",
        "DELETE FROM event_log WHERE id = 2",
    ):
        with pytest.raises(sa.exc.DBAPIError, match="append-only"), engine.begin() as connection:
            connection.exec_driver_sql(statement)
    assert _verify(engine).rows == 2


def test_truncating_the_event_log_is_refused_on_postgresql(
    postgres_cluster: PostgresCluster,
) -> None:
    # SQLite has no TRUNCATE; its DELETE is refused (the test above).
    name = postgres_cluster.create_database()
    url = postgres_cluster.url(name)
    try:
        migrate(url)
        db_engine = make_engine(url)
        try:
            _append_some(db_engine, 1)
            with (
                pytest.raises(sa.exc.DBAPIError, match="append-only"),
                db_engine.begin() as connection,
            ):
                connection.exec_driver_sql("TRUNCATE event_log CASCADE")
            assert _verify(db_engine).rows == 1
        finally:
            db_engine.dispose()
    finally:
        postgres_cluster.drop_database(name)


@pytest.mark.parametrize(
    ("tamper", "bad_id"),
    [
        ("UPDATE event_log SET payload = '{\"i\": 99}' WHERE id = 3", 3),
        ("UPDATE event_log SET kind = 'other' WHERE id = 1", 1),
        ("UPDATE event_log SET t_mono_ns = t_mono_ns + 1 WHERE id = 5", 5),
        ("UPDATE event_log SET user_id = NULL WHERE id = 2", 2),
        ("UPDATE event_log SET hash = '" + "f" * 64 + "' WHERE id = 4", 4),
        ("UPDATE event_log SET prev_hash = '" + "e" * 64 + "' WHERE id = 2", 2),
        ("DELETE FROM event_log WHERE id = 3", 4),
        ("DELETE FROM event_log WHERE id = 1", 2),
        ("DELETE FROM event_log WHERE id >= 5", 5),
        ("UPDATE event_chain_head SET last_hash = '" + "d" * 64 + "'", 6),
    ],
)
def test_tampering_with_any_entry_is_found_at_that_entry(
    engine: sa.Engine, tamper: str, bad_id: int
) -> None:
    _append_some(engine, 6)
    _allow_tampering(engine)
    with engine.begin() as connection:
        connection.exec_driver_sql(tamper)
    verdict = _verify(engine)
    assert not verdict.ok
    assert verdict.first_bad_id == bad_id, verdict.reason
    assert verdict.rows < 6


def test_swapping_two_entries_is_found_at_the_first(engine: sa.Engine) -> None:
    _append_some(engine, 5)
    _allow_tampering(engine)
    with engine.begin() as connection:  # ids 2 and 3 exchange places
        connection.exec_driver_sql("UPDATE event_log SET id = 1000 WHERE id = 2")
        connection.exec_driver_sql("UPDATE event_log SET id = 2 WHERE id = 3")
        connection.exec_driver_sql("UPDATE event_log SET id = 3 WHERE id = 1000")
    verdict = _verify(engine)
    assert (verdict.ok, verdict.first_bad_id, verdict.rows) == (False, 2, 1)


def test_a_rewritten_timestamp_is_found(engine: sa.Engine) -> None:
    _append_some(engine, 3)
    _allow_tampering(engine)
    with Session(engine) as db:
        entry = db.get(EventLog, 2)
        assert entry is not None
        entry.t_utc = entry.t_utc + timedelta(seconds=1)
        db.commit()
    verdict = _verify(engine)
    assert (verdict.ok, verdict.first_bad_id) == (False, 2)


def test_concurrent_appends_from_two_threads_keep_the_chain_valid(engine: sa.Engine) -> None:
    per_thread = 40
    start = threading.Barrier(2)
    failures: list[BaseException] = []

    def writer(name: str) -> None:
        try:
            start.wait(timeout=30)
            for i in range(per_thread):
                with Session(engine) as db:
                    events.append_event(db, kind=f"thread.{name}", payload={"i": i})
                    db.commit()
        except BaseException as exc:  # reported to the test below
            failures.append(exc)

    threads = [threading.Thread(target=writer, args=(name,)) for name in "ab"]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=120)
    assert not any(thread.is_alive() for thread in threads)
    assert failures == []
    verdict = _verify(engine)
    assert (verdict.ok, verdict.rows) == (True, 2 * per_thread), verdict.reason
    with Session(engine) as db:
        for name in "ab":
            payloads = db.exec(
                select(EventLog.payload).where(EventLog.kind == f"thread.{name}")
            ).all()
            assert sorted(p["i"] for p in payloads) == list(range(per_thread))


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        ({"kind": "", "payload": {}}, "kind"),
        ({"kind": "k" * 65, "payload": {}}, "kind"),
        ({"kind": "x", "payload": [1, 2]}, "payload"),
        ({"kind": "x", "payload": {"force_n": float("nan")}}, "finite"),
        ({"kind": "x", "payload": {"when": datetime.now(UTC)}}, "JSON"),
        ({"kind": "x", "payload": {}, "t_mono_ns": -1}, "t_mono_ns"),
        ({"kind": "x", "payload": {}, "user_id": True}, "user_id"),
    ],
)
def test_bad_events_are_refused_before_anything_is_written(
    engine: sa.Engine, arguments: dict[str, object], message: str
) -> None:
    with Session(engine) as db:
        with pytest.raises(InvalidInput, match=message):
            events.append_event(db, **arguments)  # type: ignore[arg-type]
        db.commit()
    assert _verify(engine).rows == 0


def test_entry_hash_covers_every_field() -> None:
    fields: dict[str, object] = {
        "id": 1,
        "t_utc": datetime(2026, 1, 1, tzinfo=UTC),
        "t_mono_ns": 5,
        "user_id": None,
        "treatment_id": 2,
        "kind": "k",
        "payload": {"a": 1},
    }
    reference = events.entry_hash(events.GENESIS_HASH, **fields)  # type: ignore[arg-type]
    changed = {
        "id": 2,
        "t_utc": datetime(2026, 1, 1, 0, 0, 0, 1, tzinfo=UTC),
        "t_mono_ns": 6,
        "user_id": 1,
        "treatment_id": None,
        "kind": "j",
        "payload": {"a": 1.5},
    }
    for name, value in changed.items():
        other = events.entry_hash(events.GENESIS_HASH, **{**fields, name: value})  # type: ignore[arg-type]
        assert other != reference, name
    assert events.entry_hash("1" * 64, **fields) != reference  # type: ignore[arg-type]


# --------------------------------------------------------------------------- telemetry

_EXACT_FIELDS = (
    "seq",
    "t_s",
    "mono_s",
    "cycle",
    "session_state",
    "phase",
    "flags",
    "tracker_frame",
)
_F32_MAX = float(np.finfo(np.float32).max)
_F32_LIMIT = 2.0**128 - 2.0**103
"""Half an ulp above float32's largest value: from here on float32 rounds to inf (ties to even)."""

_STORABLE = st.one_of(
    st.floats(min_value=-_F32_MAX, max_value=_F32_MAX),  # float64 subnormals included
    st.floats(width=32),  # every float32: NaN, ±inf, subnormals
    st.sampled_from([math.nextafter(_F32_LIMIT, 0.0), -math.nextafter(_F32_LIMIT, 0.0), 1e-300]),
)
"""Values a rounded field can hold: finite values float32 does not round to inf, NaN, ±inf."""


@st.composite
def _storable_rows(draw: st.DrawFn) -> np.ndarray:
    """1-4 rows of arbitrary bytes, their rounded fields holding values of :data:`_STORABLE`."""
    n = draw(st.integers(min_value=1, max_value=4))
    size = n * TELEMETRY_DTYPE.itemsize
    rows = np.frombuffer(draw(st.binary(min_size=size, max_size=size)), TELEMETRY_DTYPE).copy()
    for name in telemetry.ROUNDED_FIELDS:
        lanes = rows[name].size
        values = draw(st.lists(_STORABLE, min_size=lanes, max_size=lanes))
        rows[name] = np.array(values, dtype=np.float64).reshape(rows[name].shape)
    return rows


def _assert_stored_as_promised(stored: np.ndarray, rows: np.ndarray) -> None:
    """Exact fields bit for bit; rounded fields np.float32(x) widened (-0.0 too), NaN as NaN."""
    for name in _EXACT_FIELDS:
        assert stored[name].tobytes() == rows[name].tobytes(), name
    for name in telemetry.ROUNDED_FIELDS:
        original, got = rows[name].ravel(), stored[name].ravel()
        nan = np.isnan(original)
        assert np.array_equal(np.isnan(got), nan), name
        expected = np.array([np.float32(x) for x in original[~nan]], dtype=np.float64)
        assert got[~nan].tobytes() == expected.tobytes(), name
        finite = np.isfinite(original)  # the documented bound: 2**-24 relative, 2**-150 absolute
        error = np.abs(got[finite] - original[finite])
        assert np.all(error <= np.maximum(2.0**-24 * np.abs(original[finite]), 2.0**-150)), name


def _shuffle_zlib(rows: np.ndarray) -> bytes:
    """``shuffle-zlib/1`` as docs/storage.md specifies it (the first version wrote it)."""
    planes = [
        np.ascontiguousarray(rows[name])
        .view(np.uint8)
        .reshape(len(rows), -1, TELEMETRY_DTYPE[name].base.itemsize)
        .transpose(1, 2, 0)
        .tobytes()
        for name in TELEMETRY_DTYPE.names or ()
    ]
    return zlib.compress(b"".join(planes), 6)


def test_only_measured_and_derived_floats_are_rounded() -> None:
    names = set(TELEMETRY_DTYPE.names or ())
    floats = {name for name in names if TELEMETRY_DTYPE[name].base == np.float64}
    assert set(telemetry.ROUNDED_FIELDS) == floats - {"t_s", "mono_s"}
    assert names - set(telemetry.ROUNDED_FIELDS) == set(_EXACT_FIELDS)
    assert set(telemetry.DELTA_FIELDS) <= set(_EXACT_FIELDS)


@settings(max_examples=60, deadline=None)
@given(
    st.integers(min_value=1, max_value=12).flatmap(
        lambda n: st.binary(
            min_size=n * TELEMETRY_DTYPE.itemsize, max_size=n * TELEMETRY_DTYPE.itemsize
        )
    )
)
def test_the_lossless_codec_round_trips_any_bytes_exactly(raw: bytes) -> None:
    rows = np.frombuffer(raw, dtype=TELEMETRY_DTYPE)
    data = telemetry.encode_rows(rows, telemetry.LOSSLESS_CODEC)
    assert data == _shuffle_zlib(rows)  # the format the first version wrote, unchanged
    decoded = telemetry.decode_rows(data, len(rows), telemetry.LOSSLESS_CODEC)
    assert decoded.dtype == TELEMETRY_DTYPE
    assert decoded.tobytes() == raw


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.floats(allow_nan=True, allow_infinity=False, width=64), min_size=1, max_size=30),
    st.lists(st.integers(min_value=0, max_value=2**32 - 1), min_size=1, max_size=30),
)
def test_the_chunk_summary_bounds_every_row(forces: list[float], flags: list[int]) -> None:
    n = min(len(forces), len(flags))
    rows = _rows(0, n)
    rows["force_meas_n"] = forces[:n]
    rows["flags"] = flags[:n]
    low, high = telemetry.summarize_rows(rows)
    finite = np.asarray(forces[:n])[~np.isnan(forces[:n])]
    if finite.size:
        assert low["force_meas_n"] == finite.min() and high["force_meas_n"] == finite.max()
    else:
        assert np.isnan(low["force_meas_n"]) and np.isnan(high["force_meas_n"])
    assert int(low["flags"]) == int(np.bitwise_and.reduce(rows["flags"]))
    assert int(high["flags"]) == int(np.bitwise_or.reduce(rows["flags"]))
    assert np.all(low["tcp_pose"] <= rows["tcp_pose"]) and np.all(
        rows["tcp_pose"] <= high["tcp_pose"]
    )


@settings(max_examples=80, deadline=None)
@given(_storable_rows())
def test_the_codec_keeps_exact_fields_bit_for_bit_and_rounds_the_rest_to_float32(
    rows: np.ndarray,
) -> None:
    decoded = telemetry.decode_rows(telemetry.encode_rows(rows), len(rows))
    assert telemetry.CODEC != telemetry.LOSSLESS_CODEC
    assert decoded.dtype == TELEMETRY_DTYPE
    _assert_stored_as_promised(decoded, rows)
    assert telemetry.round_rows(rows).tobytes() == decoded.tobytes()


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("wrench_meas", 3.5e38),
        ("e_n_m", -1e300),
        ("tcp_pose", _F32_LIMIT),
        ("late_s", float(np.finfo(np.float64).max)),
    ],
)
def test_a_finite_value_float32_cannot_hold_is_refused_naming_its_field(
    field: str, value: float
) -> None:
    rows = _rows(40, 10)
    rows[field][3] = value
    for encode in (telemetry.encode_rows, telemetry.round_rows):
        with pytest.raises(telemetry.TelemetryFormatError, match=f"field {field} holds .* seq 43"):
            encode(rows)


def test_the_largest_value_below_the_limit_rounds_to_float32s_largest() -> None:
    rows = _rows(0, 2)
    rows["force_meas_n"] = [math.nextafter(_F32_LIMIT, 0.0), -math.nextafter(_F32_LIMIT, 0.0)]
    decoded = telemetry.decode_rows(telemetry.encode_rows(rows), 2)
    assert decoded["force_meas_n"].tolist() == [_F32_MAX, -_F32_MAX]


def test_a_chunk_float32_cannot_hold_is_stored_exactly_with_the_lossless_codec(
    engine: sa.Engine, caplog: pytest.LogCaptureFixture
) -> None:
    with Session(engine) as db:
        treatment_id = _treatment(db).id
    assert treatment_id is not None
    rows = _rows(0, 1000)
    rows["force_meas_n"][700] = 1e39  # a bug's value: kept as it is, neither refused nor inf
    with caplog.at_level(logging.WARNING, logger="server.db.telemetry"):
        _write(engine, treatment_id, rows[:500])
        _write(engine, treatment_id, rows[500:])
    assert "force_meas_n holds 1e+39 at seq 700" in caplog.text
    assert "shuffle-zlib/1" in caplog.text
    with Session(engine) as db:
        chunks = db.exec(select(TelemetryChunk).order_by(TelemetryChunk.seq_first)).all()
        assert [c.codec for c in chunks] == [telemetry.CODEC, telemetry.LOSSLESS_CODEC]
        stored = telemetry.read_rows(db, treatment_id)
        view = telemetry.overview(db, treatment_id, 2)
    _assert_stored_as_promised(stored[:500], rows[:500])
    assert stored[500:].tobytes() == rows[500:].tobytes()
    assert view["max"]["force_meas_n"][1] == 1e39


def test_chunks_round_trip_as_the_codec_promises(engine: sa.Engine) -> None:
    with Session(engine) as db:
        treatment_id = _treatment(db).id
    assert treatment_id is not None
    rows = _rows(1000, 1250, seed=3)
    rows["e_n_m"][5] = -0.0  # a signed zero, a NaN with a payload, ±inf, an underflow survive
    rows["theta_rad"][7] = np.frombuffer(b"\x01\x00\x00\x00\x00\x00\xf8\x7f", "<f8")[0]
    rows["wrench_meas"][9] = [np.inf, -np.inf, 0.1, 1e-300, -1e-300, 1e-40]
    rows["mono_s"][600:] += 2.0**21  # the monotonic clock crosses a binade: exact all the same
    for start in range(0, len(rows), 500):
        _write(engine, treatment_id, rows[start : start + 500])
    with Session(engine) as db:
        stored = telemetry.read_rows(db, treatment_id)
        assert stored.dtype == TELEMETRY_DTYPE
        _assert_stored_as_promised(stored, rows)
        assert np.signbit(stored["e_n_m"][5]) and np.isnan(stored["theta_rad"][7])
        assert stored["wrench_meas"][9].tolist() == [
            np.inf,
            -np.inf,
            float(np.float32(0.1)),
            0.0,
            -0.0,
            float(np.float32(1e-40)),  # a float32 subnormal
        ]
        assert telemetry.stored_rows(db, treatment_id) == 1250
        assert telemetry.sequence_gaps(db, treatment_id) == []
        chunks = db.exec(select(TelemetryChunk).order_by(TelemetryChunk.seq_first)).all()
        assert [(c.seq_first, c.seq_last, c.codec) for c in chunks] == [
            (1000, 1499, telemetry.CODEC),
            (1500, 1999, telemetry.CODEC),
            (2000, 2249, telemetry.CODEC),
        ]
        assert chunks[0].t_first == rows["t_s"][:500].min()
        lossless = sum(len(_shuffle_zlib(rows[s : s + 500])) for s in range(0, len(rows), 500))
        assert sum(len(c.data) for c in chunks) < lossless < rows.nbytes


def test_chunks_of_the_lossless_codec_still_decode_next_to_new_ones(engine: sa.Engine) -> None:
    with Session(engine) as db:
        treatment_id = _treatment(db).id
        assert treatment_id is not None
        rows = _rows(0, 1000)
        old = rows[:500]
        db.add(  # a chunk as the first version wrote it
            TelemetryChunk(
                treatment_id=treatment_id,
                seq_first=0,
                seq_last=499,
                t_first=float(old["t_s"].min()),
                t_last=float(old["t_s"].max()),
                codec="shuffle-zlib/1",
                layout=telemetry.LAYOUT,
                data=_shuffle_zlib(old),
                summary=telemetry.summarize_rows(old).tobytes(),
            )
        )
        db.commit()
    _write(engine, treatment_id, rows[500:])
    t_from, t_to = float(rows["t_s"][450]), float(rows["t_s"][550])
    with Session(engine) as db:
        stored = telemetry.read_rows(db, treatment_id)
        window = telemetry.read_rows(db, treatment_id, t_from=t_from, t_to=t_to)
        view = telemetry.overview(db, treatment_id, 1)
    assert stored[:500].tobytes() == old.tobytes()
    _assert_stored_as_promised(stored[500:], rows[500:])
    assert window.tobytes() == stored[(stored["t_s"] >= t_from) & (stored["t_s"] <= t_to)].tobytes()
    assert view["max"]["force_meas_n"][0] == np.fmax.reduce(stored["force_meas_n"])


def test_the_overview_shows_the_extremes_of_the_stored_rows(engine: sa.Engine) -> None:
    with Session(engine) as db:
        treatment_id = _treatment(db).id
    assert treatment_id is not None
    rows = _rows(0, 1000)
    rows["force_meas_n"][321] = 42.123456789  # not a float32: its rounding is the extreme
    rows["e_n_m"][654] = -0.987654321
    for start in (0, 500):
        _write(engine, treatment_id, rows[start : start + 500])
    with Session(engine) as db:
        stored = telemetry.read_rows(db, treatment_id)
        view = telemetry.overview(db, treatment_id, 2)
    for k, part in enumerate((stored[:500], stored[500:])):
        for name in telemetry.ROUNDED_FIELDS:
            low, high = np.fmin.reduce(part[name], axis=0), np.fmax.reduce(part[name], axis=0)
            assert np.array_equal(view["min"][name][k], low, equal_nan=True), name
            assert np.array_equal(view["max"][name][k], high, equal_nan=True), name
    assert view["max"]["force_meas_n"][0] == float(np.float32(42.123456789)) != 42.123456789
    assert view["min"]["e_n_m"][1] == float(np.float32(-0.987654321))


def test_a_time_window_reads_only_its_rows(engine: sa.Engine) -> None:
    with Session(engine) as db:
        treatment_id = _treatment(db).id
    assert treatment_id is not None
    rows = _rows(0, 2000)
    for start in range(0, 2000, 500):
        _write(engine, treatment_id, rows[start : start + 500])
    t_from, t_to = float(rows["t_s"][640]), float(rows["t_s"][1490])
    with Session(engine) as db:
        window = telemetry.read_rows(db, treatment_id, t_from=t_from, t_to=t_to)
        expected = rows[(rows["t_s"] >= t_from) & (rows["t_s"] <= t_to)]  # t_s is exact
        _assert_stored_as_promised(window, expected)
        assert len(telemetry.read_rows(db, treatment_id, t_from=1e9)) == 0
        with pytest.raises(InvalidInput, match="t_from"):
            telemetry.read_rows(db, treatment_id, t_from=2.0, t_to=1.0)


@pytest.mark.parametrize(
    ("first", "n", "stored"),
    [(0, 10, "0..499"), (499, 2, "500..999"), (200, 100, "0..499"), (990, 20, "500..999")],
)
def test_rows_that_overlap_a_stored_chunk_are_refused(
    engine: sa.Engine, first: int, n: int, stored: str
) -> None:
    with Session(engine) as db:
        treatment_id = _treatment(db).id
    assert treatment_id is not None
    _write(engine, treatment_id, _rows(0, 500))
    _write(engine, treatment_id, _rows(500, 500))
    with Session(engine) as db:
        with pytest.raises(InvalidInput, match=f"overlap the stored chunk seq {stored}"):
            telemetry.write_chunk(db, treatment_id, _rows(first, n))
        assert telemetry.stored_rows(db, treatment_id) == 1000


def test_the_same_seq_in_another_session_is_not_an_overlap(engine: sa.Engine) -> None:
    with Session(engine) as db:
        user = _user(db)
        first, second = _treatment(db, user).id, _treatment(db, _user(db, "op2")).id
    assert first is not None and second is not None
    _write(engine, first, _rows(0, 100))
    _write(engine, second, _rows(0, 100))
    with Session(engine) as db:
        assert telemetry.stored_rows(db, first) == telemetry.stored_rows(db, second) == 100


def test_a_gap_inside_a_chunk_is_refused(engine: sa.Engine) -> None:
    with Session(engine) as db:
        treatment_id = _treatment(db).id
        assert treatment_id is not None
        rows = np.concatenate([_rows(0, 10), _rows(11, 10)])
        with pytest.raises(InvalidInput, match="seq 9 is followed by 11 at row 10"):
            telemetry.write_chunk(db, treatment_id, rows)


@pytest.mark.parametrize(
    ("rows", "message"),
    [
        (np.zeros(3), "TELEMETRY_DTYPE"),
        (np.zeros((2, 2), dtype=TELEMETRY_DTYPE), "1-D"),
        (np.zeros(0, dtype=TELEMETRY_DTYPE), "1 to"),
        (np.zeros(telemetry.MAX_CHUNK_ROWS + 1, dtype=TELEMETRY_DTYPE), "1 to"),
        ([1, 2, 3], "TELEMETRY_DTYPE"),
    ],
)
def test_malformed_rows_are_refused(engine: sa.Engine, rows: object, message: str) -> None:
    with Session(engine) as db:
        treatment_id = _treatment(db).id
        assert treatment_id is not None
        with pytest.raises(InvalidInput, match=message):
            telemetry.write_chunk(db, treatment_id, rows)  # type: ignore[arg-type]


def test_rows_without_a_finite_time_are_refused(engine: sa.Engine) -> None:
    with Session(engine) as db:
        treatment_id = _treatment(db).id
        assert treatment_id is not None
        rows = _rows(0, 5)
        rows["t_s"][2] = np.nan
        with pytest.raises(InvalidInput, match="t_s"):
            telemetry.write_chunk(db, treatment_id, rows)


def test_an_unknown_session_is_refused_everywhere(engine: sa.Engine) -> None:
    with Session(engine) as db:
        for call in (
            lambda: telemetry.write_chunk(db, 404, _rows(0, 5)),
            lambda: telemetry.read_rows(db, 404),
            lambda: telemetry.overview(db, 404, 10),
            lambda: telemetry.stored_rows(db, 404),
            lambda: telemetry.sequence_gaps(db, 404),
        ):
            with pytest.raises(InvalidInput, match="no treatment session with id 404"):
                call()


def test_sequence_gaps_find_a_missing_chunk_and_missing_ends(engine: sa.Engine) -> None:
    with Session(engine) as db:
        treatment_id = _treatment(db).id
    assert treatment_id is not None
    for first in (100, 200, 400):  # 300..399 never arrived
        _write(engine, treatment_id, _rows(first, 100))
    with Session(engine) as db:
        assert telemetry.sequence_gaps(db, treatment_id) == [(300, 399)]
        assert telemetry.stored_rows(db, treatment_id) == 300
        treatment = db.get(TreatmentSession, treatment_id)
        assert treatment is not None
        treatment.first_seq, treatment.last_seq = 50, 520  # what the session expected
        db.commit()
        assert telemetry.sequence_gaps(db, treatment_id) == [(50, 99), (300, 399), (500, 520)]


def test_sequence_gaps_with_nothing_stored(engine: sa.Engine) -> None:
    with Session(engine) as db:
        treatment = _treatment(db)
        assert treatment.id is not None
        assert telemetry.sequence_gaps(db, treatment.id) == []
        treatment.first_seq, treatment.last_seq = 0, 9
        db.commit()
        assert telemetry.sequence_gaps(db, treatment.id) == [(0, 9)]


@pytest.mark.parametrize("points", [1, 7, 40, 1000])
def test_overview_has_at_most_points_spans_covering_the_session(
    engine: sa.Engine, points: int
) -> None:
    with Session(engine) as db:
        treatment_id = _treatment(db).id
    assert treatment_id is not None
    rows = _rows(0, 40 * 250)
    rows["force_meas_n"][3333] = 42.0  # one spike: the envelope keeps it
    rows["flags"][7777] |= int(Flag.SAFETY_TRIP)
    for start in range(0, len(rows), 250):
        _write(engine, treatment_id, rows[start : start + 250])
    with Session(engine) as db:
        view = telemetry.overview(db, treatment_id, points)
    assert view.dtype == telemetry.OVERVIEW_DTYPE
    assert 1 <= len(view) <= points
    assert len(view) == min(points, 40)
    assert view["seq_first"][0] == 0 and view["seq_last"][-1] == len(rows) - 1
    assert view["t_first"][0] == rows["t_s"].min() and view["t_last"][-1] == rows["t_s"].max()
    assert np.all(view["seq_first"][1:] == view["seq_last"][:-1] + 1)
    assert view["rows"].sum() == len(rows)
    assert view["max"]["force_meas_n"].max() == 42.0
    assert np.all(view["min"]["force_meas_n"] <= view["max"]["force_meas_n"])
    tripped = (view["max"]["flags"] & int(Flag.SAFETY_TRIP)) != 0
    assert tripped.sum() == 1
    assert np.all(view["min"]["flags"] & int(Flag.IN_CONTACT))
    assert np.all(np.isnan(view["max"]["coil_marker"]))  # never seen: NaN, not 0
    spike = int(np.flatnonzero(view["max"]["force_meas_n"] == 42.0)[0])
    assert view["seq_first"][spike] <= 3333 <= view["seq_last"][spike]


def test_overview_of_an_empty_session_is_empty(engine: sa.Engine) -> None:
    with Session(engine) as db:
        treatment_id = _treatment(db).id
        assert treatment_id is not None
        assert len(telemetry.overview(db, treatment_id, 100)) == 0
        with pytest.raises(InvalidInput, match="points"):
            telemetry.overview(db, treatment_id, 0)


@pytest.mark.parametrize(("column", "value"), [("layout", "0123456789abcdef"), ("codec", "lz4/1")])
def test_a_chunk_of_another_layout_or_codec_is_refused_not_misread(
    engine: sa.Engine, column: str, value: str
) -> None:
    with Session(engine) as db:
        treatment_id = _treatment(db).id
    assert treatment_id is not None
    _write(engine, treatment_id, _rows(0, 10))
    with Session(engine) as db:
        chunk = db.exec(select(TelemetryChunk)).one()
        setattr(chunk, column, value)
        db.commit()
        with pytest.raises(telemetry.TelemetryFormatError, match=f"chunk {chunk.id} is .*{value}"):
            telemetry.read_rows(db, treatment_id)


@pytest.mark.parametrize("codec", [telemetry.CODEC, telemetry.LOSSLESS_CODEC])
def test_damaged_chunk_data_is_reported(codec: str) -> None:
    with pytest.raises(telemetry.TelemetryFormatError, match="damaged"):
        telemetry.decode_rows(b"not compressed", 1, codec)
    with pytest.raises(telemetry.TelemetryFormatError, match="rows need"):
        telemetry.decode_rows(telemetry.encode_rows(_rows(0, 3), codec), 4, codec)


def test_an_unknown_codec_is_refused_both_ways() -> None:
    with pytest.raises(telemetry.TelemetryFormatError, match="unknown telemetry codec 'lz4/1'"):
        telemetry.decode_rows(b"", 1, "lz4/1")
    with pytest.raises(InvalidInput, match="unknown telemetry codec 'lz4/1'"):
        telemetry.encode_rows(_rows(0, 3), "lz4/1")


_SMALL_CHUNK = telemetry.encode_rows(_rows(0, 20, seed=5))


@settings(max_examples=200, deadline=None)
@given(st.integers(min_value=0, max_value=len(_SMALL_CHUNK) - 1), st.integers(1, 255))
def test_any_changed_byte_of_a_chunk_is_refused_not_misread(position: int, change: int) -> None:
    damaged = bytearray(_SMALL_CHUNK)
    damaged[position] ^= change  # the xz container's CRC-32s cover headers and data
    with pytest.raises(telemetry.TelemetryFormatError):
        telemetry.decode_rows(bytes(damaged), 20)


def test_concurrent_chunk_writers_never_store_an_overlap(engine: sa.Engine) -> None:
    with Session(engine) as db:
        treatment_id = _treatment(db).id
    assert treatment_id is not None
    start = threading.Barrier(2)
    outcomes: list[str] = []

    def writer() -> None:
        start.wait(timeout=30)
        with Session(engine) as db:
            try:
                telemetry.write_chunk(db, treatment_id, _rows(0, 100))
                db.commit()
                outcomes.append("stored")
            except InvalidInput:
                outcomes.append("refused")

    threads = [threading.Thread(target=writer) for _ in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=60)
    assert sorted(outcomes) == ["refused", "stored"]
    with Session(engine) as db:
        assert telemetry.stored_rows(db, treatment_id) == 100
