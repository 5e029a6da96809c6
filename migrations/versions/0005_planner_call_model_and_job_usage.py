"""planner call model and job usage: the model of each planner call, and per job its calls and tokens

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-13 18:42:02.066000
"""

import sqlalchemy as sa
import sqlmodel
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.add_column(sa.Column("planner_calls", sa.Integer(), nullable=False, server_default="0"))
        batch_op.add_column(sa.Column("prompt_tokens", sa.Integer(), nullable=False, server_default="0"))
        batch_op.add_column(sa.Column("completion_tokens", sa.Integer(), nullable=False, server_default="0"))

    with op.batch_alter_table("planner_calls", schema=None) as batch_op:
        batch_op.add_column(sa.Column("model", sqlmodel.sql.sqltypes.AutoString(length=200), nullable=True))

    op.execute(
        "UPDATE jobs SET"
        " planner_calls = (SELECT count(*) FROM planner_calls c WHERE c.job_id = jobs.id),"
        " prompt_tokens = (SELECT coalesce(sum(c.prompt_tokens), 0) FROM planner_calls c WHERE c.job_id = jobs.id),"
        " completion_tokens = (SELECT coalesce(sum(c.completion_tokens), 0) FROM planner_calls c"
        " WHERE c.job_id = jobs.id)"
    )


def downgrade() -> None:
    with op.batch_alter_table("planner_calls", schema=None) as batch_op:
        batch_op.drop_column("model")

    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.drop_column("completion_tokens")
        batch_op.drop_column("prompt_tokens")
        batch_op.drop_column("planner_calls")
