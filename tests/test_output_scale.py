"""Output and storage grow with agents x timesteps (N x T), not N^2 x T: a 200-agent result's `solve --json`
document, its stored rows and the API's responses stay within bounds proportional to N x T, and the full
detail (constraint lists with paths and texts, planner calls) stays retrievable, equal to what the loop made.
The CP factors (N x R*, R* >= N) are not kept unless the solve asks (`keep_cp_factors`, tested in test_api).

The result is a real loop on `random-32-32-20` with 200 agents. Its CP rank search is given no ALS sweeps
(`SearchBudget(max_sweeps=0)`): the analysis then ends at the agent-separable bound (R about 2.7 N here, more
CP factors than the R* = N an unbounded search finds), with a nonzero residual and residual detections, in
seconds instead of minutes; everything else is the whole analysis.
"""

from __future__ import annotations

import functools
import io
import json
from contextlib import redirect_stdout

import pytest
from conftest import app_client, sqlite_url

from app.api_models import IterationPublic, iteration_public
from app.core.instances import load_shipped_movingai
from app.core.loop import refine
from app.core.models import MAX_SCORED_PAIRS, IterationRecord, SolveConfig, SolveResult
from app.core.tensor.analysis import SearchBudget, analyze_with_warm_start
from app.service.db import make_engine
from app.service.models import Job, JobStatus
from app.service.repository import Repository

pytestmark = pytest.mark.slow

N_AGENTS = 200
# Bytes per agent and timestep: of an iteration's default document, and of its stored row (measured here:
# about 33 and 3, the row compressed; as JSON text it was 43; before rho was rounded to 6 decimals, 50 and 60).
DOCUMENT_BYTES_PER_CELL = 45
ROW_BYTES_PER_CELL = 6


@pytest.fixture(scope="module")
def instance():
    return load_shipped_movingai("random-32-32-20", N_AGENTS)


@pytest.fixture(scope="module")
def result(instance) -> SolveResult:
    import asyncio

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(
            refine,
            "analyze_with_warm_start",
            functools.partial(analyze_with_warm_start, budget=SearchBudget(max_sweeps=0)),
        )
        return asyncio.run(refine.solve(instance, SolveConfig(max_iterations=2, repair="none")))


def cells(instance) -> int:
    return len(instance.agents) * instance.horizon


def size(document) -> int:
    return len(json.dumps(document, separators=(",", ":")))


def test_the_result_has_what_makes_outputs_large(result, instance):
    """The bounds below mean something: thousands of constraints, a CP rank above N (whose factors, N x R >
    N^2 numbers, the result does not keep) and more pairs above tau than an analysis lists."""
    assert len(result.iterations) == 2
    assert all(len(r.next_constraints) > 10 * N_AGENTS for r in result.iterations)
    assert result.final_analysis.cp_rank > N_AGENTS and result.final_analysis.cp is None
    assert all(r.analysis.cp is None for r in result.iterations)
    assert result.final_analysis.conflict_scores_omitted > 0
    assert len(result.final_analysis.conflict_scores) == MAX_SCORED_PAIRS


def test_solve_json_grows_with_agents_times_timesteps(result, instance, tmp_path, monkeypatch):
    from app.cli import main

    async def solved(*args, **kwargs):
        return result

    monkeypatch.setattr(refine, "solve", solved)
    path = tmp_path / "instance.json"
    path.write_text(json.dumps(instance.to_json()))
    documents = {}
    for detail in ("default", "full"):
        out = io.StringIO()
        with redirect_stdout(out):
            assert main(["solve", str(path), "--json", "--detail", detail]) == 3  # conflicts left: it falls short
        documents[detail] = out.getvalue()
    default = json.loads(documents["default"])
    assert len(documents["full"]) > 4 * len(documents["default"])
    assert len(documents["default"]) <= DOCUMENT_BYTES_PER_CELL * cells(instance) * (len(result.iterations) + 1)
    assert default["final_analysis"]["cp"] is None
    for stored, record in zip(default["iterations"], result.iterations):
        assert stored["analysis"]["cp"] is None and "constraints" not in stored and "plans" not in stored
        assert IterationPublic.model_validate(stored) == iteration_public(record)
    # the full document is the result as the core made it, with the time its encoding took
    full = SolveResult.model_validate_json(documents["full"])
    assert full.timings["encode"] > 0 and full.model_copy(update={"timings": result.timings}) == result


def test_stored_rows_grow_with_agents_times_timesteps_and_read_back_equal(result, instance, database_path):
    from app.service.db import upgrade_database

    engine = make_engine(upgrade_database(sqlite_url(database_path)))
    repository = Repository(engine)
    job_id = store(repository, result, instance)
    with engine.connect() as connection:
        rows = connection.exec_driver_sql(
            "select length(analysis) + length(constraints) + length(next_constraints) + length(timings), length(cp) "
            "from iterations order by number"
        ).all()
        calls = connection.exec_driver_sql("select sum(length(coalesce(prompt, ''))) from planner_calls").scalar()
        final = connection.exec_driver_sql("select length(final_analysis) from jobs").scalar()
    assert len(rows) == len(result.iterations)
    for light, cp in rows:
        assert light <= ROW_BYTES_PER_CELL * cells(instance)
        assert cp is None  # the N x R* factors: not kept unless asked
    assert calls == 0  # the built-in planner has no prompts
    assert final <= ROW_BYTES_PER_CELL * cells(instance)
    for record in result.iterations:
        assert repository.iteration_record(job_id, record.index) == record
        assert repository.iteration_public(job_id, record.index) == iteration_public(record)
    engine.dispose()


def store(repository: Repository, result: SolveResult, instance) -> str:
    job = repository.add_job(
        Job(
            id="big",
            status=JobStatus.running.value,
            source="instance",
            instance_name=instance.name,
            n_agents=N_AGENTS,
            max_iterations=2,
            instance=instance.to_json(),
            config=result.config.model_dump(mode="json"),
            attempts=1,
        )
    )
    for record in result.iterations:
        assert repository.add_iteration(job.id, record, attempt=1)
    assert repository.record_result(job.id, result, attempt=1)
    return job.id


async def test_api_responses_grow_with_agents_times_timesteps(result, instance, database_path):
    from app.service.settings import Settings

    url = sqlite_url(database_path)
    async with app_client(Settings(database_url=url, analysis_workers=0)) as client:
        engine = make_engine(url)
        job_id = store(Repository(engine), result, instance)
        engine.dispose()
        await weigh_responses(client, job_id, result, instance)


async def weigh_responses(client, job_id: str, result: SolveResult, instance) -> None:
    job = await client.get(f"/jobs/{job_id}")
    assert job.status_code == 200 and len(job.content) <= 20 * cells(instance)
    for record in result.iterations:
        base = f"/jobs/{job_id}/iterations/{record.index}"
        default = await client.get(base)
        assert len(default.content) <= DOCUMENT_BYTES_PER_CELL * cells(instance)
        assert IterationPublic.model_validate_json(default.content) == iteration_public(record)
        full = await client.get(base, params={"detail": "full"})
        assert IterationRecord.model_validate_json(full.content) == record
        calls = (await client.get(f"{base}/planner-calls")).json()
        assert calls["count"] == len(record.planner_calls) == len(record.replanned)
        assert calls["data"] == [c.model_dump(mode="json") for c in record.planner_calls]
        for which, expected in (
            ("given", record.constraints),
            ("next", record.next_constraints),
            ("new", [c for c in record.next_constraints if c.iteration == record.index]),
        ):
            listed = (await client.get(f"{base}/constraints", params={"which": which})).json()
            assert listed["count"] == len(expected) and listed["data"] == [c.model_dump(mode="json") for c in expected]
        agent = record.next_constraints[0].agent
        mine = (await client.get(f"{base}/constraints", params={"which": "next", "agent": agent})).json()
        assert mine["data"] == [c.model_dump(mode="json") for c in record.next_constraints if c.agent == agent]
    bad = await client.get(f"/jobs/{job_id}/iterations/1", params={"detail": "everything"})
    assert bad.status_code == 422 and "detail" in bad.text
