"""HF requests keep their manifest and the files of their upload.

``hf_requests`` gains ``manifest`` (the bundle's ``manifest.json``), ``uploads`` (the
accepted files: name, case, evaluation, SHA-256, size, artifact path) and ``uploaded_at``.
All three are nullable: requests made before this revision have none of them.

Self-contained like 0001 (plain SQLAlchemy types, no import of the service's models).

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-14
"""
from typing import Sequence, Union

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects import postgresql

revision: str = "0002"
down_revision: Union[str, Sequence[str], None] = "0001"
branch_labels: Union[str, Sequence[str], None] = None
depends_on: Union[str, Sequence[str], None] = None

_COLUMNS = ("manifest", "uploads", "uploaded_at")


def _json() -> sa.types.TypeEngine:
    return sa.JSON().with_variant(postgresql.JSONB(), "postgresql")


def upgrade() -> None:
    op.add_column("hf_requests", sa.Column("manifest", _json(), nullable=True))
    op.add_column("hf_requests", sa.Column("uploads", _json(), nullable=True))
    op.add_column("hf_requests", sa.Column("uploaded_at", sa.DateTime(timezone=True), nullable=True))


def downgrade() -> None:
    # plain ALTER TABLE ... DROP COLUMN (SQLite >= 3.35 has it): no table copy, so the
    # table's CHECK constraint and indexes stay as they are
    for name in reversed(_COLUMNS):
        op.drop_column("hf_requests", name)
