"""planner error kinds and fallbacks: per planner call the kinds of error it met and its reasoning and cached
tokens; per iteration and per job the fallback plans and the errors by kind

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-21 18:20:00.000000
"""

import sqlalchemy as sa
from alembic import op

revision = "0008"
down_revision = "0007"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("planner_calls", schema=None) as batch_op:
        batch_op.add_column(sa.Column("reasoning_tokens", sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column("cached_tokens", sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column("error_kinds", sa.JSON(), nullable=True))

    with op.batch_alter_table("iterations", schema=None) as batch_op:
        batch_op.add_column(sa.Column("planner_fallbacks", sa.Integer(), nullable=False, server_default="0"))
        batch_op.add_column(sa.Column("planner_errors", sa.JSON(), nullable=True))

    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.add_column(sa.Column("reasoning_tokens", sa.Integer(), nullable=False, server_default="0"))
        batch_op.add_column(sa.Column("cached_tokens", sa.Integer(), nullable=False, server_default="0"))
        batch_op.add_column(sa.Column("planner_fallbacks", sa.Integer(), nullable=False, server_default="0"))
        batch_op.add_column(sa.Column("planner_errors", sa.JSON(), nullable=True))

    # The fallbacks of the calls stored before; their kinds of error were not recorded.
    op.execute(
        "UPDATE iterations SET planner_fallbacks ="
        " (SELECT count(c.fallback) FROM planner_calls c WHERE c.iteration_id = iterations.id)"
    )
    op.execute(
        "UPDATE jobs SET planner_fallbacks = (SELECT count(c.fallback) FROM planner_calls c WHERE c.job_id = jobs.id)"
    )


def downgrade() -> None:
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.drop_column("planner_errors")
        batch_op.drop_column("planner_fallbacks")
        batch_op.drop_column("cached_tokens")
        batch_op.drop_column("reasoning_tokens")

    with op.batch_alter_table("iterations", schema=None) as batch_op:
        batch_op.drop_column("planner_errors")
        batch_op.drop_column("planner_fallbacks")

    with op.batch_alter_table("planner_calls", schema=None) as batch_op:
        batch_op.drop_column("error_kinds")
        batch_op.drop_column("cached_tokens")
        batch_op.drop_column("reasoning_tokens")
