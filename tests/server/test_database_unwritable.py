"""The console while its database cannot be written (another program holds SQLite's write
lock; a full disk fails the same writes): reads and STOP still work, a write is refused with
a 503 that says why, and nothing is half stored. TestClient on the real app (worker on the
twin), a real SQLite file, the lock held by a real second connection; the busy timeout is
lowered to 0.2 s so that a refused write does not wait the production 10 s."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlmodel import Session, select
from support.db import write_locked
from support.net import free_port

from server.app import create_app
from server.auth import authenticate
from server.db import engine as db_engine
from server.db.events import verify_chain
from server.db.models import ApiToken, EventLog, User
from server.settings import load_settings

ADMIN_PASSWORD = "the admin's long password"


@pytest.fixture(scope="module")
def console(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[TestClient, Path]]:
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(db_engine, "SQLITE_BUSY_TIMEOUT_MS", 200)
        data = Path(tmp_path_factory.mktemp("console"))
        settings = load_settings(
            robot="twin", data_dir=data, viser_port=free_port(), admin_password=ADMIN_PASSWORD
        )
        with TestClient(create_app(settings)) as client:
            yield client, data / "coilpilot.db"


def _login(client: TestClient) -> dict[str, str]:
    response = client.post("/api/v1/auth/login", json={"name": "admin", "password": ADMIN_PASSWORD})
    assert response.status_code == 200, response.text
    return {"Authorization": f"Bearer {response.json()['token']}"}


def test_reads_and_stop_work_and_a_write_is_a_503_saying_why(console) -> None:
    client, database = console
    admin = _login(client)
    with write_locked(database):
        me = client.get("/api/v1/auth/me", headers=admin)
        assert me.status_code == 200 and me.json()["name"] == "admin"
        stop = client.post("/api/v1/control/stop", headers=admin)
        assert stop.status_code == 200, stop.text
        refused = client.post(
            "/api/v1/users",
            json={"name": "op9", "role": "operator", "password": "operator password 9"},
            headers=admin,
        )
        assert refused.status_code == 503, refused.text
        detail = refused.json()["detail"]
        assert "database refused this request" in detail and "locked" in detail, detail
    users = [u["name"] for u in client.get("/api/v1/users", headers=admin).json()]
    assert "op9" not in users  # nothing half stored
    made = client.post(
        "/api/v1/users",
        json={"name": "op9", "role": "operator", "password": "operator password 9"},
        headers=admin,
    )
    assert made.status_code == 201, made.text  # and the same request works once it can


def test_a_tokens_last_use_is_stored_at_most_once_a_minute(console) -> None:
    client, _ = console
    admin = _login(client)
    engine = client.app.state.engine  # type: ignore[attr-defined]
    secret = admin["Authorization"].removeprefix("Bearer ")

    def last_used() -> object:
        with Session(engine) as db:
            rows = db.exec(select(ApiToken).join(User).where(User.name == "admin")).all()
            return max(row.last_used_at for row in rows if row.last_used_at is not None)

    assert client.get("/api/v1/auth/me", headers=admin).status_code == 200
    first = last_used()
    for _ in range(5):
        assert authenticate(engine, secret) is not None
    assert last_used() == first


def test_a_stop_the_database_refused_reaches_the_audit_log_once_it_can(console) -> None:
    client, database = console
    admin = _login(client)
    engine = client.app.state.engine  # type: ignore[attr-defined]

    def stops() -> list[EventLog]:
        with Session(db_engine.quick(engine)) as db:
            rows = db.exec(select(EventLog).where(EventLog.kind == "robot.stop_requested"))
            return list(rows.all())

    before = len(stops())
    with write_locked(database):
        started = time.monotonic()
        stop = client.post("/api/v1/control/stop", headers=admin)
        assert stop.status_code == 200, stop.text
        assert time.monotonic() - started < 1.0  # not behind the other program's lock
        time.sleep(1.2)
        assert len(stops()) == before
    deadline = time.monotonic() + 10.0
    while len(stops()) == before:  # the session event pump writes it
        assert time.monotonic() < deadline, "the refused STOP never reached the audit log"
        time.sleep(0.05)
    entry = stops()[-1]
    assert entry.payload["user"] == "admin" and entry.payload["written_late_s"] >= 1.0
    with Session(engine) as db:
        assert verify_chain(db).ok
