"""Treatment sessions name the telemetry ring their sequence numbers count on, so that an
orphaned worker's tail file (control.tail) can be matched to them at the next start
(server.tail_recovery).

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-13
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: str | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.add_column(
        "treatment_sessions", sa.Column("telemetry_ring", sa.String(length=64), nullable=True)
    )


def downgrade() -> None:
    with op.batch_alter_table("treatment_sessions") as batch:
        batch.drop_column("telemetry_ring")
