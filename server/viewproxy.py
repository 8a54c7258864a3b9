"""The 3D view (viser) through the console's own origin, authenticated before anything is
forwarded: its page over HTTP and its websocket, both under one prefix (``/view``).

viser (server.scene) listens on 127.0.0.1 only and serves, on one port, its client (a
single ``index.html``) over HTTP and its websocket (binary msgpack batches, subprotocol
``viser-v<version>``; the page connects to its own URL with ``ws://``/``wss://``, so the page
``/view/`` opens the websocket ``/view``). :func:`mount_view_proxy` adds to the app:

* ``GET|HEAD /view``, ``/view/`` and ``/view/<path>``: viser's files, forwarded with httpx
  (bytes as viser sent them, gzip included; at most :data:`MAX_ASSET_BYTES`). HEAD is
  answered from an upstream GET (viser's server speaks GET only); other methods get 405.
* ``WS /view`` and ``/view/<path>``: a websocket to viser (the ``websockets`` client), pumped
  both ways until either side closes, text and binary frames as they come, the close code
  and reason passed on to the other side.

Isolation (web/README.md, "The 3D view and STOP"). The console embeds the view through a *view
key* URL, ``/view/k/<key>/``: ``POST /api/v1/view/keys`` (any role, with the bearer token)
returns it. Everything under that path is viser's, forwarded like the rest, and its HTML and
other answers carry ``Content-Security-Policy: sandbox allow-scripts`` (the page embeds it in
an ``<iframe sandbox="allow-scripts">`` too). A sandboxed document has an opaque origin, and
Chromium (site isolation with sandboxed-frame isolation, checked on Chromium 150) renders it
in a renderer process of its own: a frame of the view that takes seconds to render blocks
that process, not the console page, its STOP button or its keys. An opaque origin sends no
cookies and ``Origin: null``, hence the key in the path: 32 random bytes, kept in this
process's memory only as its SHA-256 with the login token it was made with; every request
under it checks that login again (a revoked or expired login ends the key), and a key lives
at most :data:`VIEW_KEY_LIFETIME_S`. The key is redacted from the server's log like a token.
viser's page is forwarded with one change there: a short script first in its ``<head>``
(:data:`_WORKER_SHIM`): in an opaque-origin page Chromium does not start a module worker
from a ``blob:`` URL, and viser's bundle (Vite's inline worker) falls back to a ``data:`` URL
only when that fails at once, so the script makes it fail at once.

Authentication. A browser iframe cannot send an ``Authorization`` header, so the page opens
``/view/?token=<token>``: a valid token is answered with ``303 See Other`` to the same path
without the token, setting the cookie :data:`VIEW_COOKIE` (the token; ``HttpOnly``,
``SameSite=Strict``, ``Path=/view``, ``Secure`` when the request came over https or with
``X-Forwarded-Proto: https``). Every other request is authenticated by that cookie or by
``Authorization: Bearer <token>``, checked with :func:`server.auth.principal_for` on each
HTTP request and once before the websocket upgrade (a token revoked later ends no open
view). No valid credential: HTTP 401 with a short message, or the websocket closed with
1008 before it is accepted (the browser sees 403). A websocket whose ``Origin`` is not the
console's own (``Host`` or ``X-Forwarded-Host``) is refused the same way, so no other site
can ride the cookie.

What is logged. The token is never logged by this module and never forwarded to viser (no
cookie, no ``Authorization``). The one request that carries it in its URL is the exchange
``/view/?token=...``; uvicorn's access log prints request paths with their query strings, so
:func:`mount_view_proxy` puts :class:`RedactTokens` on the ``uvicorn.access`` and
``uvicorn.error`` loggers: that line is logged as ``GET /view/?token=[redacted]``. The
redirect keeps the token out of the browser's address bar, history and ``Referer``.

Failures. viser down, slow or misbehaving never takes the console down: HTTP 502 with a
message naming the 3D view; a websocket is refused with a 502 response when the ASGI server
supports denial responses (uvicorn does), else closed with 1011.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import hmac
import logging
import re
import secrets
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any
from urllib.parse import quote, urlencode, urlsplit

import httpx
import websockets.asyncio.client
import websockets.exceptions
import websockets.frames
from fastapi import APIRouter, Depends, FastAPI, Request, WebSocket, WebSocketDisconnect, status
from fastapi.responses import PlainTextResponse, RedirectResponse, Response
from sqlalchemy import Engine
from starlette.concurrency import run_in_threadpool
from starlette.requests import HTTPConnection
from websockets.typing import Subprotocol

from control.errors import InvalidInput
from server.auth import Principal, principal_for, require
from server.db.models import Role

VIEW_COOKIE = "coilpilot_view"
"""The cookie that carries the token for the 3D view (path-scoped to the prefix)."""

UPSTREAM_HOST = "127.0.0.1"
"""viser is reached on loopback only."""

HTTP_TIMEOUT = httpx.Timeout(10.0, connect=2.0)
"""Limits of one forwarded HTTP request [s]: 2 s to connect, 10 s per read or write."""

MAX_ASSET_BYTES = 32 * 2**20
"""Largest file forwarded from viser (its client page is under 1 MiB)."""

WS_OPEN_TIMEOUT_S = 5.0
"""Time allowed to open the websocket to viser [s]."""

MAX_WS_MESSAGE_BYTES = 64 * 2**20
"""Largest message taken from viser (meshes in one batch); a larger one closes with 1009."""

MAX_TOKEN_CHARS = 256
"""Longer credentials are refused without a database lookup (tokens have 46 characters)."""

_REQUEST_HEADERS = (
    "accept",
    "accept-encoding",
    "accept-language",
    "if-modified-since",
    "if-none-match",
)
_RESPONSE_HEADERS = ("content-type", "content-encoding", "etag", "last-modified")
_SECURITY_HEADERS = {
    "Cache-Control": "no-store",
    "X-Content-Type-Options": "nosniff",
    "Content-Security-Policy": "frame-ancestors 'self'",
}
_SANDBOX_HEADERS = _SECURITY_HEADERS | {
    "Content-Security-Policy": "sandbox allow-scripts; frame-ancestors 'self'",
    "Referrer-Policy": "no-referrer",
}
"""Under a view key: the document is sandboxed (opaque origin, its own renderer process),
and the key in its URL is never sent as a Referer."""

VIEW_KEY_LIFETIME_S = 12 * 3600.0
"""Longest life of a view key [s] (a login token's own lifetime; it ends earlier with it)."""

MAX_VIEW_KEYS = 256
"""View keys kept at once; making one more forgets the oldest (its view must reload)."""
_KEY_SEGMENT = "k"
_HEAD_TAG = re.compile(rb"<head[^>]*>", re.IGNORECASE)
_WORKER_SHIM = (
    b"<script>/* CoilPilot: in this sandboxed (opaque-origin) page Chromium cannot start a "
    b"module worker from a blob: URL (it fails later, with no fallback); refused at once, "
    b"viser's bundle starts the same worker from its data: URL instead. */"
    b"(() => { const Native = window.Worker; window.Worker = class extends Native { "
    b"constructor(url, options) { if (String(url).startsWith('blob:') && options "
    b"&& options.type === 'module') { throw new DOMException('no module worker from a blob: "
    b"URL in a sandboxed page', 'SecurityError'); } super(url, options); } }; })();</script>"
)
"""Put first into viser's page under a view key (module docstring)."""
_UNAUTHORIZED = (
    "authentication required for the 3D view: open {prefix}/?token=<token> once, or send "
    "'Authorization: Bearer <token>'"
)
_TOKEN_IN_QUERY = re.compile(r"([?&](?:token|ticket)=)[^&\s\"'#]*", re.IGNORECASE)
_KEY_IN_PATH = re.compile(r"(/view/k/)[^/?\s\"'#]*")
_CLOSE_REASON_BYTES = 123

_log = logging.getLogger(__name__)


class RedactTokens(logging.Filter):
    """Replaces the value of every ``token=`` and ``ticket=`` query parameter and every view
    key in a ``/view/k/<key>`` path of a record by ``[redacted]``.

    Works on the format arguments one by one, so formatters that unpack ``record.args``
    (uvicorn's access formatter does) keep working.
    """

    def filter(self, record: logging.LogRecord) -> bool:
        """Redact the record in place; never drops it."""
        if isinstance(record.msg, str):
            record.msg = _redact(record.msg)
        if isinstance(record.args, tuple):
            record.args = tuple(_redact(a) if isinstance(a, str) else a for a in record.args)
        return True


def _redact(text: str) -> str:
    return _KEY_IN_PATH.sub(r"\1[redacted]", _TOKEN_IN_QUERY.sub(r"\1[redacted]", text))


def _digest(secret: str) -> bytes:
    return hashlib.sha256(secret.encode()).digest()


@dataclass(frozen=True)
class _Grant:
    """One view key: the login it stands for and when it ends (monotonic clock [s])."""

    token: str
    expires_mono_s: float


class ViewKeys:
    """The view keys of one app, in memory only, by the SHA-256 of the key.

    Args:
        lifetime_s: how long a key lives at most [s], > 0.
        capacity: most keys kept (the oldest is forgotten first), >= 1.
        clock: the monotonic clock [s] (tests pass their own).

    Raises:
        InvalidInput: a non-positive lifetime or capacity.
    """

    def __init__(
        self,
        lifetime_s: float = VIEW_KEY_LIFETIME_S,
        capacity: int = MAX_VIEW_KEYS,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not lifetime_s > 0:
            raise InvalidInput(f"lifetime_s must be > 0 s, got {lifetime_s!r}")
        if capacity < 1:
            raise InvalidInput(f"capacity must be >= 1, got {capacity!r}")
        self.lifetime_s = float(lifetime_s)
        self._capacity = capacity
        self._clock = clock
        self._grants: OrderedDict[bytes, _Grant] = OrderedDict()
        self._lock = threading.Lock()

    def issue(self, token: str) -> str:
        """A new key standing for the login ``token`` (returned once, kept only hashed)."""
        key = secrets.token_urlsafe(32)
        with self._lock:
            self._forget_expired()
            while len(self._grants) >= self._capacity:
                self._grants.popitem(last=False)
            self._grants[_digest(key)] = _Grant(token, self._clock() + self.lifetime_s)
        return key

    def token_for(self, key: str) -> str | None:
        """The login token behind ``key`` while it lives, else None."""
        if not key or len(key) > MAX_TOKEN_CHARS:
            return None
        wanted = _digest(key)
        with self._lock:
            self._forget_expired()
            for digest, grant in self._grants.items():
                if hmac.compare_digest(digest, wanted):
                    return grant.token
        return None

    def _forget_expired(self) -> None:
        now = self._clock()
        for digest in [d for d, g in self._grants.items() if g.expires_mono_s <= now]:
            del self._grants[digest]


def _install_redaction() -> None:
    for name in ("uvicorn.access", "uvicorn.error"):
        logger = logging.getLogger(name)
        if not any(isinstance(f, RedactTokens) for f in logger.filters):
            logger.addFilter(RedactTokens())


def mount_view_proxy(
    app: FastAPI,
    *,
    upstream_port_getter: Callable[[], int],
    engine_getter: Callable[[], Engine],
    prefix: str = "/view",
) -> None:
    """Add the authenticated 3D-view proxy (module docstring) under ``prefix`` to ``app``.

    Also installs :class:`RedactTokens` on uvicorn's loggers (once per process).

    Args:
        app: the console's app.
        upstream_port_getter: the port viser listens on now, asked on every request
            (e.g. ``lambda: app.state.scene.port``); if it raises, the view answers 502.
        engine_getter: the database engine the tokens are checked against (e.g.
            ``lambda: app.state.engine``).
        prefix: where the view lives: ``/`` and then letters, digits, ``-``, ``_``, ``/``,
            no trailing ``/``.

    Raises:
        InvalidInput: a bad ``prefix``.
    """
    if not re.fullmatch(r"(/[A-Za-z0-9_-]+)+", prefix):
        raise InvalidInput(
            f"prefix must be '/' and path segments of letters, digits, '-' or '_' with no "
            f"trailing '/', got {prefix!r}"
        )
    _install_redaction()
    proxy = _ViewProxy(upstream_port_getter, engine_getter, prefix, ViewKeys())
    router = APIRouter(tags=["3d-view"])
    keyed = f"{prefix}/{_KEY_SEGMENT}/{{key}}"
    for path in (keyed, keyed + "/{path:path}"):
        router.add_api_route(
            path, proxy.keyed_http, methods=["GET", "HEAD"], include_in_schema=False
        )
        router.add_api_websocket_route(path, proxy.keyed_websocket)
    for path in (prefix, prefix + "/{path:path}"):
        router.add_api_route(path, proxy.http, methods=["GET", "HEAD"], include_in_schema=False)
        router.add_api_websocket_route(path, proxy.websocket)
    router.add_api_route(
        f"/api/v1{prefix}/keys",
        proxy.make_key,
        methods=["POST"],
        status_code=status.HTTP_201_CREATED,
        summary="A view key: the URL of the 3D view for a sandboxed iframe",
        responses={
            201: {
                "content": {
                    "application/json": {
                        "example": {"url": f"{prefix}/k/Xq3...Zk/", "expires_in_s": 43200}
                    }
                }
            }
        },
    )
    app.include_router(router)


class _ViewProxy:
    """The routes' shared configuration (no state beyond it)."""

    def __init__(
        self,
        upstream_port_getter: Callable[[], int],
        engine_getter: Callable[[], Engine],
        prefix: str,
        keys: ViewKeys,
    ) -> None:
        self._port = upstream_port_getter
        self._engine = engine_getter
        self._prefix = prefix
        self._keys = keys
        # the route's dependency is built per instance so the signature stays typed
        self.make_key = self._key_route()

    def _key_route(self) -> Callable[..., dict[str, Any]]:
        keys, prefix = self._keys, self._prefix

        def make_key(
            request: Request, user: Annotated[Principal, Depends(require(Role))]
        ) -> dict[str, Any]:
            """A view key for this login: the URL of the 3D view to embed in an
            ``<iframe sandbox="allow-scripts">`` (its own renderer process, so the view's
            rendering never blocks the console page). Shown once; lives while the login
            does, at most 12 h."""
            token = _credential(request)
            if token is None:  # require() has checked a bearer header already
                raise InvalidInput("a view key needs 'Authorization: Bearer <token>'")
            key = keys.issue(token)
            root = request.scope.get("root_path", "")
            return {
                "url": f"{root}{prefix}/{_KEY_SEGMENT}/{key}/",
                "expires_in_s": int(keys.lifetime_s),
            }

        return make_key

    async def _keyed_principal(self, key: str) -> Principal | None:
        token = self._keys.token_for(key)
        return None if token is None else await self._principal(token)

    async def keyed_http(self, request: Request) -> Response:
        """One GET/HEAD under a view key: 401 or viser's answer, sandboxed."""
        key = str(request.path_params["key"])
        path = str(request.path_params.get("path", ""))
        if await self._keyed_principal(key) is None:
            return _unauthorized(self._prefix)
        if "path" not in request.path_params:  # the page needs its trailing slash
            return RedirectResponse(_location(request, add_slash=True), status_code=307)
        port = self._upstream_port()
        if port is None:
            return _bad_gateway("the 3D view is not running")
        target = f"http://{UPSTREAM_HOST}:{port}/{quote(path, safe='/')}"
        shim = _WORKER_SHIM if not path else None  # into viser's page only
        return await _forward(request, target, _SANDBOX_HEADERS, inject=shim)

    async def keyed_websocket(self, websocket: WebSocket) -> None:
        """One websocket under a view key: refused (1008) or pumped to and from viser.

        The sandboxed page sends ``Origin: null``; another site's origin is refused (it
        cannot know the key, but nothing else has a reason to send one)."""
        if websocket.headers.get("origin") != "null" and _cross_origin(websocket):
            await websocket.close(code=1008, reason="the 3D view is served to its own origin")
            return
        if await self._keyed_principal(str(websocket.path_params["key"])) is None:
            await websocket.close(code=1008, reason="authentication required")
            return
        await self._relay(websocket)

    async def _principal(self, secret: str | None) -> Principal | None:
        if not secret or len(secret) > MAX_TOKEN_CHARS:
            return None
        return await run_in_threadpool(principal_for, self._engine(), secret)

    def _upstream_port(self) -> int | None:
        try:
            return int(self._port())
        except Exception:  # the view is optional: a broken getter is a 502, not a crash
            _log.exception("3D view: the viser port is not available")
            return None

    async def http(self, request: Request) -> Response:
        """One GET/HEAD under the prefix: token exchange, 401, or viser's answer."""
        path = str(request.path_params.get("path", ""))
        query_token = request.query_params.get("token")
        if query_token is not None:
            return await self._exchange(request, query_token)
        if await self._principal(_credential(request)) is None:
            return _unauthorized(self._prefix)
        if not path and not request.url.path.endswith("/"):
            return RedirectResponse(_location(request, add_slash=True), status_code=307)
        port = self._upstream_port()
        if port is None:
            return _bad_gateway("the 3D view is not running")
        target = f"http://{UPSTREAM_HOST}:{port}/{quote(path, safe='/')}"
        return await _forward(request, target, _SECURITY_HEADERS)

    async def _exchange(self, request: Request, token: str) -> Response:
        cookie_path = request.scope.get("root_path", "") + self._prefix
        if await self._principal(token) is None:
            refused = _unauthorized(self._prefix)
            refused.delete_cookie(VIEW_COOKIE, path=cookie_path)
            return refused
        response = RedirectResponse(
            _location(request, add_slash=not request.url.path.endswith("/")), status_code=303
        )
        response.set_cookie(
            VIEW_COOKIE,
            token,
            path=cookie_path,
            secure=_came_over_https(request),
            httponly=True,
            samesite="strict",
        )
        response.headers["Referrer-Policy"] = "no-referrer"
        response.headers["Cache-Control"] = "no-store"
        return response

    async def websocket(self, websocket: WebSocket) -> None:
        """One websocket under the prefix: refused (1008) or pumped to and from viser."""
        if _cross_origin(websocket):
            await websocket.close(code=1008, reason="the 3D view is served to its own origin")
            return
        if await self._principal(_credential(websocket)) is None:
            await websocket.close(code=1008, reason="authentication required")
            return
        await self._relay(websocket)

    async def _relay(self, websocket: WebSocket) -> None:
        """Open viser's websocket and pump both ways (the caller has authenticated)."""
        port = self._upstream_port()
        if port is None:
            await _refuse_upstream(websocket, "the 3D view is not running")
            return
        offered = [Subprotocol(p) for p in websocket.scope.get("subprotocols", [])]
        try:
            upstream = await websockets.asyncio.client.connect(
                f"ws://{UPSTREAM_HOST}:{port}/",
                subprotocols=offered or None,
                compression=None,
                proxy=None,
                open_timeout=WS_OPEN_TIMEOUT_S,
                max_size=MAX_WS_MESSAGE_BYTES,
                user_agent_header=None,
            )
        except (OSError, TimeoutError, websockets.exceptions.WebSocketException) as exc:
            _log.warning("3D view: viser's websocket on port %d did not open: %r", port, exc)
            await _refuse_upstream(
                websocket, f"the 3D view (viser on {UPSTREAM_HOST}:{port}) is not answering"
            )
            return
        try:
            await websocket.accept(subprotocol=upstream.subprotocol)
            await _pump(websocket, upstream)
        finally:
            await upstream.close()


def _credential(connection: HTTPConnection) -> str | None:
    scheme, _, value = connection.headers.get("authorization", "").partition(" ")
    if scheme.lower() == "bearer" and value.strip():
        return value.strip()
    return connection.cookies.get(VIEW_COOKIE)


def _came_over_https(request: Request) -> bool:
    forwarded = request.headers.get("x-forwarded-proto", "").split(",")[0].strip().lower()
    return request.url.scheme == "https" or forwarded == "https"


def _cross_origin(websocket: WebSocket) -> bool:
    origin = websocket.headers.get("origin")
    if origin is None:  # not a browser: nothing to ride on
        return False
    netloc = urlsplit(origin).netloc.lower()
    hosts = (websocket.headers.get("host"), websocket.headers.get("x-forwarded-host"))
    return not any(h is not None and h.split(",")[0].strip().lower() == netloc for h in hosts)


def _location(request: Request, *, add_slash: bool) -> str:
    """The request's own path (plus a slash) and query without ``token``: a relative URL."""
    path = quote(request.url.path, safe="/") + ("/" if add_slash else "")
    kept = [(k, v) for k, v in request.query_params.multi_items() if k != "token"]
    return path + ("?" + urlencode(kept) if kept else "")


def _unauthorized(prefix: str) -> PlainTextResponse:
    return PlainTextResponse(
        _UNAUTHORIZED.format(prefix=prefix),
        status_code=401,
        headers={"WWW-Authenticate": "Bearer", "Cache-Control": "no-store"},
    )


def _bad_gateway(message: str) -> PlainTextResponse:
    return PlainTextResponse(message, status_code=502, headers={"Cache-Control": "no-store"})


class _TooLarge(Exception):
    """viser's answer exceeds MAX_ASSET_BYTES."""


async def _forward(
    request: Request, target: str, security: dict[str, str], *, inject: bytes | None = None
) -> Response:
    """viser's answer to ``target`` with the ``security`` headers; ``inject``: put this
    markup first in an HTML answer's ``<head>`` (asked for uncompressed)."""
    headers = {k: v for k in _REQUEST_HEADERS if (v := request.headers.get(k)) is not None}
    if inject is not None:
        headers["accept-encoding"] = "identity"
    try:
        async with httpx.AsyncClient(timeout=HTTP_TIMEOUT, trust_env=False) as client:
            upstream = await client.send(
                client.build_request("GET", target, headers=headers), stream=True
            )
            try:
                body = await _read_raw(upstream)
            finally:
                await upstream.aclose()
    except httpx.HTTPError as exc:
        _log.warning("3D view: viser did not answer %s: %r", target, exc)
        return _bad_gateway(
            f"the 3D view (viser on {urlsplit(target).netloc}) is not answering: "
            f"{type(exc).__name__}"
        )
    except _TooLarge:
        _log.warning("3D view: viser's answer to %s exceeds %d bytes", target, MAX_ASSET_BYTES)
        return _bad_gateway(f"the 3D view's answer is larger than {MAX_ASSET_BYTES} bytes")
    kept = {k: v for k in _RESPONSE_HEADERS if (v := upstream.headers.get(k)) is not None}
    html = kept.get("content-type", "").startswith("text/html")
    plain = kept.get("content-encoding", "identity").lower() == "identity"
    if inject is not None and html and plain:
        body, found = _HEAD_TAG.subn(lambda m: m.group(0) + inject, body, count=1)
        if found:
            kept.pop("etag", None)
    return Response(body, status_code=upstream.status_code, headers=kept | security)


async def _read_raw(upstream: httpx.Response) -> bytes:
    """The body as sent (still gzip-encoded if it was), bounded by MAX_ASSET_BYTES."""
    chunks: list[bytes] = []
    size = 0
    async for chunk in upstream.aiter_raw():
        size += len(chunk)
        if size > MAX_ASSET_BYTES:
            raise _TooLarge
        chunks.append(chunk)
    return b"".join(chunks)


async def _refuse_upstream(websocket: WebSocket, message: str) -> None:
    if "websocket.http.response" in websocket.scope.get("extensions", {}):
        await websocket.send_denial_response(_bad_gateway(message))
    else:
        await websocket.close(code=1011, reason=_short(message))


def _short(reason: str) -> str:
    """A close reason that fits a close frame (123 bytes of UTF-8)."""
    return reason.encode()[:_CLOSE_REASON_BYTES].decode(errors="ignore")


def _sendable(code: int | None, fallback: int) -> int:
    """A close code one may send: 1005 (none given) becomes 1000; no code, 1006 (dropped),
    1015 (TLS) or an unassigned code become ``fallback``."""
    if code == websockets.frames.CloseCode.NO_STATUS_RCVD:
        return 1000
    if code is None:
        return fallback
    if code in websockets.frames.EXTERNAL_CLOSE_CODES or 3000 <= code < 5000:
        return code
    return fallback


async def _browser_to_viser(
    websocket: WebSocket, upstream: websockets.asyncio.client.ClientConnection
) -> tuple[int, str]:
    """Forward the browser's frames until it disconnects; its close code and reason."""
    while True:
        message = await websocket.receive()
        if message["type"] == "websocket.disconnect":
            return int(message.get("code", 1000)), str(message.get("reason") or "")
        data = message.get("bytes")
        if data is None:
            data = message.get("text")
        if data is not None:
            await upstream.send(data)


async def _viser_to_browser(
    websocket: WebSocket, upstream: websockets.asyncio.client.ClientConnection
) -> None:
    """Forward viser's frames until it closes."""
    with contextlib.suppress(websockets.exceptions.ConnectionClosed):
        async for data in upstream:
            if isinstance(data, bytes):
                await websocket.send_bytes(data)
            else:
                await websocket.send_text(data)


async def _pump(websocket: WebSocket, upstream: websockets.asyncio.client.ClientConnection) -> None:
    """Both directions until either side ends, then close the other with its code."""
    from_browser = asyncio.create_task(_browser_to_viser(websocket, upstream))
    from_viser = asyncio.create_task(_viser_to_browser(websocket, upstream))
    try:
        done, _ = await asyncio.wait(
            (from_browser, from_viser), return_when=asyncio.FIRST_COMPLETED
        )
    finally:
        for task in (from_browser, from_viser):
            task.cancel()
        await asyncio.gather(from_browser, from_viser, return_exceptions=True)
    browser_gone: tuple[int, str] | None = None
    for ended in done:
        problem = ended.exception()
        if isinstance(problem, WebSocketDisconnect):
            browser_gone = (problem.code, problem.reason)
        elif problem is not None and not isinstance(
            problem, websockets.exceptions.ConnectionClosed
        ):
            _log.warning("3D view: websocket relay ended on %r", problem)
    if from_browser in done and from_browser.exception() is None:
        browser_gone = from_browser.result()
    if browser_gone is not None:
        browser_code, browser_reason = browser_gone
        await upstream.close(code=_sendable(browser_code, 1001), reason=_short(browser_reason))
        return
    viser_code = upstream.close_code
    reason = upstream.close_reason or ""
    if viser_code is None:
        reason = "the 3D view relay failed"
    elif viser_code == websockets.frames.CloseCode.ABNORMAL_CLOSURE:
        reason = "the 3D view's connection dropped"
    with contextlib.suppress(WebSocketDisconnect, RuntimeError):
        await websocket.close(code=_sendable(viser_code, 1011), reason=_short(reason))
