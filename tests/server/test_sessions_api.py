"""A treatment session through the REST API on the paced twin: calibrate (single sample),
register, target, plan, confirm, reach contact, finish; every telemetry row of the session
recorded; the control lock and the roles enforced; errors are 404/409 with their reasons."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlmodel import Session, select
from support import apps

from server.db.events import verify_chain
from server.db.models import EventLog
from server.db.telemetry import sequence_gaps, stored_rows
from sim.twin import Twin, TwinParams


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory):
    yield from apps.console(tmp_path_factory)


@pytest.fixture(scope="module")
def users(client):
    return apps.users(
        client,
        {
            "operator": ("op", "operator"),
            "op2": ("op2", "operator"),
            "reviewer": ("rev", "reviewer"),
            "integration": ("ris", "integration"),
        },
    )


def _ok(response: Any, code: int = 200) -> Any:
    assert response.status_code == code, response.text
    return response.json()


def _wait_state(client: TestClient, headers, session_id: int, states: set[str], timeout_s: float):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        _ok(client.post("/api/v1/control/heartbeat", headers=headers))
        state = _ok(client.get(f"/api/v1/sessions/{session_id}", headers=headers))["state"]
        if state in states:
            return state
        time.sleep(0.2)
    raise AssertionError(f"session {session_id} did not reach {states} in {timeout_s} s")


def test_a_robot_driven_calibration_moves_through_poses_and_stores_a_good_calibration(
    client, users
):
    op = users["operator"]
    # A shell the twin's arm reaches from its start pose (seed 0 at 0.3 m has a pose at the
    # elbow singularity: the run fails there, by design, on the force jump).
    body = {
        "no_subject_confirmed": True,
        "poses": 8,
        "speed_mps": 0.1,
        "seed": 1,
        "distance_m": 0.2,
    }
    refused = client.post("/api/v1/calibrations/multi-pose", json=body, headers=op)
    assert refused.status_code == 409 and "control lock" in refused.json()["detail"]
    unconfirmed = {**body, "no_subject_confirmed": False}
    _ok(client.post("/api/v1/control/lock", headers=op))
    assert (
        client.post("/api/v1/calibrations/multi-pose", json=unconfirmed, headers=op).status_code
        == 409
    )
    run = _ok(client.post("/api/v1/calibrations/multi-pose", json=body, headers=op), 202)
    busy = client.post("/api/v1/calibrations/multi-pose", json=body, headers=op)
    assert busy.status_code == 409 and "calibration run" in busy.json()["detail"]
    deadline = time.monotonic() + 120.0
    while True:
        view = _ok(client.get(f"/api/v1/calibrations/runs/{run['run_id']}", headers=op))
        if view["calibration_id"] is not None or view["stage"] in ("failed", "cancelled"):
            break
        assert time.monotonic() < deadline, view
        time.sleep(0.5)
    assert view["stage"] == "done", (view["cause"], view["message"])
    assert view["samples_taken"] + view["skipped"] == 8 and view["samples_taken"] >= 6
    calibration = _ok(client.get(f"/api/v1/calibrations/{view['calibration_id']}", headers=op))
    assert calibration["method"] == "multi-pose" and calibration["status"] == "pending"
    assert calibration["residuals"]["verdict"]["accepted"], calibration["residuals"]
    truth = Twin(TwinParams())
    T_base_cam = np.array(calibration["matrices"]["T_base_cam"])
    # the camera's pose itself is 2.4 m away: compare where it maps the head, as a user would
    x_head_cam = truth.T_cam_base @ truth.T_base_head()[:, 3]
    error = np.linalg.norm(T_base_cam @ x_head_cam - truth.T_base_head()[:, 3])
    assert error < 0.002, error
    _ok(client.delete("/api/v1/control/lock", headers=op))


@pytest.fixture(scope="module")
def prepared(client, users):
    """Subject, accepted single-sample calibration, registration, confirmed F3 target."""
    op = users["operator"]
    subject = _ok(client.post("/api/v1/subjects", json={"code": "S-1"}, headers=op), 201)
    deadline = time.monotonic() + 10.0
    while True:  # the robot must be at rest for 0.5 s with the coil marker seen
        response = client.post("/api/v1/calibrations/single-sample", headers=op)
        if response.status_code == 201 or time.monotonic() > deadline:
            break
        time.sleep(0.2)
    calibration = _ok(response, 201)
    assert calibration["status"] == "pending"
    accepted = _ok(client.post(f"/api/v1/calibrations/{calibration['id']}/accept", headers=op))
    assert accepted["status"] == "accepted" and accepted["valid_until"]
    truth = Twin(TwinParams()).landmarks_in_head_marker()
    landmarks = {}
    for name in truth:
        read = _ok(client.post("/api/v1/registrations/digitize", json={"point": name}, headers=op))
        landmarks[name] = read["position_marker"]
        # the stylus's FLE (0.5 mm RMS) plus the tracker's noise, well inside 3 mm
        assert np.linalg.norm(np.array(landmarks[name]) - truth[name]) < 0.003, name
        assert 0 <= read["spread_m"] < 0.002 and read["frames"] == 10
    scalp = [
        _ok(client.post("/api/v1/registrations/digitize", json={"point": "scalp"}, headers=op))[
            "position_marker"
        ]
        for _ in range(6)
    ]
    registration = _ok(
        client.post(
            "/api/v1/registrations",
            json={"subject_id": subject["id"], "landmarks": landmarks, "scalp_points": scalp},
            headers=op,
        ),
        201,
    )
    assert 0 <= registration["fre_m"] < 0.005
    target = _ok(
        client.post(
            "/api/v1/targets",
            json={"registration_id": registration["id"], "method": "10-20", "position": "F3"},
            headers=op,
        ),
        201,
    )
    assert target["confirmed"]
    return {
        "subject": subject["id"],
        "calibration": calibration["id"],
        "registration": registration["id"],
        "target": target["id"],
    }


def test_a_session_is_planned_confirmed_reaches_contact_and_finishes_recorded(
    client, users, prepared
):
    op = users["operator"]
    session = _ok(
        client.post(
            "/api/v1/sessions",
            json={
                "subject_id": prepared["subject"],
                "calibration_id": prepared["calibration"],
                "registration_id": prepared["registration"],
                "target_id": prepared["target"],
            },
            headers=op,
        ),
        201,
    )
    sid = session["id"]
    refused = client.post(f"/api/v1/sessions/{sid}/plan", headers=op)
    assert refused.status_code == 409 and "control lock" in refused.json()["detail"]
    _ok(client.post("/api/v1/control/lock", headers=op))
    taken = client.post("/api/v1/control/lock", headers=users["op2"])
    assert taken.status_code == 409 and "held by op" in taken.json()["detail"]
    preview = _ok(client.post(f"/api/v1/sessions/{sid}/plan", headers=op))
    assert preview["plan_id"] >= 1 and preview["duration_s"] > 0
    stale = client.post(f"/api/v1/sessions/{sid}/confirm", json={"plan_id": 999}, headers=op)
    assert stale.status_code == 409
    _ok(
        client.post(
            f"/api/v1/sessions/{sid}/confirm", json={"plan_id": preview["plan_id"]}, headers=op
        )
    )
    assert _wait_state(client, op, sid, {"in_contact", "fault", "done"}, 60.0) == "in_contact"
    time.sleep(1.0)
    _ok(client.post(f"/api/v1/sessions/{sid}/finish", headers=op))
    assert _wait_state(client, op, sid, {"done", "fault"}, 30.0) == "done"
    deadline = time.monotonic() + 5.0
    while (row := _ok(client.get(f"/api/v1/sessions/{sid}", headers=op)))["outcome"] is None:
        assert time.monotonic() < deadline, row
        time.sleep(0.1)
    assert row["outcome"] == "completed" and row["ended_at"] and not row["active"]
    states = [entry["state"] for entry in row["state_history"]]
    assert {"approaching", "zeroing", "in_contact", "retracting", "done"} <= set(states)
    engine = client.app.state.engine
    with Session(engine) as db:
        assert sequence_gaps(db, sid) == []
        assert stored_rows(db, sid) == row["last_seq"] - row["first_seq"] + 1
        logged = list(db.exec(select(EventLog).where(EventLog.treatment_id == sid)))
        kinds = {e.kind for e in logged}
        assert {"session.plan_requested", "session.confirmed", "session.state"} <= kinds
        # every entry of the session's run is on the robot clock of its telemetry
        run = [e for e in logged if e.kind not in ("session.created", "session.changed")]
        assert all(isinstance(e.payload.get("t_s"), float) for e in run), [
            e.kind for e in run if not isinstance(e.payload.get("t_s"), float)
        ]
        assert verify_chain(db).ok
    again = client.post(f"/api/v1/sessions/{sid}/plan", headers=op)
    assert again.status_code == 409 and "ended" in again.json()["detail"]
    _ok(client.delete("/api/v1/control/lock", headers=op))


def test_motion_commands_are_refused_to_reviewers_and_integrations(client, users, prepared):
    made = _ok(
        client.post(
            "/api/v1/sessions",
            json={"subject_id": prepared["subject"]},
            headers=users["integration"],
        ),
        201,
    )
    for role in ("reviewer", "integration"):
        for path in (
            f"/api/v1/sessions/{made['id']}/plan",
            f"/api/v1/sessions/{made['id']}/confirm",
            "/api/v1/control/lock",
            "/api/v1/control/stop",
            "/api/v1/calibrations/single-sample",
        ):
            response = client.post(path, json={"plan_id": 1}, headers=users[role])
            assert response.status_code == 403, (role, path, response.text)


def test_digitizing_an_unknown_point_is_422_and_names_the_allowed_ones(client, users):
    response = client.post(
        "/api/v1/registrations/digitize", json={"point": "chin"}, headers=users["operator"]
    )
    assert response.status_code == 422 and "nasion" in response.text
    refused = client.post(
        "/api/v1/registrations/digitize", json={"point": "nasion"}, headers=users["reviewer"]
    )
    assert refused.status_code == 403


def test_unknown_records_are_404_and_incomplete_sessions_say_what_is_missing(client, users):
    op = users["operator"]
    assert client.get("/api/v1/sessions/9999", headers=op).status_code == 404
    missing = client.post("/api/v1/sessions", json={"subject_id": 1, "target_id": 4242}, headers=op)
    assert missing.status_code == 404 and "4242" in missing.json()["detail"]
    bare = _ok(client.post("/api/v1/sessions", json={"subject_id": 1}, headers=op), 201)
    _ok(client.post("/api/v1/control/lock", headers=op))
    refused = client.post(f"/api/v1/sessions/{bare['id']}/plan", headers=op)
    assert refused.status_code == 409
    assert "calibration_id, registration_id, target_id" in refused.json()["detail"]
    not_active = client.post(f"/api/v1/sessions/{bare['id']}/hold", headers=op)
    assert not_active.status_code == 409 and "not on the robot" in not_active.json()["detail"]
    _ok(client.delete("/api/v1/control/lock", headers=op))
