"""Users and API tokens over the REST API (TestClient on the real app, SQLite file, worker on
the twin): only administrators manage them, secrets are shown once, revoking or disabling
takes effect at once, and every refusal says why."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from support.net import free_port

from server.app import create_app
from server.settings import load_settings

ADMIN_PASSWORD = "the admin's long password"


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory):
    data = tmp_path_factory.mktemp("console")
    settings = load_settings(
        robot="twin", data_dir=Path(data), viser_port=free_port(), admin_password=ADMIN_PASSWORD
    )
    with TestClient(create_app(settings)) as test_client:
        yield test_client


def _login(client: TestClient, name: str, password: str) -> dict[str, str]:
    response = client.post("/api/v1/auth/login", json={"name": name, "password": password})
    assert response.status_code == 200, response.text
    return {"Authorization": f"Bearer {response.json()['token']}"}


@pytest.fixture(scope="module")
def admin(client: TestClient) -> dict[str, str]:
    return _login(client, "admin", ADMIN_PASSWORD)


def test_an_admin_creates_users_and_an_operator_may_not(client, admin):
    made = client.post(
        "/api/v1/users",
        json={"name": "op1", "role": "operator", "password": "operator password 1"},
        headers=admin,
    )
    assert made.status_code == 201 and made.json()["role"] == "operator"
    operator = _login(client, "op1", "operator password 1")
    refused = client.get("/api/v1/users", headers=operator)
    assert refused.status_code == 403 and "allowed: admin" in refused.json()["detail"]
    names = [u["name"] for u in client.get("/api/v1/users", headers=admin).json()]
    assert names[:2] == ["admin", "op1"]
    assert all(
        "password" not in key
        for u in client.get("/api/v1/users", headers=admin).json()
        for key in u
    )


@pytest.mark.parametrize(
    ("body", "code", "match"),
    [
        ({"name": "weak", "role": "operator", "password": "short"}, 400, "at least 12"),
        ({"name": "bad name!", "role": "operator", "password": "long enough here"}, 400, "letters"),
        (
            {"name": "x", "role": "superuser", "password": "long enough here"},
            422,
            "invalid request",
        ),
    ],
)
def test_bad_users_are_refused_with_the_rule(client, admin, body, code, match):
    response = client.post("/api/v1/users", json=body, headers=admin)
    assert response.status_code == code
    assert match in response.text


def test_a_taken_name_is_refused(client, admin):
    body = {"name": "twice", "role": "reviewer", "password": "a long password 2"}
    assert client.post("/api/v1/users", json=body, headers=admin).status_code == 201
    again = client.post("/api/v1/users", json=body, headers=admin)
    assert again.status_code == 400 and "exists already" in again.json()["detail"]


def test_an_api_token_is_shown_once_works_and_stops_when_revoked(client, admin):
    integ = client.post(
        "/api/v1/users",
        json={"name": "ris", "role": "integration", "password": "integration pass 1"},
        headers=admin,
    ).json()
    made = client.post(
        "/api/v1/tokens", json={"user_id": integ["id"], "name": "hospital"}, headers=admin
    )
    assert made.status_code == 201
    secret = made.json()["secret"]
    bearer = {"Authorization": f"Bearer {secret}"}
    assert client.get("/api/v1/auth/me", headers=bearer).json()["role"] == "integration"
    listed = client.get("/api/v1/tokens", headers=admin).text
    assert secret not in listed and "token_hash" not in listed
    again = client.post(
        "/api/v1/tokens", json={"user_id": integ["id"], "name": "hospital"}, headers=admin
    )
    assert again.status_code == 400 and "already" in again.json()["detail"]
    assert client.delete(f"/api/v1/tokens/{made.json()['id']}", headers=admin).json()["revoked"]
    assert client.get("/api/v1/auth/me", headers=bearer).status_code == 401
    assert client.delete("/api/v1/tokens/99999", headers=admin).status_code == 404


def test_disabling_a_user_refuses_their_login_and_tokens_at_once(client, admin):
    user = client.post(
        "/api/v1/users",
        json={"name": "rev1", "role": "reviewer", "password": "reviewer password"},
        headers=admin,
    ).json()
    bearer = _login(client, "rev1", "reviewer password")
    assert client.post(f"/api/v1/users/{user['id']}/disable", headers=admin).json()["disabled"]
    assert client.get("/api/v1/auth/me", headers=bearer).status_code == 401
    login = client.post(
        "/api/v1/auth/login", json={"name": "rev1", "password": "reviewer password"}
    )
    assert login.status_code == 401
    client.post(f"/api/v1/users/{user['id']}/enable", headers=admin)
    _login(client, "rev1", "reviewer password")


def test_an_admin_cannot_disable_themselves(client, admin):
    me = client.get("/api/v1/auth/me", headers=admin).json()
    response = client.post(f"/api/v1/users/{me['id']}/disable", headers=admin)
    assert response.status_code == 400 and "cannot disable themselves" in response.json()["detail"]


PUBLIC = {"/api/v1/health", "/api/v1/auth/login", "/openapi.json", "/docs", "/redoc",
          "/docs/oauth2-redirect"}  # fmt: skip


def test_every_route_but_health_login_and_the_docs_needs_a_token(client):
    """Walks the OpenAPI schema, so an endpoint added later without authentication fails."""
    checked = 0
    for path, operations in client.get("/openapi.json").json()["paths"].items():
        if path in PUBLIC:
            continue
        concrete = re.sub(r"\{[^}]+\}", "1", path)  # every path parameter
        for method in operations:
            response = client.request(method.upper(), concrete, json={})
            assert response.status_code == 401, (method, path, response.status_code)
            checked += 1
    assert checked >= 8


def test_the_audit_log_lists_newest_first_and_its_chain_verifies(client, admin):
    for code in ("AUD-1", "AUD-2"):  # each is logged
        made = client.post("/api/v1/subjects", json={"code": code}, headers=admin)
        assert made.status_code == 201, made.text
    entries = client.get("/api/v1/audit", params={"limit": 5}, headers=admin)
    assert entries.status_code == 200, entries.text
    ids = [entry["id"] for entry in entries.json()]
    assert ids == sorted(ids, reverse=True) and len(ids) >= 2
    older = client.get("/api/v1/audit", params={"before_id": ids[0]}, headers=admin).json()
    assert all(entry["id"] < ids[0] for entry in older)
    verdict = client.get("/api/v1/audit/verify", headers=admin).json()
    assert verdict["ok"] and verdict["rows"] >= len(ids) and len(verdict["head_hash"]) == 64
