"""The rows that grow with agents x timesteps are stored compressed (app.service.compressed) and read back as
they were written; migration 0011 compresses the rows an older version wrote, on SQLite and PostgreSQL, and its
downgrade gives them back as JSON and text."""

from __future__ import annotations

import asyncio
import json
import math
import uuid
import zlib
from datetime import UTC, datetime

import pytest
import sqlalchemy as sa
from conftest import sqlite_url

from app.core.instances import preset
from app.core.loop.compact import stored_iteration
from app.core.loop.refine import solve
from app.core.models import SolveConfig, SolveResult
from app.service.compressed import decode_json, encode_json, json_bytes, json_members
from app.service.db import alembic_config, make_engine, upgrade_database
from app.service.models import Job, JobStatus
from app.service.repository import Repository

CREATED = datetime(2026, 1, 1, tzinfo=UTC)
PROMPT = "Robot r0: AVOID cell (2, 3) at timestep 4 — then go north"
RESPONSE = '{"actions": ["move-N", "wait", "move-E"]}'
COMPRESSED = {  # table: its compressed columns
    "iterations": ("analysis", "cp", "constraints", "next_constraints"),
    "jobs": ("final_plans", "final_conflicts", "repair", "final_analysis"),
    "planner_calls": ("prompt", "response"),
}


@pytest.fixture(scope="module")
def result() -> SolveResult:
    """A real loop with conflicts, constraints and kept CP factors; its first call given a prompt and an answer."""
    found = asyncio.run(
        solve(preset("hard", 3), SolveConfig(max_iterations=1, repair="cbs", tau=0.01, keep_cp_factors=True))
    )
    first = found.iterations[0]
    calls = [first.planner_calls[0].model_copy(update={"prompt": PROMPT, "response": RESPONSE})]
    calls += first.planner_calls[1:]
    return found.model_copy(update={"iterations": [first.model_copy(update={"planner_calls": calls})]})


def test_a_value_reads_back_whole_or_by_member():
    analysis = {"cc": 0.5, "rho": [[0.1, 0.25]] * 50, "conflicts": [{"kind": "vertex", "t": 2}], "note": "é"}
    for by_member in (False, True):
        blob = encode_json(analysis, by_member=by_member)
        assert decode_json(blob) == analysis
        assert json.loads(json_bytes(blob)) == analysis
        assert json_members(blob, ["conflicts", "missing"]) == {"conflicts": analysis["conflicts"]}
    assert decode_json(encode_json([1, None, {"2": "x"}])) == [1, None, {"2": "x"}]
    with pytest.raises(TypeError, match="stored by member"):
        encode_json([1, 2], by_member=True)


def test_a_member_is_read_without_decompressing_the_others():
    analysis = {"rho": [[0.1] * 100] * 100, "conflicts": [{"kind": "swap", "t": 3}]}
    blob = encode_json(analysis, by_member=True)
    rho = zlib.compress(json.dumps(analysis["rho"], separators=(",", ":")).encode(), 6)
    start = blob.index(rho)
    broken = blob[:start] + bytes(len(rho)) + blob[start + len(rho) :]  # rho's chunk zeroed out
    assert json_members(broken, ["conflicts"]) == {"conflicts": analysis["conflicts"]}
    with pytest.raises(zlib.error):
        decode_json(broken)


def test_stored_rows_are_compressed_and_read_back_equal(result, database_path):
    url = upgrade_database(sqlite_url(database_path))
    engine = make_engine(url)
    repository = Repository(engine)
    store(repository, result)
    record = result.iterations[0]
    assert repository.iteration_record("j1", 1) == record
    assert repository.get_job("j1").final_plans == result.final_plans
    assert json.loads(repository.iteration_analysis("j1", 1)) == stored_iteration(record)["analysis"]
    assert json.loads(repository.final_analysis("j1")) == result.final_analysis.model_dump(mode="json")
    [(number, conflicts)] = repository.iteration_conflicts("j1")
    assert conflicts and conflicts == [c.model_dump(mode="json") for c in record.analysis.conflicts]
    with engine.connect() as connection:
        for table, columns in COMPRESSED.items():
            for name in columns:
                [(value,)] = connection.execute(sa.text(f"select {name} from {table} where {name} is not null")).all()
                assert isinstance(value, bytes) and not value.lstrip().startswith((b"{", b"[", b'"'))
        analysis, plans = connection.execute(sa.text("select analysis, final_plans from iterations, jobs")).one()
    engine.dispose()
    assert len(analysis) < len(json.dumps(stored_iteration(record)["analysis"])) / 2
    assert len(plans) < len(json.dumps(result.final_plans)) / 3


def store(repository: Repository, result: SolveResult) -> None:
    repository.add_job(
        Job(
            id="j1",
            status=JobStatus.running.value,
            source="preset",
            instance_name="hard",
            n_agents=len(result.final_plans),
            max_iterations=1,
            instance=result.instance,
            config=result.config.model_dump(mode="json"),
            attempts=1,
        )
    )
    assert repository.record_result("j1", result, attempt=1)


# ---------------------------------------------------------------- migration 0011


@pytest.fixture(params=["sqlite", pytest.param("postgresql", marks=pytest.mark.postgres)])
def empty_database(request, database_path):
    """An empty database of each backend (no schema)."""
    if request.param == "sqlite":
        yield sqlite_url(database_path)
        return
    cluster = request.getfixturevalue("postgres")
    if cluster is None:
        pytest.skip("no PostgreSQL server binaries installed")
    name = f"test_{uuid.uuid4().hex[:12]}"
    yield cluster.create_database(name)
    cluster.drop_database(name)


def old_rows(result: SolveResult, nan: bool) -> dict[str, list[dict]]:
    """The rows of the finished job as the version before 0011 wrote them (JSON and text columns), plus a queued
    job with nothing stored yet and one whose repair holds a NaN (``nan``: SQLite's JSON columns took a bare NaN
    from that version; PostgreSQL's refused it)."""
    record = result.iterations[0]
    job = {
        "status": "succeeded",
        "source": "preset",
        "instance_name": "hard",
        "n_agents": len(result.final_plans),
        "max_iterations": 1,
        "created_at": CREATED,
        "instance": result.instance,
        "config": {},
        "attempts": 1,
        "iterations_done": 1,
    }
    final = {
        "final_plans": result.final_plans,
        "final_conflicts": [c.model_dump(mode="json") for c in result.final_conflicts],
        "repair": result.repair.model_dump(mode="json"),
        "final_analysis": result.final_analysis.model_dump(mode="json"),
    }
    nan_repair = {**final["repair"], "seconds": math.nan if nan else 1.5}
    return {
        "jobs": [
            {**job, "id": "j1", **final},
            {**job, "id": "j2", "status": "queued", **dict.fromkeys(final)},
            {**job, "id": "j3", **dict.fromkeys(final), "final_plans": result.final_plans, "repair": nan_repair},
        ],
        "iterations": [
            {
                "id": 1,
                "job_id": "j1",
                "number": 1,
                "created_at": CREATED,
                **dict.fromkeys(("n_conflicts", "n_vertex", "n_swap", "n_residual"), 0),
                "detected": record.detected,
                "timings": record.timings,
                **stored_iteration(record),
            }
        ],
        "planner_calls": [
            {
                "id": k + 1,
                "job_id": "j1",
                "iteration_id": 1,
                "iteration": 1,
                "agent_id": call.agent_id,
                "planner": call.planner,
                "latency_ms": call.latency_ms,
                "retries": 0,
                "valid": True,
                "prompt": call.prompt,
                "response": call.response,
            }
            for k, call in enumerate(record.planner_calls)
        ],
    }


def old_table(name: str, row: dict) -> sa.TableClause:
    """``name`` with the columns of ``row``, typed as before 0011 (the JSON columns through the engine's JSON)."""

    def kind(column: str):
        if column in ("prompt", "response"):
            return sa.Text()
        if column == "created_at":
            return sa.DateTime(timezone=True)
        return sa.JSON() if isinstance(row[column], (dict, list)) or column in COMPRESSED[name] else None

    return sa.table(name, *(sa.column(column, kind(column)) for column in row))


def test_0011_compresses_the_rows_of_the_previous_version_and_gives_them_back_on_downgrade(result, empty_database):
    from alembic import command

    url = empty_database
    command.upgrade(alembic_config(url), "0010")
    engine = make_engine(url)
    sqlite = engine.dialect.name == "sqlite"
    rows = old_rows(result, nan=sqlite)
    nan_read_back = {**rows["jobs"][2]["repair"], "seconds": None} if sqlite else rows["jobs"][2]["repair"]
    with engine.begin() as connection:
        for table in ("jobs", "iterations", "planner_calls"):
            connection.execute(sa.insert(old_table(table, rows[table][0])), rows[table])
    engine.dispose()

    command.upgrade(alembic_config(url), "0011")
    engine = make_engine(url)
    repository = Repository(engine)
    record = result.iterations[0]
    assert repository.iteration_record("j1", 1) == record
    assert [c.prompt for c in repository.iteration_planner_calls("j1", 1)][:1] == [PROMPT]
    [(_, conflicts)] = repository.iteration_conflicts("j1")
    assert conflicts == [c.model_dump(mode="json") for c in record.analysis.conflicts]
    job, queued, with_nan = (repository.get_job(job_id) for job_id in ("j1", "j2", "j3"))
    assert (job.final_plans, job.final_conflicts, job.repair) == tuple(
        rows["jobs"][0][k] for k in COMPRESSED["jobs"][:3]
    )
    assert json.loads(repository.final_analysis("j1")) == rows["jobs"][0]["final_analysis"]
    assert (queued.final_plans, queued.repair, repository.final_analysis("j2")) == (None, None, None)
    assert with_nan.repair == nan_read_back and with_nan.final_plans == result.final_plans
    with engine.connect() as connection:
        stored = connection.execute(sa.text("select analysis, constraints from iterations")).one()
        prompt = connection.execute(sa.text("select prompt from planner_calls where id = 1")).scalar()
    engine.dispose()
    assert all(isinstance(value, bytes) for value in (*stored, prompt))
    assert zlib.decompress(prompt).decode() == PROMPT

    command.downgrade(alembic_config(url), "0010")
    engine = make_engine(url)
    with engine.connect() as connection:
        for table, columns in COMPRESSED.items():
            key = "id"
            found = connection.execute(
                sa.text(f"select {key}, {', '.join(f'cast({c} as text)' for c in columns)} from {table} order by {key}")
            ).all()
            for row, before in zip(found, sorted(rows[table], key=lambda r: r[key]), strict=True):
                for name, text in zip(columns, row[1:], strict=True):
                    if table == "planner_calls":
                        assert text == before[name]
                    elif name == "repair" and row[0] == "j3":
                        assert json.loads(text) == nan_read_back
                    else:
                        assert (None if text is None else json.loads(text)) == before.get(name)
        if sqlite:  # SQLite's JSON functions read the columns again
            extracted = connection.execute(sa.text("select json_extract(analysis, '$.conflicts') from iterations"))
            assert json.loads(extracted.scalar()) == conflicts
    engine.dispose()
