"""LLM cost and profile: per planner call its profile, cached prompt tokens and cost in US dollars; the cost
summed per iteration and per job (NULL where no call had a price); per job why its loop stopped (a spending cap
among the reasons)

Revision ID: 0010
Revises: 0007
"""

import sqlalchemy as sa
import sqlmodel
from alembic import op

revision = "0010"
down_revision = "0007"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("planner_calls", schema=None) as batch_op:
        batch_op.add_column(sa.Column("profile", sqlmodel.sql.sqltypes.AutoString(length=64), nullable=True))
        batch_op.add_column(sa.Column("cached_tokens", sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column("cost_usd", sa.Float(), nullable=True))
    with op.batch_alter_table("iterations", schema=None) as batch_op:
        batch_op.add_column(sa.Column("cost_usd", sa.Float(), nullable=True))
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.add_column(sa.Column("cost_usd", sa.Float(), nullable=True))
        batch_op.add_column(sa.Column("loop_stopped", sa.Text(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.drop_column("loop_stopped")
        batch_op.drop_column("cost_usd")
    with op.batch_alter_table("iterations", schema=None) as batch_op:
        batch_op.drop_column("cost_usd")
    with op.batch_alter_table("planner_calls", schema=None) as batch_op:
        batch_op.drop_column("cost_usd")
        batch_op.drop_column("cached_tokens")
        batch_op.drop_column("profile")
