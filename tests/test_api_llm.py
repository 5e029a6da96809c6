"""A real ``tensor-coord serve`` and the Python client against a local server that answers as OpenAI's API does:
a wrong key and a wrong model fail the job (status failed, the endpoint's message, no plans, no repair), a
reasoning model is adapted to once and remembered for the server's later solves, and the fallbacks and
errors by kind are in the job's usage, the events and the client's models."""

from __future__ import annotations

import json

import httpx
import pytest
from conftest import LiveServer
from openai_server import TWO_ROBOT_PLANS, TWO_ROBOTS, OpenAIServer, answer_two_robots

from app.api_models import JobStatus
from app.client import Client

KEY = "sk-served-key-0123456789"


@pytest.fixture(scope="module")
def llm():
    models = {"gpt-4o": "chat", "think-1": "reasoning"}
    with OpenAIServer(answer_two_robots, key=KEY, models=models) as server:
        yield server


@pytest.fixture(scope="module")
def served(tmp_path_factory, llm):
    env = {"OPENAI_BASE_URL": llm.base_url, "OPENAI_API_KEY": KEY, "TENSORCOORD_LLM_MODEL": "gpt-4o"}
    live = LiveServer(tmp_path_factory.mktemp("api-llm") / "service.db", env=env).start()
    try:
        yield live
    finally:
        live.stop()


@pytest.fixture
def fresh(llm):
    """The LLM server's record of requests emptied, its key the served one again at the end."""
    llm.requests.clear()
    yield llm
    llm.key = KEY


def solve_over_http(served: LiveServer, **llm_settings) -> dict:
    body = {"instance": TWO_ROBOTS, "config": {"planner": "openai", "llm": {"retries": 0, **llm_settings}}}
    with httpx.Client(base_url=served.base_url, timeout=30) as http:
        accepted = http.post("/solve", json=body)
        assert accepted.status_code == 202, accepted.text
        with http.stream("GET", f"/jobs/{accepted.json()['job_id']}/events") as events:
            lines = [line for line in events.iter_lines() if line.startswith("data: ")]
        job = http.get(f"/jobs/{accepted.json()['job_id']}").json()
        job["events"] = [json.loads(line.removeprefix("data: ")) for line in lines]
        job["iterations_listed"] = http.get(f"/jobs/{job['id']}/iterations").json()["count"]
    return job


def test_a_wrong_key_fails_the_job_quoting_the_endpoint(served, fresh):
    fresh.key = "sk-a-key-the-served-one-is-not"
    job = solve_over_http(served)
    assert job["status"] == "failed" and job["summary"] is None and job["final_plans"] is None
    assert job["error"].startswith("the openai endpoint") and "HTTP 401 invalid_api_key" in job["error"]
    assert KEY not in job["error"] and job["repair"] is None and job["iterations_listed"] == 0
    assert job["usage"]["planner_fallbacks"] == 0 and len(fresh.requests) == 2  # one per agent, no retry


def test_a_wrong_model_fails_the_job_naming_it(served, fresh):
    job = solve_over_http(served, model="gpt-4oo")
    assert job["status"] == "failed" and "HTTP 404 model_not_found" in job["error"] and "gpt-4oo" in job["error"]
    assert job["events"][-1]["status"] == "failed"


def test_a_reasoning_model_is_adapted_to_once_for_every_later_solve(served, fresh):
    first = solve_over_http(served, model="think-1")
    assert first["status"] == "succeeded", first["error"]
    assert first["summary"]["success"] and first["final_plans"] == TWO_ROBOT_PLANS
    assert first["usage"]["planner_fallbacks"] == 0
    assert first["usage"]["planner_errors"] == {"unsupported_parameter": 2}  # both agents asked at once
    iteration = first["events"][0]
    assert iteration["planner_fallbacks"] == 0 and iteration["planner_errors"] == {"unsupported_parameter": 2}
    assert any("max_tokens" in r for r in fresh.requests) and any("temperature" in r for r in fresh.requests)
    fresh.requests.clear()
    again = solve_over_http(served, model="think-1")  # another solve process of the same server
    assert again["status"] == "succeeded" and again["usage"]["planner_errors"] == {}
    assert len(fresh.requests) == 2
    assert all(
        "max_tokens" not in r and "temperature" not in r and "max_completion_tokens" in r for r in fresh.requests
    )


def test_fallbacks_are_counted_in_the_usage(served, fresh):
    fresh.responder = lambda request: "I would rather not."
    try:
        job = solve_over_http(served, model="gpt-4o")
    finally:
        fresh.responder = answer_two_robots
    assert job["status"] == "succeeded"  # some answers came back: the paper's fallback stands, counted
    calls = job["usage"]["planner_calls"]
    assert job["usage"]["planner_fallbacks"] == calls and job["usage"]["planner_errors"] == {"invalid_answer": calls}
    assert job["events"][-1]["usage"]["planner_fallbacks"] == calls


def test_the_python_client_sees_the_same(served, fresh):
    with Client(served.base_url) as client:
        config = {"planner": "openai", "llm": {"model": "gpt-4oo", "retries": 0}}
        failed = client.solve(instance=TWO_ROBOTS, config=config).wait(timeout=120)
        assert failed.status is JobStatus.failed and "model_not_found" in failed.error
        fresh.key = "sk-not-the-key-0000"
        config["llm"]["model"] = "gpt-4o"
        refused = client.solve(instance=TWO_ROBOTS, config=config).wait(timeout=120)
        assert refused.status is JobStatus.failed and "invalid_api_key" in refused.error
        fresh.key = KEY
        config["llm"]["model"] = "think-1"
        done = client.solve(instance=TWO_ROBOTS, config=config).wait(timeout=120)
        assert done.status is JobStatus.succeeded and done.summary.success
        assert done.usage.planner_fallbacks == 0 and done.usage.planner_calls == 2
