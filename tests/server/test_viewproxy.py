"""The 3D view through the console's origin, for real: a viser Scene3D on loopback, a
FastAPI app with the proxy mounted and served by uvicorn in a thread, a SQLite file with a
user and login tokens. The token becomes an HttpOnly cookie once; without a valid credential
nothing reaches viser; viser's bytes and frames come through unchanged; a dead viser is a
502, never a crash; the token never reaches a log line."""

from __future__ import annotations

import logging
import queue
import re
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
import uvicorn
import viser
import websockets.exceptions
import websockets.sync.client
import websockets.sync.server
import zstandard
from fastapi import FastAPI
from sqlalchemy import Engine
from sqlmodel import Session, select
from support.net import free_port
from uvicorn.logging import AccessFormatter

from control.errors import InvalidInput
from server.auth import add_user, login
from server.db.engine import make_engine, migrate
from server.db.models import ApiToken
from server.scene import Scene3D
from server.security import token_digest
from server.viewproxy import VIEW_COOKIE, ViewKeys, mount_view_proxy

PASSWORD = "the viewer's long password"
VISER_PROTOCOL = f"viser-v{viser.__version__}"
VISER_PAGE = (Path(viser.__file__).parent / "client" / "build" / "index.html").read_bytes()


@dataclass(frozen=True)
class Console:
    """The running console: where it listens and the pieces behind it."""

    http: str
    ws: str
    engine: Engine
    scene: Scene3D
    echo_closes: queue.Queue[int | None]
    log_lines: list[str]


class _Lines(logging.Handler):
    """Every uvicorn log line, formatted as uvicorn formats it."""

    def __init__(self) -> None:
        super().__init__()
        self.lines: list[str] = []
        self._access = AccessFormatter('%(client_addr)s - "%(request_line)s" %(status_code)s')

    def emit(self, record: logging.LogRecord) -> None:
        if record.name == "uvicorn.access":
            self.lines.append(self._access.format(record))
        else:
            self.lines.append(record.getMessage())


def _echo_server(closes: queue.Queue[int | None]) -> websockets.sync.server.Server:
    """A websocket server that echoes frames, closes with 4001 on "close please", and
    reports the close code each client left with."""

    def handler(connection: websockets.sync.server.ServerConnection) -> None:
        try:
            for message in connection:
                if message == "close please":
                    connection.close(4001, "asked to")
                else:
                    connection.send(message)
        except websockets.exceptions.ConnectionClosed:
            pass
        closes.put(connection.close_code)

    return websockets.sync.server.serve(handler, "127.0.0.1", free_port())


@pytest.fixture(scope="module")
def console(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Console]:
    url = f"sqlite:///{tmp_path_factory.mktemp('viewproxy') / 'coilpilot.db'}"
    migrate(url)
    engine = make_engine(url)
    add_user(engine, "viewer", "operator", PASSWORD)
    scene = Scene3D(free_port())
    closes: queue.Queue[int | None] = queue.Queue()
    echo = _echo_server(closes)
    echo_thread = threading.Thread(target=echo.serve_forever, daemon=True)
    echo_thread.start()
    echo_port = echo.socket.getsockname()[1]
    app = FastAPI()
    app.state.engine = engine  # the key route's role check reads it
    mount_view_proxy(app, upstream_port_getter=lambda: scene.port, engine_getter=lambda: engine)
    mount_view_proxy(
        app, upstream_port_getter=lambda: echo_port, engine_getter=lambda: engine, prefix="/echo"
    )
    dead_port = free_port()  # nothing listens there
    mount_view_proxy(
        app, upstream_port_getter=lambda: dead_port, engine_getter=lambda: engine, prefix="/dead"
    )
    port = free_port()
    server = uvicorn.Server(
        uvicorn.Config(app, host="127.0.0.1", port=port, log_level="info", lifespan="off")
    )
    lines = _Lines()
    for name in ("uvicorn.access", "uvicorn.error"):
        logging.getLogger(name).addHandler(lines)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30.0
    while not server.started and thread.is_alive() and time.monotonic() < deadline:
        time.sleep(0.02)
    assert server.started, "uvicorn did not start"
    try:
        yield Console(
            f"http://127.0.0.1:{port}", f"ws://127.0.0.1:{port}", engine, scene, closes,
            lines.lines,
        )  # fmt: skip
    finally:
        server.should_exit = True
        thread.join(30)
        for name in ("uvicorn.access", "uvicorn.error"):
            logging.getLogger(name).removeHandler(lines)
        echo.shutdown()
        echo_thread.join(10)
        scene.close()
        engine.dispose()


def _token(console: Console) -> str:
    return login(console.engine, "viewer", PASSWORD)[0]


def _cookie(token: str) -> dict[str, str]:
    return {"Cookie": f"{VIEW_COOKIE}={token}"}


def _client() -> httpx.Client:
    return httpx.Client(trust_env=False, timeout=10.0)


def _ws(console: Console, path: str, headers: dict[str, str] | None = None, **kwargs):
    return websockets.sync.client.connect(
        console.ws + path, subprotocols=[VISER_PROTOCOL], additional_headers=headers,
        proxy=None, open_timeout=10, max_size=None, **kwargs,
    )  # fmt: skip


def _viser_connections(console: Console) -> dict[int, object]:
    """The websockets viser has open now (its infra's table)."""
    return dict(console.scene.server._websock_server._live_connections)


def _scene_bytes(message: bytes) -> bytes:
    """The msgpack part of one viser batch (16-byte header, then zstd)."""
    compressed_size = int.from_bytes(message[8:16], "little")
    return zstandard.ZstdDecompressor().decompress(message[16 : 16 + compressed_size])


def test_a_good_token_in_the_query_becomes_an_httponly_cookie_and_a_redirect_without_it(
    console,
):
    token = _token(console)
    with _client() as client:
        response = client.get(f"{console.http}/view/?token={token}&darkMode=1")
    assert response.status_code == 303
    assert response.headers["location"] == "/view/?darkMode=1"
    cookie = response.headers["set-cookie"]
    assert cookie.startswith(f"{VIEW_COOKIE}={token};")
    attributes = {a.strip().lower() for a in cookie.split(";")[1:]}
    assert {"httponly", "samesite=strict", "path=/view"} <= attributes
    assert "secure" not in attributes  # plain http on loopback
    assert response.headers["referrer-policy"] == "no-referrer"


def test_the_cookie_is_secure_when_the_request_came_over_https(console):
    token = _token(console)
    with _client() as client:
        response = client.get(
            f"{console.http}/view/?token={token}", headers={"X-Forwarded-Proto": "https"}
        )
    assert response.status_code == 303
    assert "secure" in {a.strip().lower() for a in response.headers["set-cookie"].split(";")}


def test_the_redirect_and_the_cookie_open_viser_s_page_like_a_browser(console):
    with _client() as client:
        response = client.get(f"{console.http}/view?token={_token(console)}", follow_redirects=True)
        assert [r.status_code for r in response.history] == [303]
        assert response.history[0].headers["location"] == "/view/"
        assert response.status_code == 200
        assert response.content == VISER_PAGE
        assert client.get(f"{console.http}/view/").content == VISER_PAGE  # the cookie alone


def test_a_bad_token_in_the_query_is_401_and_sets_no_cookie(console):
    with _client() as client:
        response = client.get(f"{console.http}/view/?token=cp_forged")
    assert response.status_code == 401
    assert "authentication required" in response.text
    assert "cp_forged" not in response.headers.get("set-cookie", "")


def test_the_token_in_the_query_is_redacted_in_the_server_log(console):
    token = _token(console)
    with _client() as client:
        assert client.get(f"{console.http}/view/?token={token}").status_code == 303
    deadline = time.monotonic() + 10.0
    while not any("token=[redacted]" in line for line in console.log_lines):
        assert time.monotonic() < deadline, console.log_lines
        time.sleep(0.02)
    assert not any(token in line for line in console.log_lines)
    assert any('"GET /view/?token=[redacted] HTTP/1.1" 303' in line for line in console.log_lines)


def test_viser_s_page_comes_through_byte_for_byte_plain_and_gzipped(console):
    token = _token(console)
    with _client() as client:
        for encoding in ("identity", "gzip"):
            headers = {**_cookie(token), "Accept-Encoding": encoding}
            proxied = client.get(f"{console.http}/view/", headers=headers)
            direct = client.get(f"http://127.0.0.1:{console.scene.port}/", headers=headers)
            assert proxied.status_code == 200
            assert proxied.headers["content-encoding"] == direct.headers["content-encoding"]
            assert proxied.headers["content-type"] == direct.headers["content-type"]
            assert proxied.content == direct.content == VISER_PAGE
            assert proxied.headers["cache-control"] == "no-store"


def test_head_answers_the_headers_and_viser_s_404_stays_a_404(console):
    token = _token(console)
    with _client() as client:
        head = client.head(
            f"{console.http}/view/", headers={**_cookie(token), "Accept-Encoding": "identity"}
        )
        missing = client.get(f"{console.http}/view/no-such-file.js", headers=_cookie(token))
        post = client.post(f"{console.http}/view/", headers=_cookie(token))
    assert head.status_code == 200 and head.content == b""
    assert int(head.headers["content-length"]) == len(VISER_PAGE)
    assert missing.status_code == 404
    assert post.status_code == 405


def test_without_a_credential_nothing_is_served(console):
    with _client() as client:
        bare = client.get(f"{console.http}/view/")
        forged = client.get(f"{console.http}/view/", headers=_cookie("cp_forged"))
    for response in (bare, forged):
        assert response.status_code == 401
        assert "authentication required for the 3D view" in response.text
        assert VISER_PAGE[:100] not in response.content


def test_a_bearer_header_opens_the_view_too(console):
    with _client() as client:
        response = client.get(
            f"{console.http}/view/", headers={"Authorization": f"Bearer {_token(console)}"}
        )
    assert response.status_code == 200 and response.content == VISER_PAGE


def test_the_websocket_brings_viser_s_scene_in_binary_and_closing_it_frees_viser(console):
    with _ws(console, "/view", _cookie(_token(console))) as ws:
        assert ws.subprotocol == VISER_PROTOCOL
        first = ws.recv(timeout=10)
        assert isinstance(first, bytes)
        assert b"/tcp/coil" in _scene_bytes(first)  # the scene server.scene built
        assert len(_viser_connections(console)) == 1
    deadline = time.monotonic() + 10.0
    while _viser_connections(console):
        assert time.monotonic() < deadline, "viser still has the proxied client"
        time.sleep(0.02)


def test_the_websocket_without_a_valid_cookie_is_refused_before_the_upgrade(console):
    for headers in (None, _cookie("cp_forged")):
        with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
            _ws(console, "/view", headers)
        assert refused.value.response.status_code == 403
    assert not _viser_connections(console)


def test_a_websocket_from_another_origin_is_refused_even_with_the_cookie(console):
    token = _token(console)
    with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
        _ws(console, "/view", _cookie(token), origin="http://evil.example")
    assert refused.value.response.status_code == 403
    host = console.http.removeprefix("http://")
    with _ws(console, "/view", _cookie(token), origin=f"http://{host}") as ws:
        assert isinstance(ws.recv(timeout=10), bytes)


def test_a_revoked_token_is_refused_for_the_page_and_the_websocket(console):
    token = _token(console)
    with _client() as client:
        assert client.get(f"{console.http}/view/", headers=_cookie(token)).status_code == 200
        with Session(console.engine) as db:
            row = db.exec(select(ApiToken).where(ApiToken.token_hash == token_digest(token))).one()
            row.revoked = True
            db.add(row)
            db.commit()
        assert client.get(f"{console.http}/view/", headers=_cookie(token)).status_code == 401
        assert client.get(f"{console.http}/view/?token={token}").status_code == 401
    with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
        _ws(console, "/view", _cookie(token))
    assert refused.value.response.status_code == 403


def test_with_viser_down_the_page_is_502_and_the_websocket_is_refused_with_502(console):
    token = _token(console)
    with _client() as client:
        page = client.get(f"{console.http}/dead/", headers=_cookie(token))
    assert page.status_code == 502 and "the 3D view" in page.text and "not answering" in page.text
    with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
        _ws(console, "/dead", _cookie(token))
    assert refused.value.response.status_code == 502
    assert b"not answering" in refused.value.response.body
    with _client() as client:  # the console is still up
        assert client.get(f"{console.http}/view/", headers=_cookie(token)).status_code == 200


def test_text_and_binary_frames_and_close_codes_pass_both_ways(console):
    token = _token(console)
    with _ws(console, "/echo", _cookie(token)) as ws:
        ws.send(b"\x00\xffbinary")
        assert ws.recv(timeout=10) == b"\x00\xffbinary"
        ws.send("text")
        assert ws.recv(timeout=10) == "text"
        ws.close(4002, "done here")
    assert console.echo_closes.get(timeout=10) == 4002  # the browser's code reached upstream
    with _ws(console, "/echo", _cookie(token)) as ws:
        ws.send("close please")
        with pytest.raises(websockets.exceptions.ConnectionClosed):
            ws.recv(timeout=10)
        assert (ws.close_code, ws.close_reason) == (4001, "asked to")  # upstream's code back
    assert console.echo_closes.get(timeout=10) == 4001


@pytest.mark.parametrize("prefix", ["view", "/view/", "/", "/vi ew", ""])
def test_a_bad_prefix_is_refused_with_the_rule(prefix):
    with pytest.raises(InvalidInput, match="prefix must be"):
        mount_view_proxy(FastAPI(), upstream_port_getter=lambda: 1, engine_getter=lambda: None,
                         prefix=prefix)  # fmt: skip


# --------------------------------------------------------------------------- view keys


def _key_url(console: Console, token: str, prefix: str = "view") -> str:
    """A new view key's URL path (``/view/k/<key>/``) for ``token``."""
    with _client() as client:
        made = client.post(
            f"{console.http}/api/v1/{prefix}/keys", headers={"Authorization": f"Bearer {token}"}
        )
    assert made.status_code == 201, made.text
    body = made.json()
    assert body["expires_in_s"] == 12 * 3600
    return str(body["url"])


def test_a_view_key_needs_a_valid_bearer_token(console):
    with _client() as client:
        bare = client.post(f"{console.http}/api/v1/view/keys")
        forged = client.post(
            f"{console.http}/api/v1/view/keys", headers={"Authorization": "Bearer cp_forged"}
        )
    assert bare.status_code == forged.status_code == 401


def test_the_page_under_a_view_key_is_sandboxed_and_starts_viser_s_worker_from_data(console):
    url = _key_url(console, _token(console))
    assert re.fullmatch(r"/view/k/[A-Za-z0-9_-]{43}/", url)
    with _client() as client:
        page = client.get(console.http + url, headers={"Accept-Encoding": "gzip"})
        bare = client.get(console.http + url.rstrip("/"))
        head = client.head(console.http + url)
    assert page.status_code == 200
    assert (
        page.headers["content-security-policy"] == "sandbox allow-scripts; frame-ancestors 'self'"
    )
    assert page.headers["referrer-policy"] == "no-referrer"
    assert page.headers["content-encoding"] == "identity"  # asked so, to add the script
    start = page.content.index(b"<head>") + len(b"<head>")
    assert page.content[start:].startswith(b"<script>/* CoilPilot: in this sandboxed")
    shim_end = page.content.index(b"</script>", start) + len(b"</script>")
    assert page.content[:start] + page.content[shim_end:] == VISER_PAGE  # nothing else changed
    assert bare.status_code == 307 and bare.headers["location"] == url
    assert head.status_code == 200 and head.content == b""


def test_an_unknown_key_and_the_key_of_a_revoked_login_open_nothing(console):
    token = _token(console)
    url = _key_url(console, token)
    forged = url.replace(url.split("/")[3], "A" * 43)
    with _client() as client:
        assert client.get(console.http + forged).status_code == 401
        assert client.get(console.http + url).status_code == 200
        with Session(console.engine) as db:
            row = db.exec(select(ApiToken).where(ApiToken.token_hash == token_digest(token))).one()
            row.revoked = True
            db.add(row)
            db.commit()
        refused = client.get(console.http + url)
    assert refused.status_code == 401 and VISER_PAGE[:100] not in refused.content
    with pytest.raises(websockets.exceptions.InvalidStatus) as closed:
        _ws(console, url.rstrip("/"), origin="null")
    assert closed.value.response.status_code == 403


def test_the_websocket_under_a_key_takes_the_sandbox_s_null_origin_but_no_other_site(console):
    url = _key_url(console, _token(console))
    for path in (url, url.rstrip("/")):
        with _ws(console, path, origin="null") as ws:  # no cookie: the key is the credential
            assert ws.subprotocol == VISER_PROTOCOL
            assert b"/tcp/coil" in _scene_bytes(ws.recv(timeout=10))
    with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
        _ws(console, url, origin="http://evil.example")
    assert refused.value.response.status_code == 403


def test_the_view_key_never_reaches_the_log(console):
    url = _key_url(console, _token(console))
    key = url.split("/")[3]
    with _client() as client:
        assert client.get(console.http + url).status_code == 200
    with _ws(console, url, origin="null") as ws:
        ws.recv(timeout=10)
    deadline = time.monotonic() + 10.0
    while not any("/view/k/[redacted]/ HTTP/1.1" in line for line in console.log_lines):
        assert time.monotonic() < deadline, console.log_lines
        time.sleep(0.02)
    assert not any(key in line for line in console.log_lines)


def test_view_keys_expire_and_the_oldest_is_forgotten_beyond_capacity():
    now = [0.0]
    keys = ViewKeys(lifetime_s=10.0, capacity=2, clock=lambda: now[0])
    first, second = keys.issue("cp_one"), keys.issue("cp_two")
    assert keys.token_for(first) == "cp_one" and keys.token_for(second) == "cp_two"
    third = keys.issue("cp_three")
    assert keys.token_for(first) is None and keys.token_for(third) == "cp_three"
    now[0] = 10.0
    assert keys.token_for(second) is None and keys.token_for(third) is None
    assert keys.token_for("") is None and keys.token_for("x" * 1000) is None


@pytest.mark.parametrize(("lifetime_s", "capacity"), [(0.0, 1), (-1.0, 1), (1.0, 0)])
def test_view_keys_refuse_a_non_positive_lifetime_or_capacity(lifetime_s, capacity):
    with pytest.raises(InvalidInput, match="must be"):
        ViewKeys(lifetime_s=lifetime_s, capacity=capacity)
