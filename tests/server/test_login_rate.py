"""Login throttling: 5 failures per minute per user name and per client address give 429 with
Retry-After and a message; the password of a refused attempt is not checked; a successful
login forgets the failures it explains; X-Forwarded-For counts only from a trusted proxy.

The routes run on a small app (the real ``/api/v1/auth`` router on a migrated SQLite file,
no worker); the limiter's clock is a test clock, so no test waits for the window.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from hypothesis import given, settings
from hypothesis import strategies as st
from sqlalchemy import Engine
from uvicorn.middleware.proxy_headers import ProxyHeadersMiddleware

from control.errors import InvalidInput
from server.api import auth as auth_api
from server.auth import LoginLimiter, LoginRateLimits, add_user
from server.db.engine import make_engine, migrate

PASSWORD = "operator's long password"
LOGIN = "/api/v1/auth/login"


class Clock:
    """A monotonic clock the test moves [s]."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture(scope="module")
def engine(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Engine]:
    url = f"sqlite:///{Path(tmp_path_factory.mktemp('login')) / 'c.db'}"
    migrate(url)
    made = make_engine(url)
    for name in ("op", "alice"):
        add_user(made, name, "operator", PASSWORD)
    yield made
    made.dispose()


@pytest.fixture
def app(engine: Engine) -> tuple[FastAPI, Clock]:
    app = FastAPI()
    app.state.engine = engine
    auth_api.include_auth_routes(app)
    clock = Clock()
    app.state.login_limiter = LoginLimiter(LoginRateLimits(), clock=clock)
    return app, clock


def _client(app: FastAPI, address: str = "192.0.2.1") -> TestClient:
    return TestClient(app, client=(address, 40000))


def _login(client: TestClient, name: str, password: str, **headers: str) -> tuple[int, dict]:
    response = client.post(LOGIN, json={"name": name, "password": password}, headers=headers)
    return response.status_code, {"body": response.json(), "headers": response.headers}


def test_five_wrong_passwords_then_429_even_for_the_right_one(app):
    application, _ = app
    client = _client(application)
    for _ in range(5):
        assert _login(client, "op", "wrong password!!")[0] == 401
    status, answer = _login(client, "op", PASSWORD)
    assert status == 429
    assert answer["headers"]["retry-after"] == "60"
    detail = answer["body"]["detail"]
    assert "too many failed logins for user name 'op'" in detail
    assert "5 in the last 60 s" in detail and "try again in 60 s" in detail


def test_the_lock_ends_when_the_failures_leave_the_window(app):
    application, clock = app
    client = _client(application)
    for _ in range(5):
        _login(client, "op", "wrong password!!")
        clock.now += 1.0
    clock.now += 54.0  # the first failure was 59 s ago
    status, answer = _login(client, "op", PASSWORD)
    assert status == 429 and answer["headers"]["retry-after"] == "1"
    clock.now += 1.0
    assert _login(client, "op", PASSWORD)[0] == 200


def test_a_refused_attempt_is_not_checked_and_does_not_extend_the_lock(app, monkeypatch):
    application, clock = app
    checked = []
    real_login = auth_api.login

    def counting_login(engine, name, password):
        checked.append(name)
        return real_login(engine, name, password)

    monkeypatch.setattr(auth_api, "login", counting_login)
    client = _client(application)
    for _ in range(5):
        _login(client, "op", "wrong password!!")
    for _ in range(20):
        clock.now += 2.0
        assert _login(client, "op", PASSWORD)[0] == 429
    assert len(checked) == 5
    clock.now += 20.0  # 60 s after the failures, however often it was retried
    assert _login(client, "op", PASSWORD)[0] == 200


def test_a_successful_login_forgets_the_user_names_failures(app):
    application, _ = app
    client = _client(application)
    for _ in range(4):
        assert _login(client, "op", "wrong password!!")[0] == 401
    assert _login(client, "op", PASSWORD)[0] == 200
    for _ in range(4):
        assert _login(client, "op", "wrong password!!")[0] == 401
    assert _login(client, "op", PASSWORD)[0] == 200


def test_failures_on_many_names_lock_the_address_not_other_addresses(app):
    application, _ = app
    sprayer = _client(application, "192.0.2.66")
    for name in ("root", "admin", "op", "bob", "eve"):
        assert _login(sprayer, name, "guessed password")[0] == 401
    status, answer = _login(sprayer, "alice", PASSWORD)
    assert status == 429
    assert "from address 192.0.2.66" in answer["body"]["detail"]
    assert _login(_client(application, "192.0.2.7"), "alice", PASSWORD)[0] == 200


def test_logging_into_ones_own_account_does_not_clear_failures_on_other_names(app):
    application, _ = app
    attacker = _client(application, "192.0.2.66")
    for name in ("root", "bob", "eve", "admin"):
        assert _login(attacker, name, "guessed password")[0] == 401
    assert _login(attacker, "alice", PASSWORD)[0] == 200
    assert _login(attacker, "mallory", "guessed password")[0] == 401
    assert _login(attacker, "alice", PASSWORD)[0] == 429


def test_a_locked_user_name_is_locked_from_every_address(app):
    application, _ = app
    for index in range(5):
        client = _client(application, f"192.0.2.{10 + index}")
        assert _login(client, "op", "wrong password!!")[0] == 401
    status, answer = _login(_client(application, "198.51.100.1"), "OP", PASSWORD)
    assert status == 429
    assert "for user name 'OP'" in answer["body"]["detail"]


def test_x_forwarded_for_counts_only_from_the_trusted_proxy(app):
    application, _ = app
    behind = ProxyHeadersMiddleware(application, trusted_hosts="10.9.9.9")
    proxy = TestClient(behind, client=("10.9.9.9", 40000))
    for name in ("root", "bob", "eve", "admin", "mallory"):
        _login(proxy, name, "guessed password", **{"X-Forwarded-For": "203.0.113.7"})
    assert _login(proxy, "alice", PASSWORD, **{"X-Forwarded-For": "203.0.113.7"})[0] == 429
    assert _login(proxy, "alice", PASSWORD, **{"X-Forwarded-For": "203.0.113.8"})[0] == 200
    # A client that is not the proxy cannot pick a fresh address for each guess.
    direct = TestClient(behind, client=("192.0.2.99", 40000))
    for index, name in enumerate(("root", "bob", "eve", "admin", "mallory")):
        forged = {"X-Forwarded-For": f"203.0.113.{100 + index}"}
        assert _login(direct, name, "guessed password", **forged)[0] == 401
    status, answer = _login(direct, "alice", PASSWORD, **{"X-Forwarded-For": "203.0.113.200"})
    assert status == 429 and "from address 192.0.2.99" in answer["body"]["detail"]


def test_a_refused_or_failed_login_is_logged_without_its_password(app, caplog):
    application, _ = app
    client = _client(application)
    secret = "a wrong but secret password"
    with caplog.at_level(logging.DEBUG):
        for _ in range(6):
            _login(client, "op", secret)
    lines = [r.getMessage() for r in caplog.records if r.name.startswith("server")]
    assert sum("failed login for 'op' from 192.0.2.1" in line for line in lines) == 5
    assert sum("login refused for 'op'" in line for line in lines) == 1
    assert not any(secret in r.getMessage() for r in caplog.records)


def test_the_limiter_remembers_a_bounded_number_of_keys():
    clock = Clock()
    limiter = LoginLimiter(LoginRateLimits(max_tracked=20), clock=clock)
    for index in range(1000):
        limiter.failed(f"name{index}", f"10.0.{index // 250}.{index % 250}")
        clock.now += 0.01
    assert limiter.tracked() <= 20


@pytest.mark.parametrize(
    "limits",
    [
        {"max_failures": 0},
        {"max_failures": True},
        {"window_s": float("nan")},
        {"window_s": 0.5},
        {"max_tracked": 1},
    ],
)
def test_bad_limits_are_refused_with_the_rule(limits):
    with pytest.raises(InvalidInput, match="must be"):
        LoginRateLimits(**limits)


operations = st.lists(
    st.tuples(
        st.sampled_from(["fail", "succeed", "check"]),
        st.sampled_from(["op", "Op", "alice", "bob"]),
        st.sampled_from(["a1", "a2", "a3"]),
        st.floats(min_value=0.0, max_value=30.0),
    ),
    max_size=60,
)


@settings(max_examples=200, deadline=None)
@given(steps=operations)
def test_refusals_match_a_reference_count_of_the_window(steps):
    limits = LoginRateLimits(max_failures=3, window_s=40.0)
    clock = Clock()
    limiter = LoginLimiter(limits, clock=clock)
    by_name: list[tuple[float, str]] = []  # (time, name key)
    by_address: list[tuple[float, str, str]] = []  # (time, name key, address)
    for action, name, address, advance in steps:
        clock.now += advance
        key = name.casefold()
        if action == "fail":
            limiter.failed(name, address)
            by_name.append((clock.now, key))
            by_address.append((clock.now, key, address))
        elif action == "succeed":
            limiter.succeeded(name, address)
            by_name = [f for f in by_name if f[1] != key]
            by_address = [f for f in by_address if (f[1], f[2]) != (key, address)]
        else:
            horizon = clock.now - limits.window_s
            counts = (
                sorted(t for t, n in by_name if n == key and t > horizon),
                sorted(t for t, _, a in by_address if a == address and t > horizon),
            )
            blocked = [times for times in counts if len(times) >= limits.max_failures]
            refusal = limiter.check(name, address)
            assert (refusal is not None) == bool(blocked)
            if refusal is not None:
                oldest = blocked[0][-limits.max_failures]
                expected = max(1, math.ceil(oldest + limits.window_s - clock.now))
                assert refusal.retry_after_s == expected
