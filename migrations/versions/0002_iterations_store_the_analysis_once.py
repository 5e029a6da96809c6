"""iterations store their analysis once; jobs store the analysis of their final plans

An iteration's plans, positions, conflicts, residual conflicts, success and invalid actions were stored next
to its analysis, which holds all of them: those columns go (the downgrade fills them again from the
analysis). ``n_constraints`` lets the summaries skip the constraints JSON. ``jobs.final_analysis`` keeps the
analysis of the final plans, so figures of ``iteration=final`` need no new CP search.

Revision ID: 0002
Revises: 0001
"""

import json

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None

_COPIED = ("plans", "positions", "conflicts", "residual_conflicts", "success", "invalid_actions")


def _json(value):
    return json.loads(value) if isinstance(value, str) else value


def upgrade() -> None:
    with op.batch_alter_table("iterations", schema=None) as batch_op:
        batch_op.add_column(sa.Column("n_constraints", sa.Integer(), nullable=False, server_default="0"))
    connection = op.get_bind()
    iterations = sa.table(
        "iterations",
        sa.column("id", sa.Integer()),
        sa.column("constraints", sa.JSON()),
        sa.column("n_constraints", sa.Integer()),
    )
    for row_id, constraints in connection.execute(sa.select(iterations.c.id, iterations.c.constraints)).all():
        connection.execute(
            iterations.update().where(iterations.c.id == row_id).values(n_constraints=len(_json(constraints) or []))
        )
    with op.batch_alter_table("iterations", schema=None) as batch_op:
        for name in _COPIED:
            batch_op.drop_column(name)
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.add_column(sa.Column("final_analysis", sa.JSON(), nullable=True))


def _from_analysis(analysis: dict) -> dict:
    return {
        "plans": dict(zip(analysis["agent_ids"], analysis["actions"])),
        "positions": analysis.get("positions") or [],
        "conflicts": analysis.get("conflicts") or [],
        "residual_conflicts": analysis.get("residual_conflicts") or [],
        "success": (analysis.get("success") or {}).get("agents", {}),
        "invalid_actions": analysis.get("invalid_actions") or [],
    }


def downgrade() -> None:
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.drop_column("final_analysis")
    with op.batch_alter_table("iterations", schema=None) as batch_op:
        for name in _COPIED:
            batch_op.add_column(sa.Column(name, sa.JSON(), nullable=True))
    connection = op.get_bind()
    iterations = sa.table(
        "iterations",
        sa.column("id", sa.Integer()),
        sa.column("analysis", sa.JSON()),
        *(sa.column(name, sa.JSON()) for name in _COPIED),
    )
    for row_id, analysis in connection.execute(sa.select(iterations.c.id, iterations.c.analysis)).all():
        connection.execute(
            iterations.update().where(iterations.c.id == row_id).values(**_from_analysis(_json(analysis)))
        )
    with op.batch_alter_table("iterations", schema=None) as batch_op:
        for name in _COPIED:
            batch_op.alter_column(name, existing_type=sa.JSON(), nullable=False)
        batch_op.drop_column("n_constraints")
