"""The analysis off the critical path: a job is succeeded with its plans first, the CP analysis of its final
plans follows (``analysis_status``), the webhook fires when the plans are stored; and the CLI's side of it."""

from __future__ import annotations

import asyncio
import json
import time

import httpx
from conftest import sqlite_url, wait_for_job
from webhook_receiver import WebhookReceiver

from app.cli import main
from app.core.instances import preset
from app.core.loop.refine import analyse_final, solve
from app.core.models import SolveConfig
from app.service.db import make_engine, upgrade_database
from app.service.models import Job, JobStatus
from app.service.repository import Repository

FAST = {"webhook_allow_private": True, "webhook_retry_delay": 0.2, "webhook_poll_interval": 0.05}


async def _analysis_landed(client: httpx.AsyncClient, job_id: str, timeout: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        job = (await client.get(f"/jobs/{job_id}")).json()
        if job["analysis_status"] != "pending":
            return job
        assert time.monotonic() < deadline, f"the analysis of job {job_id} still pending after {timeout} s"
        await asyncio.sleep(0.05)


async def test_the_job_succeeds_with_its_plans_and_its_analysis_lands_after(make_client):
    with WebhookReceiver() as receiver:
        async with make_client(**FAST) as client:
            body = {"preset": "medium", "config": {"analysis": "after"}, "callback_url": receiver.url}
            job_id = (await client.post("/solve", json=body)).json()["job_id"]
            await wait_for_job(client, job_id)
            sent = json.loads((await asyncio.to_thread(receiver.wait_for, 1))[0].body)
            job = await _analysis_landed(client, job_id)
            final = (await client.get(f"/jobs/{job_id}/iterations")).json()["data"]

    # the webhook went out with the plans, before their analysis
    assert sent["status"] == "succeeded" and sent["analysis_status"] == "pending"
    assert sent["summary"]["cc"] is None and sent["summary"]["cp_rank"] is None
    assert job["analysis_status"] == "done" and job["analysis_message"] is None
    assert job["summary"]["cp_rank"] >= job["n_agents"] and job["summary"]["cc"] is not None
    assert set(job["timings"]) >= {"plan", "analyze", "repair", "final_analysis", "plans_out"}
    assert job["timings"]["final_analysis"] > 0
    assert all(row["cc"] is None for row in final), "the iterations ran without the CP rank search"


async def test_above_cp_max_agents_the_analysis_is_skipped_saying_so(client):
    body = {"preset": "easy", "config": {"analysis": "after", "cp_max_agents": 1}}
    job_id = (await client.post("/solve", json=body)).json()["job_id"]
    await wait_for_job(client, job_id)
    job = await _analysis_landed(client, job_id)
    assert job["status"] == "succeeded" and job["analysis_status"] == "skipped"
    assert "cp_max_agents 1" in job["analysis_message"] and job["summary"]["cc"] is None
    figure = await client.get(f"/jobs/{job_id}/figures/rank_curve", params={"iteration": "final"})
    assert figure.status_code == 422 and "cp_max_agents" in figure.text


async def test_small_jobs_keep_their_analysis_inline(client):
    job = await wait_for_job(client, (await client.post("/solve", json={"preset": "easy"})).json()["job_id"])
    assert job["analysis_status"] == "done" and job["summary"]["cc"] is not None


async def test_the_residual_detector_needs_the_inline_analysis(client):
    response = await client.post(
        "/solve", json={"preset": "easy", "config": {"analysis": "after", "detector": "residual"}}
    )
    assert response.status_code == 422 and "analysis" in response.text and "residual" in response.text


def test_auto_defers_the_cp_search_above_analysis_after_agents():
    instance = preset("medium", 0)
    n = len(instance.agents)
    deferred = asyncio.run(solve(instance, SolveConfig(analysis_after_agents=n - 1, max_iterations=2)))
    inline = asyncio.run(solve(instance, SolveConfig(analysis_after_agents=n, max_iterations=2)))
    assert deferred.analysis_status == "pending" and deferred.final_cc is None
    assert all(r.analysis.cp_search == "skipped" and r.analysis.tucker.roles for r in deferred.iterations)
    assert inline.analysis_status == "done" and inline.final_cc is not None
    landed = asyncio.run(analyse_final(deferred))
    assert landed.analysis_status == "done" and landed.final_plans == deferred.final_plans
    assert landed.final_analysis.cp_rank >= n and landed.final_analysis.conflicts == deferred.final_analysis.conflicts


def test_cli_prints_the_plans_before_the_analysis_and_reports_timings(capsys):
    assert main(["solve", "--preset", "medium", "--iterations", "2"]) == 0
    out = capsys.readouterr().out
    assert out.index("final plans") < out.index("analysis done: CC")
    assert main(["solve", "--preset", "medium", "--iterations", "2", "--json"]) == 0
    document = json.loads(capsys.readouterr().out)
    assert document["analysis_status"] == "done" and document["final_cp_rank"] is not None
    assert set(document["timings"]) == {"plan", "analyze", "repair", "final_analysis", "plans_out", "encode"}
    assert main(["solve", "--preset", "medium", "--iterations", "2", "--json", "--no-analysis"]) == 0
    document = json.loads(capsys.readouterr().out)
    assert document["analysis_status"] == "skipped" and document["final_cc"] is None
    assert "not asked for" in document["analysis_message"]


def test_an_analysis_interrupted_by_a_restart_fails_and_the_plans_stay(database_path):
    instance = preset("easy", 0)
    pending = asyncio.run(solve(instance, SolveConfig(analysis="after")))
    repository = Repository(make_engine(upgrade_database(sqlite_url(database_path))))
    job = Job(
        id="big",
        status=JobStatus.running.value,
        source="instance",
        instance_name=instance.name,
        n_agents=len(instance.agents),
        max_iterations=5,
        instance=instance.to_json(),
        config=pending.config.model_dump(mode="json"),
        attempts=1,
    )
    repository.add_job(job)
    assert repository.record_result("big", pending, attempt=1)
    assert repository.get_job("big").analysis_status == "pending"
    assert repository.requeue_interrupted(max_attempts=3) == []
    stored = repository.get_job("big")
    assert stored.status == "succeeded" and stored.final_plans == pending.final_plans
    assert stored.analysis_status == "failed" and "restart" in stored.analysis_message
    assert not repository.record_analysis("big", asyncio.run(analyse_final(pending)), attempt=1), "no longer pending"
