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
import logging
import re
from collections.abc import Callable
from urllib.parse import quote, urlencode, urlsplit

import httpx
import websockets.asyncio.client
import websockets.exceptions
import websockets.frames
from fastapi import APIRouter, FastAPI, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import PlainTextResponse, RedirectResponse, Response
from sqlalchemy import Engine
from starlette.concurrency import run_in_threadpool
from starlette.requests import HTTPConnection
from websockets.typing import Subprotocol

from control.errors import InvalidInput
from server.auth import Principal, principal_for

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
_UNAUTHORIZED = (
    "authentication required for the 3D view: open {prefix}/?token=<token> once, or send "
    "'Authorization: Bearer <token>'"
)
_TOKEN_IN_QUERY = re.compile(r"([?&]token=)[^&\s\"'#]*", re.IGNORECASE)
_CLOSE_REASON_BYTES = 123

_log = logging.getLogger(__name__)


class RedactTokens(logging.Filter):
    """Replaces the value of every ``token=`` query parameter in a record by ``[redacted]``.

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
    return _TOKEN_IN_QUERY.sub(r"\1[redacted]", text)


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
    proxy = _ViewProxy(upstream_port_getter, engine_getter, prefix)
    router = APIRouter(tags=["3d-view"])
    for path in (prefix, prefix + "/{path:path}"):
        router.add_api_route(path, proxy.http, methods=["GET", "HEAD"], include_in_schema=False)
        router.add_api_websocket_route(path, proxy.websocket)
    app.include_router(router)


class _ViewProxy:
    """The routes' shared configuration (no state beyond it)."""

    def __init__(
        self,
        upstream_port_getter: Callable[[], int],
        engine_getter: Callable[[], Engine],
        prefix: str,
    ) -> None:
        self._port = upstream_port_getter
        self._engine = engine_getter
        self._prefix = prefix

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
        return await _forward(request, target)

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


async def _forward(request: Request, target: str) -> Response:
    headers = {k: v for k in _REQUEST_HEADERS if (v := request.headers.get(k)) is not None}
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
    return Response(body, status_code=upstream.status_code, headers=kept | _SECURITY_HEADERS)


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
