"""Initial schema: teams, API keys, datasets, models, studies, iterations, evaluations,
HF requests, Pareto points.

Self-contained on purpose (plain SQLAlchemy types, no import of the service's models) so
that this revision keeps producing the same schema whatever the models become later. The
types are those the service's column types compile to: ``Real`` is DOUBLE PRECISION,
``JSONValue`` is JSONB on PostgreSQL and JSON on SQLite, ``UTCDateTime`` is TIMESTAMP WITH
TIME ZONE (see ``service/store/types.py``).

Revision ID: 0001
Revises:
Create Date: 2026-12-12
"""
from typing import Sequence, Union

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects import postgresql

revision: str = "0001"
down_revision: Union[str, Sequence[str], None] = None
branch_labels: Union[str, Sequence[str], None] = None
depends_on: Union[str, Sequence[str], None] = None


def _json() -> sa.types.TypeEngine:
    return sa.JSON().with_variant(postgresql.JSONB(), "postgresql")


def _ts(name: str, nullable: bool = True, default_now: bool = False) -> sa.Column:
    return sa.Column(
        name, sa.DateTime(timezone=True), nullable=nullable,
        server_default=sa.func.now() if default_now else None,
    )


def _created() -> sa.Column:
    return _ts("created_at", nullable=False, default_now=True)


def _updated() -> sa.Column:
    return _ts("updated_at", nullable=False, default_now=True)


def _id() -> sa.Column:
    return sa.Column("id", sa.Integer(), nullable=False)


def _fk(column: str, table: str, source: str, ondelete: str) -> sa.ForeignKeyConstraint:
    return sa.ForeignKeyConstraint(
        [column], [f"{table}.id"], name=op.f(f"fk_{source}_{column}_{table}"), ondelete=ondelete
    )


def _check(table: str, column: str, values: Sequence[str]) -> sa.CheckConstraint:
    allowed = ", ".join(f"'{v}'" for v in values)
    return sa.CheckConstraint(f"{column} IN ({allowed})", name=op.f(f"ck_{table}_{column}"))


def _index(table: str, *columns: str) -> None:
    op.create_index(op.f(f"ix_{table}_{'_'.join(columns)}"), table, list(columns), unique=False)


MODEL_STATUS = ("queued", "running", "done", "failed")
STUDY_STATUS = ("queued", "running", "awaiting_hf", "done", "failed", "cancelled")
EVAL_STATE = ("pending", "running", "done", "failed")


def upgrade() -> None:
    op.create_table(
        "teams",
        _id(),
        sa.Column("name", sa.String(length=100), nullable=False),
        _created(),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_teams")),
        sa.UniqueConstraint("name", name=op.f("uq_teams_name")),
    )

    op.create_table(
        "api_keys",
        _id(),
        sa.Column("team_id", sa.Integer(), nullable=False),
        sa.Column("key_hash", sa.String(length=64), nullable=False),
        sa.Column("prefix", sa.String(length=16), nullable=False),
        sa.Column("label", sa.String(length=100), nullable=True),
        _created(),
        _ts("revoked_at"),
        _fk("team_id", "teams", "api_keys", "CASCADE"),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_api_keys")),
        sa.UniqueConstraint("key_hash", name=op.f("uq_api_keys_key_hash")),
    )
    _index("api_keys", "team_id")

    op.create_table(
        "datasets",
        _id(),
        sa.Column("team_id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("kind", sa.String(length=16), nullable=False),
        _created(),
        _check("datasets", "kind", ("openfast", "csv")),
        _fk("team_id", "teams", "datasets", "CASCADE"),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_datasets")),
    )
    _index("datasets", "team_id")

    op.create_table(
        "dataset_files",
        _id(),
        sa.Column("dataset_id", sa.Integer(), nullable=False),
        sa.Column("position", sa.Integer(), nullable=False),
        sa.Column("filename", sa.String(length=255), nullable=False),
        sa.Column("format", sa.String(length=16), nullable=False),
        sa.Column("artifact_path", sa.String(length=500), nullable=False),
        sa.Column("sha256", sa.String(length=64), nullable=False),
        sa.Column("size_bytes", sa.BigInteger(), nullable=False),
        sa.Column("channels", _json(), nullable=False),
        sa.Column("n_samples", sa.Integer(), nullable=False),
        sa.Column("dt", sa.Double(), nullable=False),
        sa.Column("duration", sa.Double(), nullable=False),
        sa.Column("mean_wind", sa.Double(), nullable=True),
        _fk("dataset_id", "datasets", "dataset_files", "CASCADE"),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_dataset_files")),
        sa.UniqueConstraint("dataset_id", "position", name=op.f("uq_dataset_files_dataset_id_position")),
    )
    _index("dataset_files", "dataset_id")
    _index("dataset_files", "sha256")

    op.create_table(
        "dfsm_models",
        _id(),
        sa.Column("team_id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("dataset_id", sa.Integer(), nullable=True),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("spec", _json(), nullable=False),
        sa.Column("fit_report", _json(), nullable=True),
        sa.Column("artifact_path", sa.String(length=500), nullable=True),
        sa.Column("fingerprint", sa.String(length=128), nullable=True),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("attempts", sa.Integer(), server_default="0", nullable=False),
        sa.Column("claimed_by", sa.String(length=200), nullable=True),
        _ts("heartbeat_at"),
        _ts("started_at"),
        _ts("finished_at"),
        _created(),
        _updated(),
        _check("dfsm_models", "status", MODEL_STATUS),
        _fk("dataset_id", "datasets", "dfsm_models", "SET NULL"),
        _fk("team_id", "teams", "dfsm_models", "CASCADE"),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_dfsm_models")),
    )
    _index("dfsm_models", "dataset_id")
    _index("dfsm_models", "team_id")

    op.create_table(
        "studies",
        _id(),
        sa.Column("team_id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("kind", sa.String(length=16), nullable=False),
        sa.Column("fidelity", sa.String(length=16), nullable=False),
        sa.Column("model_id", sa.Integer(), nullable=True),
        sa.Column("spec", _json(), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("progress", _json(), nullable=False),
        sa.Column("optimizer_state", _json(), nullable=True),
        sa.Column("state_version", sa.Integer(), server_default="0", nullable=False),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("attempts", sa.Integer(), server_default="0", nullable=False),
        sa.Column("claimed_by", sa.String(length=200), nullable=True),
        _ts("heartbeat_at"),
        _ts("started_at"),
        _ts("finished_at"),
        _created(),
        _updated(),
        _check("studies", "kind", ("controller", "ccd")),
        _check("studies", "fidelity", ("low", "high", "multi")),
        _check("studies", "status", STUDY_STATUS),
        _fk("model_id", "dfsm_models", "studies", "SET NULL"),
        _fk("team_id", "teams", "studies", "CASCADE"),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_studies")),
    )
    _index("studies", "model_id")
    _index("studies", "status", "heartbeat_at")
    _index("studies", "team_id")

    op.create_table(
        "evaluations",
        _id(),
        sa.Column("team_id", sa.Integer(), nullable=False),
        sa.Column("study_id", sa.Integer(), nullable=True),
        sa.Column("fidelity", sa.String(length=16), nullable=False),
        sa.Column("design_point", _json(), nullable=False),
        sa.Column("load_case", _json(), nullable=False),
        sa.Column("backend", sa.String(length=64), nullable=False),
        sa.Column("backend_version", sa.String(length=64), nullable=False),
        sa.Column("content_key", sa.String(length=64), nullable=False),
        sa.Column("state", sa.String(length=16), nullable=False),
        sa.Column("attempts", sa.Integer(), server_default="0", nullable=False),
        sa.Column("reason", sa.Text(), nullable=True),
        sa.Column("metrics", _json(), nullable=True),
        sa.Column("artifacts", _json(), nullable=True),
        sa.Column("claimed_by", sa.String(length=200), nullable=True),
        _ts("heartbeat_at"),
        _ts("started_at"),
        _ts("finished_at"),
        _created(),
        _updated(),
        _check("evaluations", "fidelity", ("low", "high")),
        _check("evaluations", "state", EVAL_STATE),
        _fk("study_id", "studies", "evaluations", "SET NULL"),
        _fk("team_id", "teams", "evaluations", "CASCADE"),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_evaluations")),
        sa.UniqueConstraint("team_id", "content_key", name=op.f("uq_evaluations_team_id_content_key")),
    )
    _index("evaluations", "state", "heartbeat_at")
    _index("evaluations", "study_id")
    _index("evaluations", "team_id")

    op.create_table(
        "hf_requests",
        _id(),
        sa.Column("study_id", sa.Integer(), nullable=False),
        sa.Column("evaluation_ids", _json(), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("bundle_path", sa.String(length=500), nullable=True),
        _created(),
        _updated(),
        _check("hf_requests", "status", ("pending", "uploaded", "done")),
        _fk("study_id", "studies", "hf_requests", "CASCADE"),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_hf_requests")),
    )
    _index("hf_requests", "study_id")

    op.create_table(
        "iterations",
        _id(),
        sa.Column("study_id", sa.Integer(), nullable=False),
        sa.Column("index", sa.Integer(), nullable=False),
        sa.Column("center", _json(), nullable=False),
        sa.Column("radius", sa.Double(), nullable=False),
        sa.Column("ratio", sa.Double(), nullable=True),
        sa.Column("accepted", sa.Boolean(), nullable=False),
        sa.Column("merit", sa.Double(), nullable=True),
        sa.Column("payload", _json(), nullable=False),
        _created(),
        _fk("study_id", "studies", "iterations", "CASCADE"),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_iterations")),
        sa.UniqueConstraint("study_id", "index", name=op.f("uq_iterations_study_id_index")),
    )
    _index("iterations", "study_id")

    op.create_table(
        "pareto_points",
        _id(),
        sa.Column("study_id", sa.Integer(), nullable=False),
        sa.Column("label", sa.String(length=100), nullable=False),
        sa.Column("x", _json(), nullable=False),
        sa.Column("objectives", _json(), nullable=False),
        _created(),
        _fk("study_id", "studies", "pareto_points", "CASCADE"),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_pareto_points")),
        sa.UniqueConstraint("study_id", "label", name=op.f("uq_pareto_points_study_id_label")),
    )
    _index("pareto_points", "study_id")


def downgrade() -> None:
    # Dropping a table drops its indexes and constraints on both databases.
    for table in (
        "pareto_points",
        "iterations",
        "hf_requests",
        "evaluations",
        "studies",
        "dfsm_models",
        "dataset_files",
        "datasets",
        "api_keys",
        "teams",
    ):
        op.drop_table(table)
