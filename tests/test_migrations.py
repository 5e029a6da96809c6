"""The Alembic migrations build exactly the schema of the models, and SQLite runs with WAL and foreign keys."""

from __future__ import annotations

import json

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from conftest import sqlite_url
from sqlalchemy import inspect, text
from sqlmodel import SQLModel

from app.service import models  # noqa: F401
from app.service.db import make_engine, upgrade_database


def test_migrated_schema_matches_the_models(database_path):
    url = upgrade_database(sqlite_url(database_path))
    engine = make_engine(url)
    with engine.connect() as connection:
        diffs = compare_metadata(MigrationContext.configure(connection), SQLModel.metadata)
    engine.dispose()
    assert diffs == []


def test_upgrade_twice_is_harmless_and_makes_the_tables(database_path):
    url = sqlite_url(database_path)
    upgrade_database(url)
    upgrade_database(url)
    engine = make_engine(url)
    assert {"jobs", "iterations", "planner_calls", "alembic_version"} <= set(inspect(engine).get_table_names())
    engine.dispose()


def test_sqlite_connections_use_wal_and_foreign_keys(database_path):
    engine = make_engine(sqlite_url(database_path))
    with engine.connect() as connection:
        assert connection.execute(text("PRAGMA journal_mode")).scalar() == "wal"
        assert connection.execute(text("PRAGMA foreign_keys")).scalar() == 1
    engine.dispose()


def test_the_database_directory_is_created(tmp_path):
    url = sqlite_url(tmp_path / "new" / "dir" / "db.sqlite")
    upgrade_database(url)
    assert (tmp_path / "new" / "dir" / "db.sqlite").is_file()


def test_0002_keeps_stored_iterations_and_gives_them_back_on_downgrade(database_path):
    """A database written before 0002 (an iteration's positions, conflicts, ... next to its analysis) reads
    the same after the upgrade, and the downgrade restores those columns from the analysis."""
    from alembic import command

    from app.core.instances import preset
    from app.core.tensor.analysis import analyze
    from app.service.db import alembic_config
    from app.service.repository import Repository

    url = sqlite_url(database_path)
    command.upgrade(alembic_config(url), "0001")
    instance = preset("medium", 1)
    plans = {a.id: ["wait"] * instance.horizon for a in instance.agents}
    plans[instance.agents[0].id] = ["move-N"] * instance.horizon
    analysis = analyze(plans, instance).model_dump(mode="json")
    analysis["cp_rank_exact"] = False  # as if its rank search had run out of budget
    old = {
        "plans": plans,
        "positions": analysis["positions"],
        "conflicts": analysis["conflicts"],
        "residual_conflicts": analysis["residual_conflicts"],
        "success": analysis["success"]["agents"],
        "invalid_actions": analysis["invalid_actions"],
    }
    engine = make_engine(url)
    with engine.begin() as connection:
        connection.execute(
            text(
                "insert into jobs (id, status, source, instance_name, n_agents, max_iterations, created_at, instance, "
                "config, attempts, iterations_done) values ('j1', 'succeeded', 'preset', 'm', :n, 1, '2026-01-01', "
                ":instance, '{}', 1, 1)"
            ),
            {"n": len(plans), "instance": json.dumps(instance.to_json())},
        )
        connection.execute(
            text(
                "insert into iterations (job_id, number, created_at, n_conflicts, n_vertex, n_swap, n_residual, "
                "detected, plans, positions, conflicts, residual_conflicts, success, invalid_actions, analysis, "
                "constraints, next_constraints, timings) values ('j1', 1, '2026-01-01', :n, 0, 0, 0, 0, :plans, "
                ":positions, :conflicts, :residual, :success, :invalid, :analysis, "
                '\'[{"kind": "synchronize", "agent": "r0", "t": 2}]\', \'[]\', \'{}\')'
            ),
            {
                "n": len(analysis["conflicts"]),
                "analysis": json.dumps(analysis),
                **{
                    key: json.dumps(old[name])
                    for key, name in (
                        ("plans", "plans"),
                        ("positions", "positions"),
                        ("conflicts", "conflicts"),
                        ("residual", "residual_conflicts"),
                        ("success", "success"),
                        ("invalid", "invalid_actions"),
                    )
                },
            },
        )
        connection.execute(
            text(
                "insert into planner_calls (job_id, iteration_id, iteration, agent_id, planner, latency_ms, retries, "
                "valid, prompt_tokens, completion_tokens) values ('j1', 1, 1, 'r0', 'openai', 1.5, 0, 1, 40, 7)"
            )
        )
    engine.dispose()

    upgrade_database(url)
    engine = make_engine(url)
    record = Repository(engine).iteration_record("j1", 1)
    [summary] = Repository(engine).list_iterations("j1")
    engine.dispose()
    assert summary.n_constraints == 1
    assert [call.agent_id for call in record.planner_calls] == ["r0"]
    # 0003 summarises the planner calls: agents replanned and tokens; no priority changes were stored then
    assert (summary.n_replanned, summary.prompt_tokens, summary.completion_tokens) == (1, 40, 7)
    assert record.replanned == ["r0"] and record.priorities == {} and record.raised == []
    assert summary.cp_rank_exact is False  # 0006 reads it from the stored analysis
    stored = record.model_dump(mode="json")
    assert {name: stored[name] for name in old} == old

    command.downgrade(alembic_config(url), "0001")
    engine = make_engine(url)
    with engine.connect() as connection:
        row = connection.execute(text(f"select {', '.join(old)} from iterations")).one()
        assert connection.execute(text("select count(*) from planner_calls")).scalar() == 1
    engine.dispose()
    assert {name: json.loads(value) for name, value in zip(old, row)} == old


def test_migrated_postgresql_schema_matches_the_models(postgres_url):
    engine = make_engine(postgres_url)
    ours = {"include_name": lambda name, kind, _: kind != "table" or name in SQLModel.metadata.tables}
    with engine.connect() as connection:
        diffs = compare_metadata(MigrationContext.configure(connection, opts=ours), SQLModel.metadata)
        queue_tables = connection.execute(text("SELECT to_regclass('procrastinate_jobs') IS NOT NULL")).scalar()
    engine.dispose()
    assert diffs == [] and queue_tables


def test_a_database_without_the_schema_is_refused_with_the_command_to_run(postgres):
    from app.service.db import DatabaseNotReady, check_schema

    url = postgres.create_database("empty_for_check")
    try:
        with pytest.raises(DatabaseNotReady, match="run `tensor-coord db upgrade` first"):
            check_schema(url)
        upgrade_database(url)
        check_schema(url)
    finally:
        postgres.drop_database("empty_for_check")


def test_0007_keeps_stored_iterations_and_gives_them_back_on_downgrade(database_path):
    """Rows written before 0007 (CP factors inside the analysis, whole CS series per pair, whole constraints
    with paths and texts) read back as the records the loop made after the upgrade, stored compactly; the
    downgrade gives the rows back as they were."""
    import asyncio

    import numpy as np
    from alembic import command

    from app.core.instances import preset
    from app.core.loop.refine import solve
    from app.core.models import SolveConfig
    from app.service.compressed import json_bytes
    from app.service.db import alembic_config
    from app.service.repository import Repository

    result = asyncio.run(solve(preset("hard", 3), SolveConfig(max_iterations=3, repair="none", tau=0.01)))
    records = result.iterations
    assert any(c.kind == "reserve" for r in records for c in r.next_constraints)

    def old_analysis(analysis) -> dict:
        out = analysis.model_dump(mode="json")
        rho, tau, ids = np.array(out["rho"]), out["params"]["tau"], out["agent_ids"]
        pairs = [(a, b) for a in range(len(ids)) for b in range(a + 1, len(ids)) if (rho[a] * rho[b] > tau).any()]
        out["conflict_scores"] = [{"agents": [ids[a], ids[b]], "scores": (rho[a] * rho[b]).tolist()} for a, b in pairs]
        del out["conflict_scores_omitted"]
        return out

    old = {
        r.index: {
            "analysis": old_analysis(r.analysis),
            "constraints": [c.model_dump(mode="json") for c in r.constraints],
            "next_constraints": [c.model_dump(mode="json") for c in r.next_constraints],
        }
        for r in records
    }
    old_final = old_analysis(result.final_analysis)
    assert any(row["analysis"]["conflict_scores"] for row in old.values()) or old_final["conflict_scores"]

    url = sqlite_url(database_path)
    command.upgrade(alembic_config(url), "0006")
    engine = make_engine(url)
    with engine.begin() as connection:
        connection.execute(
            text(
                "insert into jobs (id, status, source, instance_name, n_agents, max_iterations, created_at, instance, "
                "config, attempts, iterations_done, final_analysis) values ('j1', 'succeeded', 'preset', 'h', 4, 3, "
                "'2026-01-01', :instance, '{}', 1, :n, :final)"
            ),
            {"instance": json.dumps(result.instance), "n": len(records), "final": json.dumps(old_final)},
        )
        for r in records:
            connection.execute(
                text(
                    "insert into iterations (job_id, number, created_at, n_conflicts, n_vertex, n_swap, n_residual, "
                    "detected, n_constraints, analysis, constraints, next_constraints, timings) values ('j1', :k, "
                    "'2026-01-01', 0, 0, 0, 0, :detected, :given, :analysis, :constraints, :next, :timings)"
                ),
                {
                    "k": r.index,
                    "detected": r.detected,
                    "given": len(r.constraints),
                    "timings": json.dumps(r.timings),
                    **{key: json.dumps(old[r.index][key]) for key in ("analysis", "constraints")},
                    "next": json.dumps(old[r.index]["next_constraints"]),
                },
            )
    engine.dispose()

    upgrade_database(url)
    engine = make_engine(url)
    repository = Repository(engine)
    for r in records:
        stored = repository.iteration_record("j1", r.index)
        assert stored.analysis == r.analysis
        assert stored.constraints == r.constraints and stored.next_constraints == r.next_constraints
    assert (
        json.loads(repository.final_analysis("j1"))["conflict_scores"]
        == result.final_analysis.model_dump(mode="json")["conflict_scores"]
    )
    with engine.connect() as connection:
        compact = connection.execute(text("select constraints, next_constraints from iterations")).all()
    engine.dispose()
    assert all(b'"text"' not in json_bytes(given) + json_bytes(in_force) for given, in_force in compact)

    command.downgrade(alembic_config(url), "0006")
    engine = make_engine(url)
    with engine.connect() as connection:
        rows = connection.execute(text("select number, analysis, constraints, next_constraints from iterations")).all()
        final = connection.execute(text("select final_analysis from jobs")).scalar()
    engine.dispose()
    for number, analysis, given, in_force in rows:
        assert json.loads(analysis) == old[number]["analysis"]
        assert json.loads(given) == old[number]["constraints"]
        assert json.loads(in_force) == old[number]["next_constraints"]
    assert json.loads(final) == old_final
