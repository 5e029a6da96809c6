"""The Python client (``app.client``) against a live server on loopback: solve, wait, events (reconnecting
across a server restart with Last-Event-ID), cancel, analyze, presets, and its retries (a refused
connection, a real 429 of a full queue)."""

from __future__ import annotations

import csv
import io
import logging
import threading
import time

import httpx
import pytest
from conftest import LiveServer

from app.api_models import IterationSummary, JobPublic, JobStatus, JobSummaryPublic, PresetInfo
from app.client import ApiError, AsyncClient, Client
from app.core.tensor.analysis import Analysis

ITERATIONS = 6
LONG_SOLVE = {  # the built-in planner ignoring every constraint never converges: every iteration runs
    "preset": "very-hard",
    "seed": 1,
    "config": {"max_iterations": ITERATIONS, "noise": 1.0, "repair": "none"},
}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """One server for the tests that need no settings of their own."""
    live = LiveServer(tmp_path_factory.mktemp("client") / "service.db").start()
    try:
        yield live
    finally:
        live.stop()


def test_solve_wait_events_analyze_presets(server):
    with Client(server.base_url) as client:
        job = client.solve(preset="hard", seed=2)
        events = list(job.events())
        done = job.wait(timeout=120)
        assert isinstance(done, JobPublic) and done.status is JobStatus.succeeded
        assert [e.event for e in events] == ["iteration"] * done.summary.iterations + ["end"]
        assert all(isinstance(e.data, IterationSummary) for e in events[:-1])
        assert isinstance(events[-1].data, JobSummaryPublic) and events[-1].data.status is JobStatus.succeeded

        analysis = client.analyze(done.final_plans, done.instance, seed=0)
        assert isinstance(analysis, Analysis)
        assert analysis.conflict_free is True and analysis.cc == done.summary.cc and analysis.cp is None
        full = client.analyze(done.final_plans, done.instance, detail="full", seed=0)
        assert len(full.cp.U) == len(done.instance["agents"]) and full.without_cp() == analysis
        calls = client.planner_calls(job.id, 1)
        assert calls.count == len(client.iteration(job.id, 1).planner_calls) and calls.data[0].prompt is None

        presets = client.presets()
        assert all(isinstance(p, PresetInfo) for p in presets) and "hard" in {p.name for p in presets}
        assert job.id in {j.id for j in client.jobs(status="succeeded").data}

        with pytest.raises(ApiError) as refused:
            client.solve(preset="no-such-preset")
        assert refused.value.status_code == 422 and refused.value.detail[0].loc[:2] == ["body", "preset"]


def test_solve_is_idempotent_and_cancel_stops_a_running_job(server):
    with Client(server.base_url) as client:
        job = client.solve(**LONG_SOLVE, idempotency_key="one-key")
        again = client.solve(**LONG_SOLVE, idempotency_key="one-key")
        assert again.id == job.id
        first = next(iter(job.events()))
        assert first.event == "iteration"
        cancelled = job.cancel()
        assert cancelled.status is JobStatus.cancelled
        assert job.wait(timeout=10).status is JobStatus.cancelled
        with pytest.raises(ApiError) as finished:
            job.cancel()
        assert finished.value.status_code == 409


def test_events_reconnect_after_a_restart_without_repeating_an_iteration(database_path):
    server = LiveServer(database_path).start()
    try:
        with Client(server.base_url, max_retries=30, backoff=0.1, max_backoff=1.0) as client:
            job = client.solve(**LONG_SOLVE)
            stream = job.events()
            seen = [next(stream)]
            server.kill()
            server.start()  # the same port: the job resumes after its last committed iteration
            seen += list(stream)
            done = job.wait(timeout=120)
    finally:
        server.stop()
    assert done.status is JobStatus.succeeded and done.attempts == 2
    assert [e.id for e in seen] == [str(k) for k in range(1, ITERATIONS + 1)] + ["end"]


def test_retries_a_refused_connection_until_the_server_is_up(database_path, caplog):
    server = LiveServer(database_path)  # not started yet: connections are refused
    outcome: dict = {}

    def submit() -> None:
        with Client(server.base_url, max_retries=10_000, backoff=0.1, max_backoff=0.5) as client:
            outcome["job"] = client.solve(preset="easy").wait(timeout=120)

    with caplog.at_level(logging.WARNING, logger="tensor_coord.client"):
        thread = threading.Thread(target=submit)
        thread.start()
        try:
            _wait_for_log(caplog, "Connection refused")
            server.start()
            thread.join(timeout=300)
        finally:
            server.stop()
    assert outcome["job"].status is JobStatus.succeeded


def test_a_429_of_a_full_queue_is_retried_after_retry_after(database_path, caplog):
    env = {"TENSORCOORD_MAX_CONCURRENT_JOBS": "1", "TENSORCOORD_MAX_QUEUED_JOBS": "1"}
    server = LiveServer(database_path, env=env).start()
    outcome: dict = {}
    try:
        with Client(server.base_url, max_retries=100, backoff=0.1) as client:
            running = client.solve(**LONG_SOLVE)
            next(iter(running.events()))  # it runs: the next job waits, filling the queue
            queued = client.solve(preset="easy")

            def submit() -> None:
                with Client(server.base_url, max_retries=100, backoff=0.1) as other:
                    outcome["job"] = other.solve(preset="easy", seed=1).wait(timeout=120)

            with caplog.at_level(logging.WARNING, logger="tensor_coord.client"):
                thread = threading.Thread(target=submit)
                thread.start()
                _wait_for_log(caplog, "HTTP 429")
                running.cancel()  # the queued job starts, the queue empties, the retry is accepted
                thread.join(timeout=150)
            assert queued.wait(timeout=120).status is JobStatus.succeeded
    finally:
        server.stop()
    assert outcome["job"].status is JobStatus.succeeded
    retry = next(r.getMessage() for r in caplog.records if "HTTP 429" in r.getMessage())
    assert "POST /solve" in retry


async def test_async_client_solve_events_cancel_analyze(server):
    async with AsyncClient(server.base_url) as client:
        job = await client.solve(preset="hard", seed=2)
        kinds = [event.event async for event in job.events()]
        done = await job.wait(timeout=120)
        assert done.status is JobStatus.succeeded and kinds[-1] == "end"
        analysis = await client.analyze(done.final_plans, done.instance)
        assert analysis.conflict_free is True
        assert len(await client.presets()) >= 5

        long_job = await client.solve(**LONG_SOLVE)
        async for _event in long_job.events():
            break
        assert (await long_job.cancel()).status is JobStatus.cancelled


def test_api_key_from_the_environment(database_path, monkeypatch):
    server = LiveServer(database_path, env={"TENSORCOORD_API_KEY": "s3cret-key"}).start()
    try:
        with Client(server.base_url, api_key="wrong") as client, pytest.raises(ApiError) as refused:
            client.presets()
        assert refused.value.status_code == 401
        monkeypatch.setenv("TENSORCOORD_API_KEY", "s3cret-key")
        with Client(server.base_url) as client:
            assert client.presets()
    finally:
        server.stop()


def _wait_for_log(caplog, text: str, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while not any(text in record.getMessage() for record in caplog.records):
        assert time.monotonic() < deadline, f"no client log line with {text!r}"
        time.sleep(0.02)


def test_llm_profiles_and_an_experiment_through_the_client(server):
    from app.api_models import ExperimentPublic, LLMProfilesPublic

    with Client(server.base_url) as client:
        profiles = client.llm_profiles()
        assert isinstance(profiles, LLMProfilesPublic) and profiles.default == "default"
        assert profiles.source == "environment" and [p.name for p in profiles.data] == ["default"]
        started = client.create_experiment(presets=["easy"], seeds=[0, 1], methods=["independent"])
        assert isinstance(started, ExperimentPublic) and client.experiment(started.id).id == started.id
        experiment = client.wait_experiment(started.id, timeout=300)
        assert isinstance(experiment, ExperimentPublic) and experiment.progress.jobs == 2
        (cell,) = experiment.cells
        assert (cell.problem, cell.method, cell.jobs, cell.finished) == ("easy", "independent", 2, 2)
        rows = list(csv.DictReader(io.StringIO(client.experiment_csv(started.id))))
        assert sorted(r["job_id"] for r in rows) == sorted(experiment.job_ids)


class _LosesTheFirstAnswer(httpx.HTTPTransport):
    """The real server gets every request, but the answer to the first POST is lost on its way back."""

    lost = False

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        response = super().handle_request(request)
        if request.method == "POST" and not self.lost:
            self.lost = True
            response.read()
            raise httpx.ReadError("the connection broke before the answer arrived", request=request)
        return response


class _AsyncLosesTheFirstAnswer(httpx.AsyncHTTPTransport):
    lost = False

    async def handle_async_request(self, request: httpx.Request) -> httpx.Response:
        response = await super().handle_async_request(request)
        if request.method == "POST" and not self.lost:
            self.lost = True
            await response.aread()
            raise httpx.ReadError("the connection broke before the answer arrived", request=request)
        return response


def test_a_retried_experiment_whose_answer_was_lost_is_made_once(server):
    before = httpx.get(f"{server.base_url}/jobs").json()["count"]
    with Client(server.base_url, transport=_LosesTheFirstAnswer(), backoff=0.01) as client:
        started = client.create_experiment(presets=["easy"], seeds=[0, 1, 2], methods=["independent"])
        client.wait_experiment(started.id, timeout=300)
    assert started.progress.jobs == 3
    assert httpx.get(f"{server.base_url}/jobs").json()["count"] == before + 3  # not 6: the retry made none


async def test_a_retried_async_experiment_whose_answer_was_lost_is_made_once(server):
    before = httpx.get(f"{server.base_url}/jobs").json()["count"]
    async with AsyncClient(server.base_url, transport=_AsyncLosesTheFirstAnswer(), backoff=0.01) as client:
        started = await client.create_experiment(presets=["easy"], seeds=[0, 1], methods=["independent"])
        await client.wait_experiment(started.id, timeout=300)
        rows = list(csv.DictReader(io.StringIO(await client.experiment_csv(started.id))))
    assert len(rows) == 2 and {r["job_id"] for r in rows} == set(started.job_ids)
    assert httpx.get(f"{server.base_url}/jobs").json()["count"] == before + 2
