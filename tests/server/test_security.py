"""The security model, tested.

* Password hashing (Argon2id) and tokens (random, stored as SHA-256): what is stored never
  reveals the secret, checks are exact, and weak passwords are refused with the rule.
* On a whole console: every route (documented or not, HTTP and websocket) but health, login
  and the static client files needs a credential; stored passwords are Argon2id with RFC
  9106's parameters and the database files hold no password or token; the 3D view's cookie
  is HttpOnly, SameSite=Strict and scoped to ``/view``, and no API endpoint accepts it
  instead of the bearer token; viser and the controller worker listen on loopback only; the
  console throttles failed logins; no secret reaches the log except the first
  administrator's generated password, once, on purpose (docs/deploy.md says where).
"""

from __future__ import annotations

import hashlib
import logging
import re
import sqlite3
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from hypothesis import given, settings
from hypothesis import strategies as st
from starlette.websockets import WebSocketDisconnect
from support.net import free_port

from control.errors import InvalidInput
from server import security
from server.app import create_app
from server.settings import load_settings
from server.viewproxy import VIEW_COOKIE

passwords = st.text(min_size=security.MIN_PASSWORD_LENGTH, max_size=40).filter(str.strip)


@settings(max_examples=8, deadline=None)
@given(password=passwords, other=passwords)
def test_a_password_verifies_only_against_its_own_hash(password, other):
    stored = security.hash_password(password)
    assert password not in stored and stored.startswith("$argon2id$")
    assert security.verify_password(stored, password)
    assert security.verify_password(stored, other) == (other == password)
    assert not security.needs_rehash(stored)


@pytest.mark.parametrize("password", ["", "short", " " * 20, "elevenchars"])
def test_weak_passwords_are_refused_with_the_rule(password):
    with pytest.raises(InvalidInput, match=r"at least 12 characters|only whitespace"):
        security.hash_password(password)


def test_a_malformed_stored_hash_never_verifies():
    assert not security.verify_password("not-a-hash", "correct horse battery")


def test_tokens_are_random_and_only_their_digest_is_kept():
    tokens = [security.new_token() for _ in range(50)]
    assert len({t.secret for t in tokens}) == 50
    for token in tokens:
        assert token.secret.startswith("cp_") and len(token.secret) > 40
        assert token.digest == security.token_digest(token.secret)
        assert token.secret not in token.digest and len(token.digest) == 64
        assert token.prefix == token.secret[:8]
        assert security.same_digest(token.digest, security.token_digest(token.secret))
    assert not security.same_digest(tokens[0].digest, tokens[1].digest)


# --- the whole console -------------------------------------------------------------------

FIRST_ADMIN_LINE = "first start: created user 'admin' with password"
OPERATOR_PASSWORD = "the operator's long password"
CLIENT_LOGGERS = ("httpx", "httpcore")
"""The test's own HTTP client logs the URLs it requests (a token in ``?token=`` among them):
those records are the client's, not the console's, and are left out of the log check."""


class _Records(logging.Handler):
    """Keeps every record it sees."""

    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


@dataclass
class Console:
    client: TestClient
    data_dir: Path
    admin_password: str
    startup: list[logging.LogRecord]
    secrets: list[str]
    """Every secret made in this module (passwords, token secrets), for the log check."""


@pytest.fixture(scope="module")
def console(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Console]:
    """A real console started with no COILPILOT_ADMIN_PASSWORD: it generates one and logs it."""
    data_dir = Path(tmp_path_factory.mktemp("secure"))
    settings_ = load_settings(robot="twin", data_dir=data_dir, viser_port=free_port())
    root = logging.getLogger()
    handler, level = _Records(), root.level
    root.addHandler(handler)
    root.setLevel(logging.DEBUG)
    try:
        with TestClient(create_app(settings_)) as client:
            startup = list(handler.records)
            lines = [r for r in startup if FIRST_ADMIN_LINE in r.getMessage()]
            assert len(lines) == 1, "the first start must log the generated password once"
            password = re.search(r"with password (\S+) ", lines[0].getMessage())
            assert password is not None
            yield Console(client, data_dir, password.group(1), startup, [password.group(1)])
    finally:
        root.removeHandler(handler)
        root.setLevel(level)


def _login(console: Console, name: str, password: str) -> str:
    answer = console.client.post("/api/v1/auth/login", json={"name": name, "password": password})
    assert answer.status_code == 200, answer.text
    token = str(answer.json()["token"])
    console.secrets.append(token)
    return token


def _bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


@pytest.fixture(scope="module")
def admin_token(console: Console) -> str:
    return _login(console, "admin", console.admin_password)


@pytest.fixture(scope="module")
def operator_token(console: Console, admin_token: str) -> str:
    made = console.client.post(
        "/api/v1/users",
        json={"name": "operator1", "role": "operator", "password": OPERATOR_PASSWORD},
        headers=_bearer(admin_token),
    )
    assert made.status_code == 201, made.text
    console.secrets.append(OPERATOR_PASSWORD)
    return _login(console, "operator1", OPERATOR_PASSWORD)


@pytest.fixture(scope="module")
def api_token(console: Console, admin_token: str, operator_token: str) -> str:
    me = console.client.get("/api/v1/auth/me", headers=_bearer(operator_token)).json()
    made = console.client.post(
        "/api/v1/tokens",
        json={"user_id": me["id"], "name": "hospital-ris"},
        headers=_bearer(admin_token),
    )
    assert made.status_code == 201, made.text
    console.secrets.append(made.json()["secret"])
    return str(made.json()["secret"])


PUBLIC_HTTP = {
    "GET /api/v1/health": "load balancers and the login page",
    "POST /api/v1/auth/login": "how a token is had",
    "GET /": "the browser console's page (static, no data)",
    "GET /openapi.json": "the API's description (no data)",
    "GET /docs": "the API's documentation page (static)",
    "GET /docs/oauth2-redirect": "part of the documentation page (static)",
    "GET /redoc": "the API's documentation page (static)",
}
"""What answers without a credential, and why (the static client files under ``/`` too)."""


@dataclass(frozen=True)
class _Route:
    kind: str  # "http" or "websocket"
    method: str
    path: str


def _routes(app) -> list[_Route]:
    """Every route of the app, the included routers' ones too (FastAPI keeps those behind
    ``effective_route_contexts`` since 0.16x; older versions list them directly)."""
    found = []
    for route in app.routes:
        contexts = (
            list(route.effective_route_contexts())
            if hasattr(route, "effective_route_contexts")
            else [route]
        )
        for context in contexts:
            original = getattr(context, "original_route", context)
            path = getattr(context, "path", "") or getattr(original, "path", "")
            if type(original).__name__ == "Mount":
                continue  # the static files of web/ (public, read-only)
            if "WebSocket" in type(original).__name__:
                found.append(_Route("websocket", "WS", path))
                continue
            for method in sorted(getattr(original, "methods", None) or ()):
                if method != "HEAD":
                    found.append(_Route("http", method, path))
    return found


def _concrete(path: str) -> str:
    path = re.sub(r"\{path:path\}", "index.html", path)
    path = re.sub(r"\{key\}", "k" * 43, path)
    return re.sub(r"\{[a-z_]+\}", "999999", path)


def test_the_route_inventory_sees_the_undocumented_routes_too(console):
    listed = {f"{r.method} {r.path}" for r in _routes(console.client.app)}
    schema = console.client.app.openapi()["paths"]
    documented = {f"{m.upper()} {p}" for p, ops in schema.items() for m in ops}
    assert documented <= listed
    assert {"WS /ws/live", "GET /view", "GET /view/{path:path}", "GET /"} <= listed


def test_every_route_but_health_login_and_static_files_needs_a_credential(console):
    client = console.client
    problems = []
    for route in _routes(client.app):
        name = f"{route.method} {route.path}"
        url = _concrete(route.path)
        if route.kind == "websocket":
            try:
                with client.websocket_connect(url or "/view") as socket:
                    socket.receive()
                problems.append(f"{name}: accepted without a credential")
            except WebSocketDisconnect as closed:
                if closed.code != 1008:
                    problems.append(f"{name}: closed with {closed.code}, not 1008")
            continue
        body = None if route.method in ("GET", "DELETE") else {}
        answer = client.request(route.method, url, json=body, follow_redirects=False)
        if name in PUBLIC_HTTP:
            if answer.status_code in (401, 403):
                problems.append(f"{name}: public but {answer.status_code}")
        elif answer.status_code != 401:
            problems.append(f"{name}: {answer.status_code} without a credential, not 401")
    assert problems == []


def test_passwords_are_stored_as_argon2id_with_rfc9106_parameters(console, operator_token):
    with sqlite3.connect(console.data_dir / "coilpilot.db") as db:
        stored = dict(db.execute("SELECT name, password_hash FROM users").fetchall())
    assert set(stored) >= {"admin", "operator1"}
    salts = set()
    for name, value in stored.items():
        parts = re.fullmatch(
            r"\$argon2id\$v=19\$m=(\d+),t=(\d+),p=(\d+)\$([A-Za-z0-9+/]+)\$([A-Za-z0-9+/]+)",
            value,
        )
        assert parts is not None, f"{name}: not an Argon2id v1.3 hash"
        memory_kib, passes, lanes = (int(parts.group(i)) for i in (1, 2, 3))
        assert (memory_kib, passes, lanes) == (65536, 3, 4), name  # RFC 9106, second choice
        assert len(parts.group(4)) >= 22 and len(parts.group(5)) >= 43  # 16 B salt, 32 B hash
        salts.add(parts.group(4))
    assert len(salts) == len(stored)


def test_the_database_files_hold_no_password_and_no_token(console, api_token):
    files = sorted(console.data_dir.glob("coilpilot.db*"))
    assert files, "the console's SQLite files"
    stored = b"".join(path.read_bytes() for path in files)
    with sqlite3.connect(console.data_dir / "coilpilot.db") as db:
        dump = "\n".join(db.iterdump())
    for secret in console.secrets:
        assert secret.encode() not in stored
        assert secret not in dump
    for token in [s for s in console.secrets if s.startswith("cp_")]:
        assert hashlib.sha256(token.encode()).hexdigest() in dump  # what is kept instead


def _view_cookie(console: Console, token: str) -> str:
    answer = console.client.get(f"/view/?token={token}", follow_redirects=False)
    assert answer.status_code == 303, answer.text
    return answer.headers["set-cookie"]


def test_the_view_cookie_is_httponly_samesite_strict_and_scoped_to_the_view(
    console, operator_token
):
    cookie = _view_cookie(console, operator_token)
    attributes = [part.strip().lower() for part in cookie.split(";")]
    assert attributes[0] == f"{VIEW_COOKIE}={operator_token}".lower()
    assert "httponly" in attributes
    assert "samesite=strict" in attributes
    assert "path=/view" in attributes
    assert not any(a.startswith(("domain=", "max-age=", "expires=")) for a in attributes)


def test_no_api_endpoint_accepts_the_view_cookie_instead_of_the_bearer_token(console, admin_token):
    client = console.client
    _view_cookie(console, admin_token)
    client.cookies.clear()  # sent by hand below, on every path, as a forged request would
    riding = {"Cookie": f"{VIEW_COOKIE}={admin_token}"}
    problems = []
    for route in _routes(client.app):
        name = f"{route.method} {route.path}"
        if route.kind != "http" or name in PUBLIC_HTTP or route.path.startswith("/view"):
            continue
        body = None if route.method in ("GET", "DELETE") else {}
        answer = client.request(route.method, _concrete(route.path), json=body, headers=riding)
        if answer.status_code != 401:
            problems.append(f"{name}: {answer.status_code} with the view cookie, not 401")
    for method in ("POST", "PUT", "PATCH", "DELETE"):
        answer = client.request(method, "/view/", headers=riding)
        if answer.status_code != 405:
            problems.append(f"{method} /view/: {answer.status_code} with the cookie, not 405")
    assert problems == []


def _listening(pid: int | str) -> list[tuple[str, str, int]]:
    """(protocol, local address, port) of every listening TCP and bound UDP socket of a
    process, from /proc (no other tool needed)."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = fd.readlink().as_posix()
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = []
    for table in ("tcp", "tcp6", "udp", "udp6"):
        lines = Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]
        for line in lines:
            fields = line.split()
            local, state, inode = fields[1], fields[3], fields[9]
            if inode not in inodes or (table.startswith("tcp") and state != "0A"):
                continue
            address, port = local.split(":")
            found.append((table, _address(address), int(port, 16)))
    return found


def _address(hex_address: str) -> str:
    raw = bytes.fromhex(hex_address)
    words = b"".join(raw[i : i + 4][::-1] for i in range(0, len(raw), 4))
    if len(words) == 4:
        return ".".join(str(b) for b in words)
    if words[:12] == b"\x00" * 10 + b"\xff\xff":
        return "::ffff:" + ".".join(str(b) for b in words[12:])
    return ":".join(words[i : i + 2].hex() for i in range(0, 16, 2))


def _is_loopback(address: str) -> bool:
    return address.startswith(("127.", "::ffff:127.")) or address == "0000:" * 7 + "0001"


def _children(pid: int) -> list[int]:
    found = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        children = (task / "children").read_text().split()
        found.extend(int(c) for c in children)
    return found + [g for c in found for g in _children(c)]


def test_viser_and_the_worker_listen_on_loopback_only(console):
    app = console.client.app
    viser_port = app.state.scene.port
    ours = _listening("self")
    viser = [entry for entry in ours if entry[2] == viser_port]
    assert viser, f"viser's port {viser_port} is not among this process's sockets: {ours}"
    assert all(_is_loopback(address) for _, address, _ in viser), viser
    worker_pid = app.state.link.health().pid
    assert worker_pid is not None and app.state.link.health().alive
    processes = [worker_pid, *_children(worker_pid)]
    exposed = [(p, e) for p in processes for e in _listening(p) if not _is_loopback(e[1])]
    assert exposed == []


def test_the_console_throttles_failed_logins(console):
    """Five failures for one name from one address, then 429 (an address of its own, so the
    other tests' logins are not throttled)."""
    elsewhere = TestClient(console.client.app, client=("192.0.2.50", 40000))
    for _ in range(5):
        answer = elsewhere.post(
            "/api/v1/auth/login", json={"name": "nobody", "password": "not the password"}
        )
        assert answer.status_code == 401
    refused = elsewhere.post(
        "/api/v1/auth/login", json={"name": "nobody", "password": "not the password"}
    )
    assert refused.status_code == 429
    assert 1 <= int(refused.headers["retry-after"]) <= 60
    assert "too many failed logins" in refused.json()["detail"]


def test_no_secret_reaches_the_log_but_the_first_admin_password_once(
    console, admin_token, operator_token, api_token, caplog, capfd
):
    client = console.client
    with caplog.at_level(logging.DEBUG):
        again = _login(console, "operator1", OPERATOR_PASSWORD)
        assert client.get("/api/v1/auth/me", headers=_bearer(api_token)).status_code == 200
        assert client.get("/api/v1/tokens", headers=_bearer(admin_token)).status_code == 200
        client.post("/api/v1/auth/login", json={"name": "operator1", "password": "mistyped pw!"})
        console.secrets.append("mistyped pw!")
        _view_cookie(console, again)
        with client.websocket_connect(f"/ws/live?token={again}") as live:
            live.receive_json()
        assert client.post("/api/v1/auth/logout", headers=_bearer(again)).status_code == 200
    records = [
        r for r in [*console.startup, *caplog.records] if not r.name.startswith(CLIENT_LOGGERS)
    ]
    assert len(records) > 5, "the console logs (the check must see its records)"
    leaks = []
    for record in records:
        text = record.getMessage() + repr(record.args) + (record.exc_text or "")
        for secret in console.secrets:
            if secret in text and not (
                secret == console.admin_password and FIRST_ADMIN_LINE in record.getMessage()
            ):
                leaks.append(f"{record.name}: {record.getMessage()[:120]}")
    assert leaks == []
    first = [r for r in records if console.admin_password in r.getMessage()]
    assert len(first) == 1 and first[0].levelno == logging.WARNING
    output = capfd.readouterr()
    assert not any(s in output.out + output.err for s in console.secrets)
