"""Users, API tokens and the audit log (administrators only).

* ``GET /api/v1/users``, ``POST /api/v1/users`` (name, role, password), ``POST
  /api/v1/users/{id}/disable`` and ``.../enable``: a disabled user cannot log in and every
  token of theirs is refused. An administrator cannot disable themselves (the console would
  lose its last way in).
* ``POST /api/v1/tokens`` (user, name): an API token for an integration, its secret shown in
  this response only; ``GET /api/v1/tokens`` lists them without secrets; ``DELETE
  /api/v1/tokens/{id}`` revokes one.
* ``GET /api/v1/audit`` (newest first, ``kind_prefix``, ``before_id`` pages back) and
  ``GET /api/v1/audit/verify``: the hash-chained event log and its verification.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, Request, status
from pydantic import BaseModel, Field
from sqlmodel import Session, col, select

from control.errors import InvalidInput
from server.api.params import Admin, RowId, RowIdField, RowIdQuery
from server.auth import LOGIN_TOKEN_NAME, Principal, add_user
from server.db.events import verify_chain
from server.db.models import ApiToken, EventLog, Role, User
from server.security import new_token

router = APIRouter(prefix="/api/v1", tags=["admin"])


class NewUser(BaseModel):
    """A user to create."""

    name: str = Field(min_length=1, max_length=64, examples=["operator1"])
    role: Role = Field(examples=["operator"])
    password: str = Field(min_length=1, max_length=1024)


class NewApiToken(BaseModel):
    """An API token to make for a user (usually an integration)."""

    user_id: RowIdField
    name: str = Field(min_length=1, max_length=48, examples=["hospital-ris"])


def _user_view(user: User) -> dict[str, Any]:
    return {
        "id": user.id,
        "name": user.name,
        "role": user.role,
        "disabled": user.disabled,
        "created_at": user.created_at.isoformat(),
    }


@router.get("/users")
def list_users(request: Request, admin: Admin) -> list[dict[str, Any]]:
    """Every user (no password hashes)."""
    with Session(request.app.state.engine) as db:
        return [_user_view(u) for u in db.exec(select(User).order_by(User.id))]  # type: ignore[arg-type]


@router.post("/users", status_code=status.HTTP_201_CREATED)
def create_user(body: NewUser, request: Request, admin: Admin) -> dict[str, Any]:
    """Create a user; 400 with the rule when the name is taken or the password is weak."""
    user = add_user(request.app.state.engine, body.name, body.role.value, body.password)
    return _user_view(user)


def _set_disabled(request: Request, admin: Principal, user_id: int, disabled: bool) -> User:
    if disabled and user_id == admin.user_id:
        raise InvalidInput("an administrator cannot disable themselves")
    with Session(request.app.state.engine) as db:
        user = db.get(User, user_id)
        if user is None:
            raise HTTPException(status.HTTP_404_NOT_FOUND, f"no user with id {user_id}")
        user.disabled = disabled
        db.add(user)
        db.commit()
        db.refresh(user)
        return user


@router.post("/users/{user_id}/disable")
def disable_user(user_id: RowId, request: Request, admin: Admin) -> dict[str, Any]:
    """Disable a user: no login, every token refused."""
    return _user_view(_set_disabled(request, admin, user_id, True))


@router.post("/users/{user_id}/enable")
def enable_user(user_id: RowId, request: Request, admin: Admin) -> dict[str, Any]:
    """Enable a disabled user again."""
    return _user_view(_set_disabled(request, admin, user_id, False))


def _token_view(token: ApiToken) -> dict[str, Any]:
    return {
        "id": token.id,
        "user_id": token.user_id,
        "name": token.name,
        "prefix": token.prefix,
        "created_at": token.created_at.isoformat(),
        "last_used_at": None if token.last_used_at is None else token.last_used_at.isoformat(),
        "revoked": token.revoked,
    }


@router.post("/tokens", status_code=status.HTTP_201_CREATED)
def create_token(body: NewApiToken, request: Request, admin: Admin) -> dict[str, Any]:
    """An API token; ``secret`` is in this response only (the server keeps its SHA-256)."""
    if body.name.startswith(LOGIN_TOKEN_NAME + "-"):
        raise InvalidInput(f"token names starting with {LOGIN_TOKEN_NAME!r}- are reserved")
    with Session(request.app.state.engine) as db:
        user = db.get(User, body.user_id)
        if user is None:
            raise HTTPException(status.HTTP_404_NOT_FOUND, f"no user with id {body.user_id}")
        taken = db.exec(
            select(ApiToken).where(ApiToken.user_id == body.user_id, ApiToken.name == body.name)
        ).first()
        if taken is not None:
            raise InvalidInput(f"user {user.name!r} has a token named {body.name!r} already")
        made = new_token()
        token = ApiToken(
            user_id=body.user_id, name=body.name, token_hash=made.digest, prefix=made.prefix
        )
        db.add(token)
        db.commit()
        db.refresh(token)
        return {**_token_view(token), "secret": made.secret}


@router.get("/tokens")
def list_tokens(request: Request, admin: Admin) -> list[dict[str, Any]]:
    """Every API token (no secrets, no digests)."""
    with Session(request.app.state.engine) as db:
        return [_token_view(t) for t in db.exec(select(ApiToken).order_by(ApiToken.id))]  # type: ignore[arg-type]


@router.delete("/tokens/{token_id}")
def revoke_token(token_id: RowId, request: Request, admin: Admin) -> dict[str, Any]:
    """Revoke a token: it is refused from now on."""
    with Session(request.app.state.engine) as db:
        token = db.get(ApiToken, token_id)
        if token is None:
            raise HTTPException(status.HTTP_404_NOT_FOUND, f"no API token with id {token_id}")
        token.revoked = True
        db.add(token)
        db.commit()
        db.refresh(token)
        return _token_view(token)


def _event_view(row: EventLog) -> dict[str, Any]:
    return {
        "id": row.id,
        "t_utc": row.t_utc.isoformat(),
        "user_id": row.user_id,
        "treatment_id": row.treatment_id,
        "kind": row.kind,
        "payload": row.payload,
        "hash": row.hash,
    }


@router.get("/audit")
def audit_log(
    request: Request,
    admin: Admin,
    kind_prefix: Annotated[str, Query(max_length=64)] = "",
    before_id: RowIdQuery = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 200,
) -> list[dict[str, Any]]:
    """The audit and event log, newest first (``before_id`` pages back)."""
    with Session(request.app.state.engine) as db:
        query = select(EventLog).order_by(col(EventLog.id).desc()).limit(limit)
        if kind_prefix:
            query = query.where(col(EventLog.kind).startswith(kind_prefix, autoescape=True))
        if before_id is not None:
            query = query.where(col(EventLog.id) < before_id)
        return [_event_view(row) for row in db.exec(query)]


@router.get("/audit/verify")
def audit_verify(request: Request, admin: Admin) -> dict[str, Any]:
    """Walk the whole hash chain: ``ok``, entries checked, the first bad entry and why, and the
    head hash (export it to anchor the log outside the database, docs/storage.md)."""
    with Session(request.app.state.engine) as db:
        verdict = verify_chain(db)
    return {
        "ok": verdict.ok,
        "rows": verdict.rows,
        "first_bad_id": verdict.first_bad_id,
        "reason": verdict.reason,
        "head_hash": verdict.head_hash,
    }
