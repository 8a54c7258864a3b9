"""Property-based fuzzing of the whole REST API from its own OpenAPI schema (issue 8 item 2).

Schemathesis generates requests for every operation of ``/openapi.json``, valid ones and
ones that break the schema (wrong types, NaN-like strings, huge and negative numbers,
missing fields), and sends them as the administrator to a real console (``coilpilot
serve`` on the twin, bench.console.ConsoleProcess). Every answer must be one of:

* a success, or
* a 4xx whose JSON body has a ``detail`` saying what was wrong (a string, or FastAPI's list
  of ``{"loc", "msg"}`` validation errors), never an empty or HTML error page.

No answer may be a 5xx, and after the whole run the server must still be healthy with its
worker beating and no traceback in its log. The credential is renewed when a generated
request revoked it (``POST /auth/logout``, ``DELETE /tokens/{id}``).
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error

from bench.console import ConsoleProcess
from server.app import create_app
from server.settings import load_settings

ADMIN_PASSWORD = "the fuzzed console's admin password"


class _Admin:
    """The administrator's credential for the generated requests: an API token, minted
    again with a separate login token when a generated request revoked it (``POST
    /auth/logout``, ``DELETE /tokens/{id}``). Logging in again is the last resort: the
    generated logins with wrong passwords throttle this address (429, Retry-After)."""

    def __init__(self, url: str) -> None:
        self._url = url
        self._login = ""
        self.header: dict[str, str] = {}
        self.renew()

    def _log_in(self) -> None:
        for _ in range(3):
            answer = httpx.post(
                f"{self._url}/api/v1/auth/login",
                json={"name": "admin", "password": ADMIN_PASSWORD},
                timeout=10.0,
                trust_env=False,
            )
            if answer.status_code != 429:
                break
            time.sleep(float(answer.headers.get("Retry-After", "10")) + 0.5)
        answer.raise_for_status()
        self._login = answer.json()["token"]

    def _mint(self) -> httpx.Response:
        me = httpx.get(
            f"{self._url}/api/v1/auth/me",
            headers={"Authorization": f"Bearer {self._login}"},
            timeout=10.0,
            trust_env=False,
        )
        return httpx.post(
            f"{self._url}/api/v1/tokens",
            json={"user_id": me.json().get("id", 1) if me.status_code == 200 else 1,
                  "name": f"fuzzing-{time.monotonic_ns()}"},
            headers={"Authorization": f"Bearer {self._login}"},
            timeout=10.0,
            trust_env=False,
        )  # fmt: skip

    def renew(self) -> None:
        minted = self._mint() if self._login else None
        if minted is None or minted.status_code != 201:
            self._log_in()
            minted = self._mint()
        minted.raise_for_status()
        self.header = {"Authorization": f"Bearer {minted.json()['secret']}"}

    def valid(self) -> bool:
        return (
            httpx.get(
                f"{self._url}/api/v1/auth/me", headers=self.header, timeout=10.0, trust_env=False
            ).status_code
            == 200
        )


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ConsoleProcess]:
    process = ConsoleProcess(tmp_path_factory.mktemp("fuzz"), admin_password=ADMIN_PASSWORD)
    process.start()
    try:
        yield process
    finally:
        process.stop()


@pytest.fixture(scope="module")
def admin(served: ConsoleProcess) -> _Admin:
    return _Admin(served.url)


def _openapi() -> dict[str, Any]:
    """The console's schema, from the app itself (nothing started: no lifespan runs)."""
    return create_app(load_settings(robot="twin", tracker="twin")).openapi()


schema = schemathesis.openapi.from_dict(_openapi())


def _has_message(status: int, body: bytes) -> str | None:
    """Why a 4xx body does not say what was wrong, or None when it does."""
    try:
        data = json.loads(body)
    except ValueError:
        return f"{status} with a body that is not JSON: {body[:200]!r}"
    detail = data.get("detail") if isinstance(data, dict) else None
    if isinstance(detail, str) and detail.strip():
        return None
    if (
        isinstance(detail, list)
        and detail
        and all(isinstance(item, dict) and str(item.get("msg", "")).strip() for item in detail)
    ):
        return None
    return f"{status} without a detail message: {body[:200]!r}"


@schema.parametrize()
@settings(
    max_examples=25,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
    database=None,
    derandomize=True,
)
def test_every_generated_request_gets_a_success_or_a_4xx_with_a_message(
    case: Any, admin: _Admin, served: ConsoleProcess
) -> None:
    response = case.call(base_url=served.url, headers=admin.header, timeout=30)
    if response.status_code == 401 and not admin.valid():
        admin.renew()  # the previous request revoked the token (logout, token delete)
        response = case.call(base_url=served.url, headers=admin.header, timeout=30)
    case.validate_response(response, checks=[not_a_server_error])
    if 400 <= response.status_code < 500:
        problem = _has_message(response.status_code, response.content)
        assert problem is None, f"{case.method} {case.formatted_path}: {problem}"


def test_after_the_fuzzing_the_console_is_healthy_and_logged_no_traceback(
    served: ConsoleProcess,
) -> None:
    # Runs after the parametrized test in this module (file order).
    health = served.health()
    assert health["status"] == "ok", health
    log = Path(served.log_file).read_text(errors="replace")
    assert "Traceback" not in log, served.log_tail(60)
