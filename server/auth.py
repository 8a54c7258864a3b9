"""Who is asking: users, their roles, login, bearer tokens, and the first administrator.

* Every route but ``/api/v1/health`` and ``/api/v1/auth/login`` needs a bearer token
  (``Authorization: Bearer cp_...``): a login token (made by logging in, valid
  ``LOGIN_TOKEN_LIFETIME``) or an API token an administrator made for an integration.
  Tokens are stored as SHA-256 digests only (server.security).
* Roles: ``admin`` (users, tokens, limits), ``operator`` (runs sessions and moves the robot),
  ``reviewer`` (reads sessions), ``integration`` (reads and schedules; never moves the robot).
  :func:`require` builds the FastAPI dependency for a set of roles.
* On first start with no user, :func:`ensure_admin` creates ``admin`` with the password from
  ``COILPILOT_ADMIN_PASSWORD`` or a generated one, returned once to be printed.
* Failed logins are throttled by :class:`LoginLimiter` (per user name and per client address,
  in memory: the route is in server.api.auth).
"""

from __future__ import annotations

import logging
import math
import secrets
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from datetime import timedelta
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from sqlalchemy import Engine
from sqlalchemy.exc import OperationalError
from sqlmodel import Session, select

from control.errors import InvalidInput
from server.db.engine import quick
from server.db.events import append_event
from server.db.models import ApiToken, Role, User, utc_now
from server.security import hash_password, new_token, token_digest, verify_password

_log = logging.getLogger("uvicorn.error")

LAST_USED_RESOLUTION = timedelta(minutes=1)
"""A token's ``last_used_at`` is stored at most this often: every request authenticates (the
lock holder's heartbeat three times a second), and a write per request would contend with the
recorder; and a failure to store it (the database locked or its disk full) never refuses the
request, so that STOP and the heartbeat work while the database cannot be written."""
LOGIN_TOKEN_LIFETIME = timedelta(hours=12)
"""A login token's life: one working day; the browser logs in again after it."""

LOGIN_TOKEN_NAME = "login"


@dataclass(frozen=True)
class Principal:
    """The authenticated caller: user id, name and role."""

    user_id: int
    name: str
    role: Role


def add_user(engine: Engine, name: str, role: str, password: str | None) -> User:
    """Create a user (the password checked against the policy, stored as a hash).

    Raises:
        InvalidInput: a bad name or role, a weak password, or the name is taken.
    """
    name = name.strip()
    if not name or len(name) > 64 or not name.replace("-", "").replace("_", "").isalnum():
        raise InvalidInput(f"user name must be 1-64 letters, digits, '-' or '_', got {name!r}")
    try:
        chosen = Role(role)
    except ValueError:
        allowed = ", ".join(r.value for r in Role)
        raise InvalidInput(f"role must be one of {allowed}, got {role!r}") from None
    hashed = None if password is None else hash_password(password)
    with Session(engine) as db:
        if db.exec(select(User).where(User.name == name)).first() is not None:
            raise InvalidInput(f"a user named {name!r} exists already")
        user = User(name=name, role=chosen.value, password_hash=hashed)
        db.add(user)
        db.commit()
        db.refresh(user)
        return user


def ensure_admin(engine: Engine, password: str | None) -> str | None:
    """With no user at all, create ``admin``; return the generated password (None if the
    password was given or users exist)."""
    with Session(engine) as db:
        if db.exec(select(User)).first() is not None:
            return None
    generated = None
    if not password:
        generated = password = secrets.token_urlsafe(15)
    add_user(engine, "admin", Role.ADMIN.value, password)
    return generated


def login(engine: Engine, name: str, password: str) -> tuple[str, User]:
    """A fresh login token for a correct name and password.

    Raises:
        InvalidInput: the name or password is wrong, or the user is disabled (one message
            for all three: it must not tell which).
    """
    with Session(engine) as db:
        user = db.exec(select(User).where(User.name == name)).first()
        if (
            user is None
            or user.disabled
            or user.password_hash is None
            or not verify_password(user.password_hash, password)
        ):
            raise InvalidInput("wrong user name or password")
        token = new_token()
        if user.id is None:  # a stored row always has one
            raise InvalidInput("wrong user name or password")
        db.add(
            ApiToken(
                user_id=user.id,
                name=f"{LOGIN_TOKEN_NAME}-{token.prefix}",
                token_hash=token.digest,
                prefix=token.prefix,
            )
        )
        db.commit()
        db.refresh(user)
        return token.secret, user


def principal_for(engine: Engine, secret: str) -> Principal | None:
    """The caller a bearer token belongs to, or None (unknown, revoked, expired, disabled)."""
    found = authenticate(engine, secret)
    return found if isinstance(found, Principal) else None


def authenticate(engine: Engine, secret: str) -> Principal | str:
    """The caller a bearer token belongs to, or why it is refused (in words, for the 401).

    Never waits behind a writer (:func:`server.db.engine.quick`): STOP and the heartbeat
    authenticate while another program holds the database's write lock."""
    with Session(quick(engine)) as db:
        row = db.exec(select(ApiToken).where(ApiToken.token_hash == token_digest(secret))).first()
        if row is None:
            return "this token is not known to the console"
        if row.revoked:
            return "this token was revoked (logged out, or by an administrator)"
        now = utc_now()
        if (
            row.name.startswith(LOGIN_TOKEN_NAME + "-")
            and now - row.created_at > LOGIN_TOKEN_LIFETIME
        ):
            hours = LOGIN_TOKEN_LIFETIME.total_seconds() / 3600
            return f"this login expired ({hours:g} h after it was made): log in again"
        user = db.get(User, row.user_id)
        if user is None or user.id is None:
            return "this token's user does not exist"
        if user.disabled:
            return f"user {user.name} is disabled (an administrator can enable them)"
        principal = Principal(user.id, user.name, Role(user.role))
        last = row.last_used_at
        if last is None or now - last >= LAST_USED_RESOLUTION:
            row.last_used_at = now
            db.add(row)
            try:
                db.commit()
            except OperationalError as exc:  # the database locked or its disk full
                db.rollback()
                _log.warning("token %s: last use not stored (%s)", row.prefix, exc.orig)
        return principal


def _bearer(request: Request) -> str | None:
    header = request.headers.get("authorization", "")
    scheme, _, value = header.partition(" ")
    return value.strip() if scheme.lower() == "bearer" and value.strip() else None


def current_principal(request: Request) -> Principal:
    """FastAPI dependency: the authenticated caller, or 401."""
    secret = _bearer(request)
    engine: Engine = request.app.state.engine
    if secret is None:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "authentication required: send 'Authorization: Bearer <token>' (POST "
            "/api/v1/auth/login gives one)",
            headers={"WWW-Authenticate": "Bearer"},
        )
    found = authenticate(engine, secret)
    if not isinstance(found, Principal):
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            f"authentication refused: {found}",
            headers={"WWW-Authenticate": "Bearer"},
        )
    return found


CurrentPrincipal = Annotated[Principal, Depends(current_principal)]


def revoke_bearer(engine: Engine, request: Request) -> None:
    """Revoke the token that authenticated ``request`` (logout), with an event in the log."""
    secret = _bearer(request)
    if secret is None:
        return
    with Session(engine) as db:
        row = db.exec(select(ApiToken).where(ApiToken.token_hash == token_digest(secret))).first()
        if row is None or row.revoked:
            return
        row.revoked = True
        db.add(row)
        append_event(
            db,
            kind="auth.logout",
            payload={"token_id": row.id, "prefix": row.prefix},
            user_id=row.user_id,
        )
        db.commit()


def require(roles: Iterable[Role]) -> Callable[[Principal], Principal]:
    """A dependency that lets only ``roles`` through (403 with the roles allowed otherwise)."""
    allowed = frozenset(roles)
    names = ", ".join(sorted(r.value for r in allowed))

    def check(principal: CurrentPrincipal) -> Principal:
        if principal.role not in allowed:
            raise HTTPException(
                status.HTTP_403_FORBIDDEN,
                f"role {principal.role.value} may not do this; allowed: {names}",
            )
        return principal

    return check


@dataclass(frozen=True)
class LoginRateLimits:
    """How many failed logins are allowed before the next attempt is refused unchecked.

    Attributes:
        max_failures: failures allowed in one window, per user name and per client address
            (the next attempt is refused with its retry time once either count reaches it).
        window_s: length of the sliding window [s].
        max_tracked: most user names plus addresses remembered at once; beyond it the
            expired ones are dropped, then the oldest (bounds the memory an attacker sending
            random names can take).
    """

    max_failures: int = 5
    window_s: float = 60.0
    max_tracked: int = 10_000

    def __post_init__(self) -> None:
        if isinstance(self.max_failures, bool) or not 1 <= self.max_failures <= 1000:
            raise InvalidInput(f"max_failures must be 1-1000, got {self.max_failures!r}")
        if not math.isfinite(self.window_s) or not 1.0 <= self.window_s <= 86_400.0:
            raise InvalidInput(f"window_s must be 1-86400 s, got {self.window_s!r}")
        if isinstance(self.max_tracked, bool) or not 2 <= self.max_tracked <= 10_000_000:
            raise InvalidInput(f"max_tracked must be 2-10000000, got {self.max_tracked!r}")


@dataclass(frozen=True)
class LoginRefusal:
    """Why an attempt is refused before its password is checked.

    Attributes:
        retry_after_s: whole seconds until the oldest counted failure leaves the window.
        reason: the sentence for the HTTP 429 (names the user name or the address, the count
            and the wait; never a password).
    """

    retry_after_s: int
    reason: str


@dataclass
class _Failures:
    """Failure times [s, monotonic] of one key, oldest first, with the user name of each."""

    times: deque[tuple[float, str]] = field(default_factory=deque)


class LoginLimiter:
    """Sliding-window count of failed logins per user name and per client address.

    In memory, one per app (a restart forgets every count; with one uvicorn worker that is
    the whole console). Thread-safe (the login route runs in the thread pool).

    * :meth:`check` before the password is verified: a :class:`LoginRefusal` when the user
      name, or the address, has ``max_failures`` failures in the last ``window_s``; the
      password is then not checked at all, and the refused attempt is not counted (the lock
      ends ``window_s`` after the failures, however often one retries).
    * :meth:`failed` after a wrong name or password: counted for the name and the address.
    * :meth:`succeeded` after a correct login: the name's failures are forgotten, and so are
      the address's failures *for that name* (the typos the login explains); failures the
      address made on other names stay counted, so an attacker cannot clear their count by
      logging into an account of their own.

    User names are compared case-folded (``Admin`` and ``admin`` share one count).
    """

    def __init__(
        self,
        limits: LoginRateLimits | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.limits = limits or LoginRateLimits()
        self._clock = clock
        self._lock = threading.Lock()
        self._by_name: dict[str, _Failures] = {}
        self._by_address: dict[str, _Failures] = {}

    def check(self, name: str, address: str) -> LoginRefusal | None:
        """None if this attempt may check its password, else why not (class docstring)."""
        key = _name_key(name)
        now = self._clock()
        with self._lock:
            for table, table_key, label in (
                (self._by_name, key, f"for user name {name.strip()[:64]!r}"),
                (self._by_address, address, f"from address {address}"),
            ):
                found = table.get(table_key)
                if found is None:
                    continue
                self._expire(found, now)
                if len(found.times) >= self.limits.max_failures:
                    oldest = found.times[-self.limits.max_failures][0]
                    wait = max(1, math.ceil(oldest + self.limits.window_s - now))
                    return LoginRefusal(
                        wait,
                        f"too many failed logins {label} ({len(found.times)} in the last "
                        f"{self.limits.window_s:g} s): try again in {wait} s",
                    )
        return None

    def failed(self, name: str, address: str) -> None:
        """Count one failed attempt for ``name`` and ``address``."""
        key = _name_key(name)
        now = self._clock()
        with self._lock:
            for table, table_key in ((self._by_name, key), (self._by_address, address)):
                found = table.get(table_key)
                if found is None:
                    self._make_room(table, now)
                    found = table[table_key] = _Failures()
                self._expire(found, now)
                found.times.append((now, key))

    def succeeded(self, name: str, address: str) -> None:
        """Forget ``name``'s failures and ``address``'s failures on ``name``."""
        key = _name_key(name)
        with self._lock:
            self._by_name.pop(key, None)
            found = self._by_address.get(address)
            if found is not None:
                found.times = deque(entry for entry in found.times if entry[1] != key)
                if not found.times:
                    del self._by_address[address]

    def tracked(self) -> int:
        """User names plus addresses remembered now (for tests and diagnostics)."""
        with self._lock:
            return len(self._by_name) + len(self._by_address)

    def _expire(self, found: _Failures, now: float) -> None:
        horizon = now - self.limits.window_s
        while found.times and found.times[0][0] <= horizon:
            found.times.popleft()

    def _make_room(self, table: dict[str, _Failures], now: float) -> None:
        """Keep each table under half of ``max_tracked``: expired keys first, then oldest."""
        if len(table) < self.limits.max_tracked // 2:
            return
        for table_key, found in list(table.items()):
            self._expire(found, now)
            if not found.times:
                del table[table_key]
        while len(table) >= self.limits.max_tracked // 2:
            del table[next(iter(table))]


def _name_key(name: str) -> str:
    return name.strip().casefold()
