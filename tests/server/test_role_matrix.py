"""The role x endpoint matrix: every endpoint of the OpenAPI schema is in the policy below,
every role gets exactly what the policy says (403 otherwise, with the roles allowed), nothing
but health, login and a one-time download link (its ticket is the credential) answers
without a token, and no endpoint that moves the robot, changes a
calibration or touches the control lock is open to the integration or reviewer roles.

Requests carry ids that do not exist (999999) and empty bodies, so an allowed role gets 404 or
422 and nothing changes; a forbidden one gets 403 before its body is even read.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from support.net import free_port

from control.tentwenty import ALIASES, TEN_TWENTY_NAMES
from server.app import create_app
from server.settings import load_settings

ADMIN_PASSWORD = "the admin's long password"
ALL = frozenset({"admin", "operator", "reviewer", "integration"})
CLINICAL = frozenset({"admin", "operator"})
WRITERS = frozenset({"admin", "operator", "integration"})
ADMIN = frozenset({"admin"})
PUBLIC = frozenset({"public"})
TICKET = frozenset({"ticket"})
"""No bearer token: a one-time download ticket is the credential (every request without one,
from any role, is a 401)."""

POLICY: dict[str, frozenset[str]] = {
    "GET /api/v1/health": PUBLIC,
    "POST /api/v1/auth/login": PUBLIC,
    "GET /api/v1/auth/me": ALL,
    "POST /api/v1/auth/logout": ALL,
    "GET /api/v1/users": ADMIN,
    "POST /api/v1/users": ADMIN,
    "POST /api/v1/users/{user_id}/disable": ADMIN,
    "POST /api/v1/users/{user_id}/enable": ADMIN,
    "GET /api/v1/tokens": ADMIN,
    "POST /api/v1/tokens": ADMIN,
    "DELETE /api/v1/tokens/{token_id}": ADMIN,
    "GET /api/v1/audit": ADMIN,
    "GET /api/v1/audit/verify": ADMIN,
    "POST /api/v1/subjects": WRITERS,
    "GET /api/v1/subjects": ALL,
    "GET /api/v1/subjects/{subject_id}": ALL,
    "PATCH /api/v1/subjects/{subject_id}": CLINICAL,
    "POST /api/v1/calibrations/single-sample": CLINICAL,
    "POST /api/v1/calibrations/multi-pose": CLINICAL,
    "GET /api/v1/calibrations/runs/{run_id}": ALL,
    "POST /api/v1/calibrations/imported": CLINICAL,
    "POST /api/v1/calibrations/{calibration_id}/accept": CLINICAL,
    "POST /api/v1/calibrations/{calibration_id}/reject": CLINICAL,
    "GET /api/v1/calibrations": ALL,
    "GET /api/v1/calibrations/{calibration_id}": ALL,
    "POST /api/v1/registrations": CLINICAL,
    "GET /api/v1/registrations": ALL,
    "POST /api/v1/registrations/digitize": CLINICAL,
    "GET /api/v1/registrations/{registration_id}": ALL,
    "POST /api/v1/targets": WRITERS,
    "GET /api/v1/targets": ALL,
    "POST /api/v1/targets/{target_id}/confirm": CLINICAL,
    "GET /api/v1/targets/{target_id}": ALL,
    "POST /api/v1/sessions": WRITERS,
    "GET /api/v1/sessions": ALL,
    "PATCH /api/v1/sessions/{session_id}": CLINICAL,
    "GET /api/v1/sessions/{session_id}": ALL,
    "GET /api/v1/control": ALL,
    "GET /api/v1/robot": ALL,
    "GET /api/v1/tracker": ALL,
    "GET /api/v1/safety/limits": ALL,
    "GET /api/v1/sessions/{session_id}/telemetry": ALL,
    "GET /api/v1/sessions/{session_id}/overview": ALL,
    "GET /api/v1/sessions/{session_id}/report": ALL,
    "GET /api/v1/sessions/{session_id}/events": ALL,
    "GET /api/v1/sessions/{session_id}/export/bids": ALL,
    "POST /api/v1/view/keys": ALL,
    "POST /api/v1/sessions/{session_id}/export/tickets": ALL,
    "GET /api/v1/sessions/{session_id}/export/download": TICKET,
    "GET /api/v1/ten-twenty": ALL,
}
LOGOUT = "POST /api/v1/auth/logout"
MOTION = {
    "POST /api/v1/sessions/{session_id}/" + command
    for command in (
        "plan",
        "confirm",
        "hold",
        "resume",
        "retract",
        "finish",
        "cancel",
        "reset",
        "stop",
        "abort",
    )
} | {
    "POST /api/v1/control/lock",
    "DELETE /api/v1/control/lock",
    "POST /api/v1/control/heartbeat",
    "POST /api/v1/control/stop",
}
"""Endpoints that move or stop the robot or hold control: operators and admins only."""
POLICY.update(dict.fromkeys(MOTION, CLINICAL))


@pytest.fixture(scope="module")
def console(tmp_path_factory: pytest.TempPathFactory):
    settings = load_settings(
        robot="twin",
        data_dir=Path(tmp_path_factory.mktemp("console")),
        viser_port=free_port(),
        admin_password=ADMIN_PASSWORD,
    )
    with TestClient(create_app(settings)) as client:
        admin_token = client.post(
            "/api/v1/auth/login", json={"name": "admin", "password": ADMIN_PASSWORD}
        ).json()["token"]
        headers = {"admin": {"Authorization": f"Bearer {admin_token}"}}
        for role in ("operator", "reviewer", "integration"):
            password = f"{role} password long"
            made = client.post(
                "/api/v1/users",
                json={"name": role, "role": role, "password": password},
                headers=headers["admin"],
            )
            assert made.status_code == 201, made.text
            token = client.post(
                "/api/v1/auth/login", json={"name": role, "password": password}
            ).json()["token"]
            headers[role] = {"Authorization": f"Bearer {token}"}
        yield client, headers


def _endpoints(client: TestClient) -> list[str]:
    return [
        f"{method.upper()} {path}"
        for path, operations in client.app.openapi()["paths"].items()
        for method in operations
    ]


def _call(client: TestClient, endpoint: str, headers: dict[str, str] | None):
    method, path = endpoint.split(" ", 1)
    url = path
    for name in ("user_id", "token_id", "subject_id", "calibration_id", "run_id"):
        url = url.replace("{" + name + "}", "999999")
    for name in ("registration_id", "target_id", "session_id"):
        url = url.replace("{" + name + "}", "999999")
    body = None if method in ("GET", "DELETE") else {}
    return client.request(method, url, json=body, headers=headers or {})


def test_the_policy_names_every_endpoint_and_no_other(console):
    client, _ = console
    assert set(_endpoints(client)) == set(POLICY)


def test_no_motion_endpoint_is_open_to_the_integration_or_reviewer_role():
    for endpoint in MOTION:
        assert POLICY[endpoint] == CLINICAL, endpoint
    for endpoint, roles in POLICY.items():
        if "calibrations" in endpoint and endpoint.startswith("POST"):
            assert "integration" not in roles and "reviewer" not in roles, endpoint


def test_every_role_gets_exactly_what_the_policy_allows(console):
    client, headers = console
    problems = []
    # Logging out revokes the token the request carries: last, so the others still have one.
    for endpoint in sorted(POLICY, key=lambda e: (e == LOGOUT, e)):
        allowed = POLICY[endpoint]
        anonymous = _call(client, endpoint, None)
        if allowed == PUBLIC:
            if anonymous.status_code in (401, 403):
                problems.append(f"{endpoint}: public but {anonymous.status_code}")
            continue
        if allowed == TICKET:
            for role, role_headers in [("anonymous", None), *headers.items()]:
                code = _call(client, endpoint, role_headers).status_code
                if code != 401:
                    problems.append(f"{endpoint}: {role} without a ticket got {code}, not 401")
            continue
        if anonymous.status_code != 401:
            problems.append(f"{endpoint}: no token gave {anonymous.status_code}, not 401")
        for role, role_headers in headers.items():
            response = _call(client, endpoint, role_headers)
            if role in allowed and response.status_code in (401, 403):
                problems.append(f"{endpoint}: {role} refused ({response.status_code})")
            if role not in allowed:
                if response.status_code != 403:
                    problems.append(f"{endpoint}: {role} got {response.status_code}, not 403")
                elif "allowed:" not in response.json()["detail"]:
                    problems.append(f"{endpoint}: 403 without the roles allowed")
            if response.status_code >= 500:
                problems.append(f"{endpoint}: {role} got a server error {response.text}")
    assert problems == []


def test_logging_out_revokes_the_token(console):
    client, _ = console
    admin = client.post(
        "/api/v1/auth/login", json={"name": "admin", "password": ADMIN_PASSWORD}
    ).json()["token"]
    password = "someone's long password"
    made = client.post(
        "/api/v1/users",
        json={"name": "leaver", "role": "reviewer", "password": password},
        headers={"Authorization": f"Bearer {admin}"},
    )
    assert made.status_code == 201, made.text
    token = client.post("/api/v1/auth/login", json={"name": "leaver", "password": password})
    mine = {"Authorization": f"Bearer {token.json()['token']}"}
    assert client.get("/api/v1/auth/me", headers=mine).status_code == 200
    assert client.post("/api/v1/auth/logout", headers=mine).json()["revoked"]
    refused = client.get("/api/v1/auth/me", headers=mine)
    assert refused.status_code == 401 and "revoked" in refused.json()["detail"]
    unknown = client.get("/api/v1/auth/me", headers={"Authorization": "Bearer cp_nothing"})
    assert unknown.status_code == 401 and "not known" in unknown.json()["detail"]


def test_the_ten_twenty_endpoint_lists_control_tentwenty_s_names_in_its_order(console):
    client, _ = console  # the matrix test logged every role out
    admin = client.post(
        "/api/v1/auth/login", json={"name": "admin", "password": ADMIN_PASSWORD}
    ).json()["token"]
    body = client.get("/api/v1/ten-twenty", headers={"Authorization": f"Bearer {admin}"}).json()
    assert [p["name"] for p in body["positions"]] == list(TEN_TWENTY_NAMES)
    assert body["aliases"] == dict(ALIASES) and body["default"] == "F3"
    for position in body["positions"]:
        assert position["what"] and position["construction"], position
    f3 = next(p for p in body["positions"] if p["name"] == "F3")
    assert f3["construction"].startswith("midway between F7 and Fz")
