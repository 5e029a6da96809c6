"""iterations sized by agents x timesteps: CP factors in their own column, sparse conflict scores, compact constraints

- ``iterations.cp``: the analysis' CP factors (agents x R*, R* >= N), moved out of ``analysis`` (where "cp"
  becomes null), so the reads of the figures and of default documents leave them alone.
- ``conflict_scores`` of every stored analysis (iterations and ``jobs.final_analysis``): from each pair's whole
  CS series to its peak, the timestep of the peak and the count of timesteps above tau, at most
  ``MAX_SCORED_PAIRS`` pairs (highest peak first) and ``conflict_scores_omitted``. The series are
  ``rho_i * rho_j`` and the downgrade computes them again from ``rho``.
- ``constraints`` and ``next_constraints`` in the compact form of ``app.core.loop.compact`` (no text, reserved
  paths read from the iteration's positions, the constraints in force next referring to those given); the
  downgrade writes them out whole again, with their texts.

Revision ID: 0007
Revises: 0006
"""

import json

import numpy as np
import sqlalchemy as sa
from alembic import op

from app.core.loop.compact import encode_constraints, stored_constraints
from app.core.models import Constraint

revision = "0007"
down_revision = "0006"
branch_labels = None
depends_on = None

MAX_SCORED_PAIRS = 100  # app.core.models.MAX_SCORED_PAIRS when this revision was written


def _json(value):
    return json.loads(value) if isinstance(value, str) else value


def _sparse_scores(analysis: dict) -> dict:
    if "conflict_scores_omitted" in analysis:
        return analysis
    tau = analysis["params"]["tau"]
    pairs = []
    for pair in analysis.get("conflict_scores") or []:
        series = pair["scores"]
        peak = max(series)
        pairs.append(
            {
                "agents": pair["agents"],
                "peak": peak,
                "t": series.index(peak) + 1,
                "above": sum(1 for s in series if s > tau),
            }
        )
    pairs.sort(key=lambda p: -p["peak"])  # stable: pairs of one peak stay in agent order
    return {
        **analysis,
        "conflict_scores": pairs[:MAX_SCORED_PAIRS],
        "conflict_scores_omitted": max(0, len(pairs) - MAX_SCORED_PAIRS),
    }


def _series_scores(analysis: dict) -> dict:
    """The form before: the whole CS series of every pair with CS > tau at some timestep, in agent order."""
    rho = np.asarray(analysis["rho"], dtype=float)
    tau, ids = analysis["params"]["tau"], analysis["agent_ids"]
    pairs = []
    for a in range(len(ids) - 1):
        products = rho[a] * rho[a + 1 :]
        for b in np.flatnonzero((products > tau).any(axis=1)).tolist():
            pairs.append({"agents": [ids[a], ids[a + 1 + b]], "scores": products[b].tolist()})
    old = {k: v for k, v in analysis.items() if k != "conflict_scores_omitted"}
    return {**old, "conflict_scores": pairs}


def _tables():
    iterations = sa.table(
        "iterations",
        sa.column("id", sa.Integer()),
        sa.column("analysis", sa.JSON()),
        sa.column("cp", sa.JSON()),
        sa.column("constraints", sa.JSON()),
        sa.column("next_constraints", sa.JSON()),
    )
    jobs = sa.table("jobs", sa.column("id", sa.String()), sa.column("final_analysis", sa.JSON()))
    return iterations, jobs


def _rewrite_final_analyses(connection, jobs, rewrite) -> None:
    query = sa.select(jobs.c.id, jobs.c.final_analysis).where(jobs.c.final_analysis.is_not(None))
    for job_id, analysis in connection.execute(query).all():
        connection.execute(jobs.update().where(jobs.c.id == job_id).values(final_analysis=rewrite(_json(analysis))))


def upgrade() -> None:
    with op.batch_alter_table("iterations", schema=None) as batch_op:
        batch_op.add_column(sa.Column("cp", sa.JSON(), nullable=True))
    connection = op.get_bind()
    iterations, jobs = _tables()
    query = sa.select(iterations.c.id, iterations.c.analysis, iterations.c.constraints, iterations.c.next_constraints)
    for row_id, analysis, given, in_force in connection.execute(query).all():
        analysis = _sparse_scores(_json(analysis))
        cp, analysis = analysis.get("cp"), {**analysis, "cp": None}
        given, in_force = stored_constraints(analysis, _json(given) or [], _json(in_force) or [])
        positions, ids = analysis.get("positions") or [], analysis["agent_ids"]
        connection.execute(
            iterations.update()
            .where(iterations.c.id == row_id)
            .values(
                analysis=analysis,
                cp=cp,
                constraints=encode_constraints(given, [], positions, ids),
                next_constraints=encode_constraints(in_force, given, positions, ids),
            )
        )
    _rewrite_final_analyses(connection, jobs, _sparse_scores)


def _whole(constraints: list[Constraint]) -> list[dict]:
    return [c.model_dump(mode="json") for c in constraints]


def downgrade() -> None:
    connection = op.get_bind()
    iterations, jobs = _tables()
    query = sa.select(
        iterations.c.id, iterations.c.analysis, iterations.c.cp, iterations.c.constraints, iterations.c.next_constraints
    )
    for row_id, analysis, cp, given, in_force in connection.execute(query).all():
        analysis = _json(analysis)
        given, in_force = stored_constraints(analysis, _json(given) or [], _json(in_force) or [])
        analysis = _series_scores({**analysis, "cp": _json(cp) if cp is not None else analysis.get("cp")})
        connection.execute(
            iterations.update()
            .where(iterations.c.id == row_id)
            .values(analysis=analysis, constraints=_whole(given), next_constraints=_whole(in_force))
        )
    _rewrite_final_analyses(connection, jobs, _series_scores)
    with op.batch_alter_table("iterations", schema=None) as batch_op:
        batch_op.drop_column("cp")
