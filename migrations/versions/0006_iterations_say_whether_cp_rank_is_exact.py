"""iterations say whether their CP rank is exact: ``cp_rank_exact`` beside ``cp_rank`` in the summaries

False when the iteration's rank search ran out of its budget and ``cp_rank`` is the best upper bound found.
Filled from the stored analysis of the iterations already stored (NULL where it does not say).

Revision ID: 0006
Revises: 0005
"""

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("iterations", schema=None) as batch_op:
        batch_op.add_column(sa.Column("cp_rank_exact", sa.Boolean(), nullable=True))
    if op.get_bind().dialect.name == "postgresql":
        op.execute("UPDATE iterations SET cp_rank_exact = (analysis::jsonb ->> 'cp_rank_exact')::boolean")
    else:  # SQLite stores JSON booleans as 1 / 0
        op.execute("UPDATE iterations SET cp_rank_exact = json_extract(analysis, '$.cp_rank_exact')")


def downgrade() -> None:
    with op.batch_alter_table("iterations", schema=None) as batch_op:
        batch_op.drop_column("cp_rank_exact")
