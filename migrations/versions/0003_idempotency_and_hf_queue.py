"""Idempotency keys of creating requests, and when an evaluation's HF task was queued.

``idempotency_keys`` (new): the ``Idempotency-Key`` a team sent with ``POST /v1/studies``,
``POST /v1/models``, ``POST /v1/datasets`` or ``POST /v1/hf-requests/{id}/results``, the
SHA-256 of that request and the id of what it created; ``UNIQUE(team_id, scope, key)``.

``evaluations.queued_at`` (new, nullable): when an HF task for the row was last sent to the
queue; the per-team limit of queued HF tasks counts it.

Self-contained like 0001 (plain SQLAlchemy types, no import of the service's models).

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-20
"""
from typing import Sequence, Union

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: Union[str, Sequence[str], None] = "0002"
branch_labels: Union[str, Sequence[str], None] = None
depends_on: Union[str, Sequence[str], None] = None


def upgrade() -> None:
    op.create_table(
        "idempotency_keys",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("team_id", sa.Integer(), nullable=False),
        sa.Column("scope", sa.String(length=32), nullable=False),
        sa.Column("key", sa.String(length=200), nullable=False),
        sa.Column("request_hash", sa.String(length=64), nullable=False),
        sa.Column("resource_id", sa.Integer(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), server_default=sa.func.now(), nullable=False),
        sa.ForeignKeyConstraint(["team_id"], ["teams.id"], name=op.f("fk_idempotency_keys_team_id_teams"),
                                ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_idempotency_keys")),
        sa.UniqueConstraint("team_id", "scope", "key", name=op.f("uq_idempotency_keys_team_id_scope_key")),
    )
    op.create_index(op.f("ix_idempotency_keys_team_id"), "idempotency_keys", ["team_id"], unique=False)
    op.add_column("evaluations", sa.Column("queued_at", sa.DateTime(timezone=True), nullable=True))


def downgrade() -> None:
    # plain ALTER TABLE ... DROP COLUMN (SQLite >= 3.35): the table's constraints stay as they are
    op.drop_column("evaluations", "queued_at")
    op.drop_index(op.f("ix_idempotency_keys_team_id"), table_name="idempotency_keys")
    op.drop_table("idempotency_keys")
