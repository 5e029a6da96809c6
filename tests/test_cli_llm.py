"""``tensor-coord solve`` with an LLM planner, as a user runs it, against a local server that answers as OpenAI's
API does: a wrong key, a wrong model and a missing one fail with one line and exit 1; a reasoning model is sent
what it takes; plans from the fallback are never a bare CONVERGED; the exit status says how the solve ended."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from openai_server import TWO_ROBOT_PLANS, TWO_ROBOTS, OpenAIServer, answer_two_robots

KEY = "sk-right-key-0123456789"


@pytest.fixture
def llm():
    with OpenAIServer(answer_two_robots, key=KEY, models={"gpt-4o": "chat", "o3-mini": "reasoning"}) as server:
        yield server


@pytest.fixture
def instance_file(tmp_path):
    path = tmp_path / "instance.json"
    path.write_text(json.dumps(TWO_ROBOTS))
    return str(path)


def solve(server: OpenAIServer, *args, key: str = KEY, model: str | None = "gpt-4o", **variables):
    env = {k: v for k, v in os.environ.items() if not k.startswith(("TENSORCOORD_LLM_", "OPENAI_", "AZURE_"))}
    env |= {"OPENAI_BASE_URL": server.base_url, "OPENAI_API_KEY": key, **variables}
    if model:
        env["TENSORCOORD_LLM_MODEL"] = model
    proc = subprocess.run(
        [sys.executable, "-m", "app.cli", "solve", *args, "--planner", "openai"],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    return proc.returncode, proc.stdout, proc.stderr


def last_line(err: str) -> str:
    return err.strip().splitlines()[-1]


def test_a_wrong_key_exits_1_with_the_endpoints_message(llm, instance_file):
    code, out, err = solve(llm, instance_file, key="sk-wrong-key-9876543210")
    assert code == 1 and out == ""
    assert last_line(err).startswith("tensor-coord: the openai endpoint") and "HTTP 401 invalid_api_key" in err
    assert "sk-wrong-key-9876543210" not in err and "Traceback" not in err
    assert len(llm.requests) == 2  # the first iteration's two agents, asked at once; nothing retried


def test_a_wrong_model_exits_1_naming_it(llm, instance_file):
    code, out, err = solve(llm, instance_file, "--model", "gpt-4oo")
    assert code == 1 and out == ""
    assert "HTTP 404 model_not_found" in last_line(err) and "gpt-4oo" in last_line(err)


def test_a_missing_model_exits_1_naming_the_variable(llm, instance_file):
    code, _, err = solve(llm, instance_file, model=None)
    assert code == 1 and "TENSORCOORD_LLM_MODEL" in last_line(err) and not llm.requests


def test_a_reasoning_model_gets_what_it_takes(llm, instance_file):
    code, out, err = solve(
        llm, instance_file, "--model", "o3-mini", "--reasoning-effort", "low", "--json", TENSORCOORD_LLM_STYLE="openai"
    )
    assert code == 0, err
    result = json.loads(out)
    assert result["success"] and result["final_plans"] == TWO_ROBOT_PLANS
    assert result["usage"]["planner_calls"] == 2 and result["usage"]["planner_fallbacks"] == 0
    assert result["usage"]["planner_errors"] == {}
    for request in llm.requests:
        assert "temperature" not in request and "max_tokens" not in request
        assert request["max_completion_tokens"] == 6 * 6 + 100 + 2048 and request["reasoning_effort"] == "low"


def test_fallback_plans_are_never_a_bare_converged(llm, instance_file):
    llm.responder = lambda request: "I would rather not."
    code, out, err = solve(llm, instance_file, "--iterations", "1")
    assert code == 3, err  # conflict-free (everyone waits), tasks undone
    headline = out.splitlines()[0]
    assert headline.startswith("CONVERGED WITH FALLBACK PLANS (2 of 2 plans from the fallback)")
    assert "planner errors (calls by kind): invalid_answer 2" in out
    code, out, _ = solve(llm, instance_file, "--iterations", "1", "--json")
    usage = json.loads(out)["usage"]
    assert usage["planner_fallbacks"] == 2 and usage["planner_errors"] == {"invalid_answer": 2}


def test_help_documents_the_exit_status():
    out = subprocess.run(
        [sys.executable, "-m", "app.cli", "solve", "--help"], capture_output=True, text=True, check=True
    ).stdout
    for status in ("0  done", "1  failed", "2  bad input", "3  solve ran, but the result falls short"):
        assert status in out
