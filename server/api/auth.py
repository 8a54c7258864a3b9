"""Login, logout and who-am-I: ``/api/v1/auth/*``, with failed logins throttled.

* ``POST /api/v1/auth/login`` (name, password): a bearer token valid
  :data:`server.auth.LOGIN_TOKEN_LIFETIME`. A wrong name or password is a 401 with one
  message for both. After ``max_failures`` failures in ``window_s`` (5 in 60 s by default,
  :class:`server.auth.LoginRateLimits`) for the same user name, or from the same client
  address, the next attempt is refused with **429**, a ``Retry-After`` header [s] and a
  message saying which count was reached and how long to wait; its password is not checked.
  A successful login forgets the failures it explains (:class:`server.auth.LoginLimiter`).
* ``POST /api/v1/auth/logout``: revokes the token of the request.
* ``GET /api/v1/auth/me``: who the token belongs to.

The client address is ``request.client.host``: the TCP peer, or, when the peer is a trusted
reverse proxy, the address it put in ``X-Forwarded-For``. That rewrite is uvicorn's
(``forwarded_allow_ips``, fed from the console's trusted-proxies setting): this module never
reads ``X-Forwarded-For`` itself, so a client that is not the proxy cannot choose its own
address to escape the per-address count.

The counts live in memory, in the :class:`~server.auth.LoginLimiter` that
:func:`include_auth_routes` puts on ``app.state.login_limiter``: a restart forgets them (the
console runs one uvicorn worker, so one limiter sees every attempt).

What is logged: a failed or refused login is logged (user name, address, reason), never the
password; the token is returned in the response only.
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import APIRouter, FastAPI, HTTPException, Request, status
from pydantic import BaseModel, Field

from control.errors import InvalidInput
from server.auth import (
    LOGIN_TOKEN_LIFETIME,
    CurrentPrincipal,
    LoginLimiter,
    LoginRateLimits,
    login,
    revoke_bearer,
)

_log = logging.getLogger(__name__)

router = APIRouter(prefix="/api/v1/auth", tags=["auth"])

UNKNOWN_ADDRESS = "unknown"
"""The address counted when the ASGI server gives no client (never the case with uvicorn)."""


class LoginRequest(BaseModel):
    """A user name and password."""

    name: str = Field(min_length=1, max_length=64, examples=["operator1"])
    password: str = Field(min_length=1, max_length=1024)


def include_auth_routes(app: FastAPI, limits: LoginRateLimits | None = None) -> LoginLimiter:
    """Add the ``/api/v1/auth`` routes to ``app`` with a fresh limiter on
    ``app.state.login_limiter``; returns the limiter.

    Args:
        app: the console's app (its ``state.engine`` is read on each request).
        limits: the throttle's counts and window; None: 5 failures per 60 s.
    """
    limiter = LoginLimiter(limits)
    app.state.login_limiter = limiter
    app.include_router(router)
    return limiter


def client_address(request: Request) -> str:
    """The client's address as the ASGI server reports it (module docstring)."""
    return request.client.host if request.client is not None else UNKNOWN_ADDRESS


@router.post(
    "/login",
    responses={
        401: {"description": "wrong user name or password"},
        429: {"description": "too many failed logins; see Retry-After [s]"},
    },
)
def post_login(credentials: LoginRequest, request: Request) -> dict[str, Any]:
    """A bearer token for a user name and password (valid 12 h; failures throttled)."""
    limiter: LoginLimiter = request.app.state.login_limiter
    address = client_address(request)
    refusal = limiter.check(credentials.name, address)
    if refusal is not None:
        _log.warning("login refused for %r from %s: %s", credentials.name, address, refusal.reason)
        raise HTTPException(
            status.HTTP_429_TOO_MANY_REQUESTS,
            refusal.reason,
            headers={"Retry-After": str(refusal.retry_after_s)},
        )
    try:
        token, user = login(request.app.state.engine, credentials.name, credentials.password)
    except InvalidInput as exc:
        limiter.failed(credentials.name, address)
        _log.warning("failed login for %r from %s", credentials.name, address)
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, str(exc)) from None
    limiter.succeeded(credentials.name, address)
    return {
        "token": token,
        "token_type": "bearer",
        "expires_in_s": int(LOGIN_TOKEN_LIFETIME.total_seconds()),
        "user": {"name": user.name, "role": user.role},
    }


@router.post("/logout")
def post_logout(request: Request, principal: CurrentPrincipal) -> dict[str, Any]:
    """Revoke the bearer token of this request (a login token or an API token)."""
    revoke_bearer(request.app.state.engine, request)
    return {"revoked": True, "user": principal.name}


@router.get("/me")
def get_me(principal: CurrentPrincipal) -> dict[str, Any]:
    """Who the token belongs to."""
    return {"id": principal.user_id, "name": principal.name, "role": principal.role.value}
