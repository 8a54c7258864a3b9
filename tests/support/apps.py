"""A console app on TestClient with its first admin, and users of each role logged in."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from server.app import create_app
from server.settings import load_settings
from support.net import free_port

ADMIN_PASSWORD = "the admin's long password"


def console(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    """The whole app (its lifespan starts the worker on the twin), in a new data directory."""
    settings = load_settings(
        robot="twin",
        tracker="twin",
        data_dir=Path(tmp_path_factory.mktemp("console")),
        viser_port=free_port(),
        admin_password=ADMIN_PASSWORD,
    )
    with TestClient(create_app(settings)) as client:
        yield client


def login(client: TestClient, name: str, password: str) -> dict[str, str]:
    """The Authorization header of a fresh login."""
    token = client.post("/api/v1/auth/login", json={"name": name, "password": password})
    assert token.status_code == 200, token.text
    return {"Authorization": f"Bearer {token.json()['token']}"}


def users(client: TestClient, accounts: dict[str, tuple[str, str]]) -> dict[str, dict[str, str]]:
    """Headers by key: ``admin``, then one new user per ``{key: (name, role)}``."""
    admin = login(client, "admin", ADMIN_PASSWORD)
    headers = {"admin": admin}
    for key, (name, role) in accounts.items():
        password = f"{name} password long"
        made = client.post(
            "/api/v1/users", json={"name": name, "role": role, "password": password}, headers=admin
        )
        assert made.status_code == 201, made.text
        headers[key] = login(client, name, password)
    return headers
