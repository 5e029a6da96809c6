"""iterations record the loop's state: agents replanned, tokens, priority levels and order changes

``n_replanned``, ``prompt_tokens`` and ``completion_tokens`` summarise the iteration's planner calls (filled
from them for the iterations already stored, where every agent was asked); ``priorities`` and ``raised`` are
the loop's priority levels and pair order changes in force after the iteration, which a resumed solve
continues with (empty for the iterations already stored: those solves ran without them).

Revision ID: 0003
Revises: 0002
"""

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("iterations", schema=None) as batch_op:
        batch_op.add_column(sa.Column("n_replanned", sa.Integer(), nullable=False, server_default="0"))
        batch_op.add_column(sa.Column("prompt_tokens", sa.Integer(), nullable=False, server_default="0"))
        batch_op.add_column(sa.Column("completion_tokens", sa.Integer(), nullable=False, server_default="0"))
        batch_op.add_column(sa.Column("priorities", sa.JSON(), nullable=True))
        batch_op.add_column(sa.Column("raised", sa.JSON(), nullable=True))
    iterations = sa.table(
        "iterations",
        sa.column("id", sa.Integer()),
        sa.column("n_replanned", sa.Integer()),
        sa.column("prompt_tokens", sa.Integer()),
        sa.column("completion_tokens", sa.Integer()),
    )
    calls = sa.table(
        "planner_calls",
        sa.column("iteration_id", sa.Integer()),
        sa.column("prompt_tokens", sa.Integer()),
        sa.column("completion_tokens", sa.Integer()),
    )
    mine = calls.c.iteration_id == iterations.c.id
    op.get_bind().execute(
        iterations.update().values(
            n_replanned=sa.select(sa.func.count()).where(mine).scalar_subquery(),
            prompt_tokens=sa.select(sa.func.coalesce(sa.func.sum(calls.c.prompt_tokens), 0))
            .where(mine)
            .scalar_subquery(),
            completion_tokens=sa.select(sa.func.coalesce(sa.func.sum(calls.c.completion_tokens), 0))
            .where(mine)
            .scalar_subquery(),
        )
    )


def downgrade() -> None:
    with op.batch_alter_table("iterations", schema=None) as batch_op:
        for name in ("raised", "priorities", "completion_tokens", "prompt_tokens", "n_replanned"):
            batch_op.drop_column(name)
