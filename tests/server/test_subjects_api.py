"""Subjects over the REST API: pseudonymous codes only, measurements in metres within range,
roles enforced (integration may create, reviewer may only read), every change in the
hash-chained event log with its user."""

from __future__ import annotations

import pytest
from sqlmodel import Session, select
from support import apps

from server.db.events import verify_chain
from server.db.models import EventLog


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory):
    yield from apps.console(tmp_path_factory)


@pytest.fixture(scope="module")
def users(client):
    return apps.users(
        client,
        {
            "operator": ("op", "operator"),
            "reviewer": ("rev", "reviewer"),
            "integration": ("ris", "integration"),
        },
    )


def test_an_operator_registers_a_subject_and_everyone_reads_it(client, users):
    made = client.post(
        "/api/v1/subjects",
        json={"code": "S-0001", "head_measurements": {"nasion_inion_m": 0.36}},
        headers=users["operator"],
    )
    assert made.status_code == 201, made.text
    subject = made.json()
    for role in ("admin", "operator", "reviewer", "integration"):
        got = client.get(f"/api/v1/subjects/{subject['id']}", headers=users[role])
        assert got.status_code == 200 and got.json()["code"] == "S-0001"
    listed = client.get("/api/v1/subjects?code_prefix=S-00", headers=users["reviewer"]).json()
    assert [s["code"] for s in listed] == ["S-0001"]


def test_roles_decide_who_writes(client, users):
    ris = client.post("/api/v1/subjects", json={"code": "R-1"}, headers=users["integration"])
    assert ris.status_code == 201
    reviewer = client.post("/api/v1/subjects", json={"code": "R-2"}, headers=users["reviewer"])
    assert reviewer.status_code == 403 and "allowed" in reviewer.json()["detail"]
    patch = client.patch(
        f"/api/v1/subjects/{ris.json()['id']}", json={"notes": "x"}, headers=users["integration"]
    )
    assert patch.status_code == 403


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"code": "Jane Doe"}, "body.code"),
        ({"code": ""}, "body.code"),
        ({"code": "S-9", "head_measurements": {"nasion_inion_m": 36.0}}, "body.head_measurements"),
        ({"code": "S-9", "head_measurements": {"nasion_inion": 0.36}}, "body.head_measurements"),
        ({"code": "S-9", "head_measurements": {"nasion_inion_m": float("nan")}}, None),
    ],
)
def test_bad_subjects_are_refused_naming_the_field(client, users, body, field):
    import json

    response = client.post(
        "/api/v1/subjects",
        content=json.dumps(body),  # NaN as the JSON literal a sloppy client would send
        headers={**users["operator"], "content-type": "application/json"},
    )
    assert response.status_code == 422
    if field is not None:
        assert field in [p["field"] for p in response.json()["problems"]]


def test_a_taken_code_is_refused_and_nothing_half_written(client, users):
    first = client.post("/api/v1/subjects", json={"code": "DUP"}, headers=users["operator"])
    assert first.status_code == 201
    again = client.post("/api/v1/subjects", json={"code": "DUP"}, headers=users["operator"])
    assert again.status_code == 400 and "exists already" in again.json()["detail"]
    codes = [s["code"] for s in client.get("/api/v1/subjects", headers=users["admin"]).json()]
    assert codes.count("DUP") == 1


def test_changes_are_in_the_event_log_with_the_user_and_the_chain_holds(client, users):
    made = client.post("/api/v1/subjects", json={"code": "LOG-1"}, headers=users["operator"])
    changed = client.patch(
        f"/api/v1/subjects/{made.json()['id']}",
        json={"head_measurements": {"circumference_m": 0.57}},
        headers=users["admin"],
    )
    assert changed.json()["head_measurements"] == {"circumference_m": 0.57}
    missing = client.patch("/api/v1/subjects/9999", json={"notes": "x"}, headers=users["admin"])
    assert missing.status_code == 404
    with Session(client.app.state.engine) as db:
        kinds = [(e.kind, e.user_id) for e in db.exec(select(EventLog).order_by(EventLog.id))]
        assert ("subject.changed", 1) in kinds
        assert verify_chain(db).ok
