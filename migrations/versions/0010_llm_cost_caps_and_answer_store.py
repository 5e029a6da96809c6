"""LLM cost, caps and the answer store: per planner call its profile, cost in US dollars and whether it was
replayed; the cost summed per iteration and per job (NULL where no call had a price), per
job its replayed calls and why its loop stopped (a spending cap among the reasons); ``llm_answers``, the
recorded answers keyed by the sha256 of their request; ``experiments`` (POST /experiments) and the
``experiment_id`` of their jobs

Revision ID: 0010
Revises: 0009
"""

import sqlalchemy as sa
import sqlmodel
from alembic import op

revision = "0010"
down_revision = "0009"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "experiments",
        sa.Column("id", sqlmodel.sql.sqltypes.AutoString(length=32), nullable=False),
        sa.Column("created_at", sqlmodel.sql.sqltypes.UTCDateTime(), nullable=False),
        sa.Column("request", sa.JSON(), nullable=False),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_table(
        "llm_answers",
        sa.Column("key", sqlmodel.sql.sqltypes.AutoString(length=64), nullable=False),
        sa.Column("created_at", sqlmodel.sql.sqltypes.UTCDateTime(), nullable=False),
        sa.Column("request", sa.JSON(), nullable=False),
        sa.Column("text", sa.Text(), nullable=True),
        sa.Column("prompt_tokens", sa.Integer(), nullable=True),
        sa.Column("completion_tokens", sa.Integer(), nullable=True),
        sa.Column("cached_tokens", sa.Integer(), nullable=True),
        sa.Column("finish_reason", sqlmodel.sql.sqltypes.AutoString(length=32), nullable=True),
        sa.PrimaryKeyConstraint("key"),
    )
    with op.batch_alter_table("planner_calls", schema=None) as batch_op:
        batch_op.add_column(sa.Column("profile", sqlmodel.sql.sqltypes.AutoString(length=64), nullable=True))
        batch_op.add_column(sa.Column("cost_usd", sa.Float(), nullable=True))
        batch_op.add_column(sa.Column("replayed", sa.Boolean(), nullable=False, server_default=sa.false()))
    with op.batch_alter_table("iterations", schema=None) as batch_op:
        batch_op.add_column(sa.Column("cost_usd", sa.Float(), nullable=True))
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.add_column(sa.Column("cost_usd", sa.Float(), nullable=True))
        batch_op.add_column(sa.Column("cached_calls", sa.Integer(), nullable=False, server_default="0"))
        batch_op.add_column(sa.Column("experiment_id", sqlmodel.sql.sqltypes.AutoString(length=32), nullable=True))
        batch_op.create_index(batch_op.f("ix_jobs_experiment_id"), ["experiment_id"], unique=False)
        batch_op.create_foreign_key("fk_jobs_experiment_id", "experiments", ["experiment_id"], ["id"])
        batch_op.add_column(sa.Column("loop_stopped", sa.Text(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.drop_column("loop_stopped")
        batch_op.drop_column("cached_calls")
        batch_op.drop_constraint("fk_jobs_experiment_id", type_="foreignkey")
        batch_op.drop_index(batch_op.f("ix_jobs_experiment_id"))
        batch_op.drop_column("experiment_id")
        batch_op.drop_column("cost_usd")
    with op.batch_alter_table("iterations", schema=None) as batch_op:
        batch_op.drop_column("cost_usd")
    with op.batch_alter_table("planner_calls", schema=None) as batch_op:
        batch_op.drop_column("replayed")
        batch_op.drop_column("cost_usd")
        batch_op.drop_column("profile")
    op.drop_table("llm_answers")
    op.drop_table("experiments")
