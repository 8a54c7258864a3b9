"""Types shared by the routes: row ids and the role requirements.

A row id is a positive 64-bit integer (SQLite's INTEGER and PostgreSQL's BIGINT): anything
larger is refused with a 422 that says so, instead of overflowing the database driver.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Path, Query
from pydantic import Field

from server.auth import Principal, require
from server.db.models import Role

MAX_ROW_ID = 2**63 - 1
"""The largest id a row can have (signed 64-bit)."""

RowId = Annotated[int, Path(ge=1, le=MAX_ROW_ID, description="a row id, 1 to 2^63-1")]
"""A row id in the URL path."""

RowIdQuery = Annotated[int | None, Query(ge=1, le=MAX_ROW_ID, description="a row id, 1 to 2^63-1")]
"""An optional row id in the query string (a filter)."""

RowIdField = Annotated[int, Field(ge=1, le=MAX_ROW_ID, examples=[1])]
"""A row id in a request body."""

Admin = Annotated[Principal, Depends(require([Role.ADMIN]))]
"""Administrators only."""

Operator = Annotated[Principal, Depends(require([Role.ADMIN, Role.OPERATOR]))]
"""The clinical roles: administrators and operators (motion, calibration, registration)."""

Writer = Annotated[Principal, Depends(require([Role.ADMIN, Role.OPERATOR, Role.INTEGRATION]))]
"""The roles that create subjects, targets and sessions (integrations included)."""

Reader = Annotated[Principal, Depends(require(Role))]
"""Every role."""
