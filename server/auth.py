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
"""

from __future__ import annotations

import secrets
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from datetime import timedelta
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from sqlalchemy import Engine
from sqlmodel import Session, select

from control.errors import InvalidInput
from server.db.events import append_event
from server.db.models import ApiToken, Role, User, utc_now
from server.security import hash_password, new_token, token_digest, verify_password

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
    """The caller a bearer token belongs to, or why it is refused (in words, for the 401)."""
    with Session(engine) as db:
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
        row.last_used_at = now
        db.add(row)
        db.commit()
        return Principal(user.id, user.name, Role(user.role))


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
