"""jobs say where the analysis of their final plans is: ``analysis_status``, ``analysis_message``, ``timings``

At large N a job is ``succeeded`` once its plans are stored and the CP analysis of its final plans follows:
``analysis_status`` is ``pending`` until it lands (``done``), or ``skipped`` or ``failed`` with
``analysis_message`` saying why. ``timings`` holds the seconds of each stage of the solve. Jobs that succeeded
before this revision had their analysis in the solve: ``done``.

Revision ID: 0009
Revises: 0008
"""

import sqlalchemy as sa
from alembic import op

revision = "0009"
down_revision = "0008"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.add_column(sa.Column("analysis_status", sa.String(length=16), nullable=True))
        batch_op.add_column(sa.Column("analysis_message", sa.Text(), nullable=True))
        batch_op.add_column(sa.Column("timings", sa.JSON(), nullable=True))
    op.execute("UPDATE jobs SET analysis_status = 'done' WHERE status = 'succeeded'")


def downgrade() -> None:
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.drop_column("timings")
        batch_op.drop_column("analysis_message")
        batch_op.drop_column("analysis_status")
