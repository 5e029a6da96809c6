"""The LLM planner against a real OpenAI-protocol server on 127.0.0.1: parsing, validation, fallback, records."""

from __future__ import annotations

import asyncio
import json
import socket
import threading

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from openai_server import OpenAIServer, Reply, last_user_message

from app.core.domain import ACTIONS, parse_instance
from app.core.loop.constraints import Constraint
from app.core.loop.planner import AgentProblem, PlannerFailure
from app.core.models import LLMSettings
from app.llm.planner import (
    AnswerError,
    LLMPlanner,
    check_plan,
    normalize_action,
    parse_actions,
    parse_joint_actions,
)
from app.llm.profiles import read_environment
from app.llm.requests import request_seed
from app.llm.settings import endpoint_style, is_reasoning_model, resolve

SECRET = "sk-test-secret-never-recorded"

INSTANCE = parse_instance(
    {
        "name": "llm-test",
        "grid": {"width": 4, "height": 3, "obstacles": [[1, 1]]},
        "horizon": 6,
        "agents": [
            {"id": "r0", "start": [0, 0], "pickups": [[2, 0]], "goal": [3, 0]},
            {"id": "r1", "start": [3, 2], "goal": [0, 2]},
        ],
    }
)
R0_PLAN = ["move-E", "move-E", "pick-up", "move-E", "put-down", "wait"]
R1_PLAN = ["move-W", "move-W", "move-W", "wait", "wait", "wait"]
VALID = json.dumps({"actions": R0_PLAN})


def problem(agent: str = "r0", **kw) -> AgentProblem:
    return AgentProblem(INSTANCE, agent, INSTANCE.horizon, **kw)


@pytest.fixture
def server(monkeypatch):
    with OpenAIServer() as srv:
        monkeypatch.setenv("OPENAI_BASE_URL", srv.base_url)
        monkeypatch.setenv("OPENAI_API_KEY", SECRET)
        monkeypatch.setenv("TENSORCOORD_LLM_MODEL", "test-model")
        yield srv


async def plan_once(server: OpenAIServer, *replies, fallback="wait", **settings) -> tuple:
    server.push(*replies)
    planner = LLMPlanner(LLMSettings(**settings), kind="openai", fallback=fallback)
    try:
        return await planner.plan(problem()), planner
    finally:
        await planner.aclose()


# ---------------------------------------------------------------- parsing


@pytest.mark.parametrize(
    "answer",
    [
        VALID,
        f"```json\n{VALID}\n```",
        f"```\n{VALID}\n```",
        json.dumps(R0_PLAN),
        f"Here is the plan for Robot r0:\n{VALID}\nIt avoids the obstacle.",
        f"Sure! ```json\n{json.dumps(R0_PLAN)}\n``` Done.",
        json.dumps({"plan": R0_PLAN}),
        json.dumps({"actions": [{"t": t, "action": a} for t, a in enumerate(R0_PLAN)]}),
        json.dumps({"actions": ["east", "E", "pickup", "right", "drop", "stay"]}),
        json.dumps({"actions": ["MOVE_E", "move east", "Pick Up", "move-e", "put_down", "noop"]}),
    ],
)
def test_every_answer_format_parses_to_the_same_plan(answer):
    assert parse_actions(answer) == R0_PLAN


@pytest.mark.parametrize(
    "alias, action",
    [
        ("north", "move-N"),
        ("N", "move-N"),
        ("up", "move-N"),
        ("move_north", "move-N"),
        ("south", "move-S"),
        ("S", "move-S"),
        ("down", "move-S"),
        ("east", "move-E"),
        ("E", "move-E"),
        ("right", "move-E"),
        ("west", "move-W"),
        ("W", "move-W"),
        ("left", "move-W"),
        ("pickup", "pick-up"),
        ("pick_up", "pick-up"),
        ("drop", "put-down"),
        ("putdown", "put-down"),
        ("stay", "wait"),
        ("WAIT", "wait"),
        ("idle", "wait"),
    ],
)
def test_aliases(alias, action):
    assert normalize_action(alias) == action


@pytest.mark.parametrize(
    "answer, message",
    [
        ("", "empty"),
        ("   ", "empty"),
        ("I cannot help with that.", "no JSON"),
        ('{"actions": ["move-E", ', "no JSON"),
        ('{"actions": ["fly"]}', "'fly' is not an action"),
        ('{"route": "north"}', "no JSON"),
    ],
)
def test_unparseable_answers_say_why(answer, message):
    with pytest.raises(AnswerError, match=message):
        parse_actions(answer)


@settings(max_examples=60, deadline=None)
@given(
    actions=st.lists(st.sampled_from(ACTIONS), min_size=1, max_size=40),
    prose=st.sampled_from(["", "Plan:\n", "Here you go ", "```json\n"]),
)
def test_parse_round_trips_any_action_list(actions, prose):
    closing = "\n```" if prose.startswith("```") else ""
    assert parse_actions(prose + json.dumps({"actions": actions}) + closing) == actions


def test_joint_answers_parse_per_agent():
    text = "Plans:\n" + json.dumps({"plans": {"r0": R0_PLAN, "r1": ["north", "fly"]}})
    parsed = parse_joint_actions(text, ["r0", "r1"])
    assert parsed["r0"] == R0_PLAN
    assert isinstance(parsed["r1"], AnswerError)
    assert parse_joint_actions(json.dumps([R0_PLAN, R1_PLAN]), ["r0", "r1"]) == {"r0": R0_PLAN, "r1": R1_PLAN}


@pytest.mark.parametrize(
    "actions, message",
    [
        (R0_PLAN[:-1], "exactly 6"),
        (R0_PLAN + ["wait"], "exactly 6"),
        (["move-N"] * 6, "invalid actions"),
        (["wait"] * 6, "does not achieve the task"),
    ],
)
def test_check_plan_simulates_the_agent_alone(actions, message):
    with pytest.raises(AnswerError, match=message):
        check_plan(problem(), actions)
    check_plan(problem(), R0_PLAN)


# ---------------------------------------------------------------- settings


LLM_VARIABLES = ("MODEL", "TEMPERATURE", "MAX_TOKENS", "MAX_COMPLETION_TOKENS", "REASONING_EFFORT", "STYLE")


@pytest.fixture
def clean_llm_env(monkeypatch):
    for name in LLM_VARIABLES:
        monkeypatch.delenv(f"TENSORCOORD_LLM_{name}", raising=False)
    for name in ("OPENAI_BASE_URL", "OPENAI_API_KEY"):
        monkeypatch.delenv(name, raising=False)
    return monkeypatch


def test_settings_come_from_the_solve_then_the_environment_then_the_model(clean_llm_env):
    resolved = resolve("openai", LLMSettings(model="gpt-4o"), read_environment())
    assert (resolved.style, resolved.reasoning, resolved.temperature, resolved.structured_output) == (
        "openai",
        False,
        0.2,
        True,
    )
    assert (resolved.max_completion_tokens, resolved.timeout, resolved.retries, resolved.concurrency) == (
        None,
        60,
        2,
        8,
    )
    clean_llm_env.setenv("TENSORCOORD_LLM_MODEL", "env-model")
    clean_llm_env.setenv("TENSORCOORD_LLM_TEMPERATURE", "0.7")
    clean_llm_env.setenv("TENSORCOORD_LLM_MAX_TOKENS", "900")  # the old name of max_completion_tokens
    clean_llm_env.setenv("TENSORCOORD_LLM_CONCURRENCY", "3")
    resolved = resolve("openai", LLMSettings(temperature=0.0), read_environment())
    assert (resolved.model, resolved.temperature, resolved.max_completion_tokens, resolved.concurrency) == (
        "env-model",
        0.0,
        900,
        3,
    )
    assert resolve("openai", LLMSettings(max_tokens=1200), read_environment()).max_completion_tokens == 1200
    reasoning = resolve("openai", LLMSettings(model="o3-mini"), read_environment())
    assert reasoning.reasoning and reasoning.temperature is None  # o3 takes only its default


@pytest.mark.parametrize(
    "model, reasoning",
    [
        ("o1", True),
        ("o3-mini", True),
        ("o4-mini-2025-04-16", True),
        ("gpt-5", True),
        ("gpt-5-mini", True),
        ("gpt-6", True),
        ("openai/o3", True),
        ("gpt-4o", False),
        ("gpt-4.1-mini", False),
        ("llama3.1:8b", False),
        ("omni-moderation", False),
    ],
)
def test_reasoning_models_are_known_by_name(model, reasoning):
    assert is_reasoning_model(model) is reasoning


@pytest.mark.parametrize(
    "kind, base_url, declared, style",
    [
        ("openai", None, None, "openai"),
        ("openai", "https://api.openai.com/v1", None, "openai"),
        ("openai", "http://127.0.0.1:8000/v1", None, "compatible"),
        ("openai", "http://proxy.internal/v1", "openai", "openai"),
        ("azure", None, None, "azure"),
    ],
)
def test_which_endpoint_is_which(kind, base_url, declared, style):
    assert endpoint_style(kind, base_url, declared) == style


@pytest.mark.parametrize("variable, value", [("TENSORCOORD_LLM_MAX_TOKENS", "lots"), ("TENSORCOORD_LLM_RETRIES", "-1")])
def test_bad_env_values_name_the_variable(monkeypatch, variable, value):
    monkeypatch.setenv(variable, value)
    with pytest.raises(ValueError, match=variable):
        read_environment()


def test_missing_model_is_a_configuration_error(monkeypatch):
    monkeypatch.delenv("TENSORCOORD_LLM_MODEL", raising=False)
    monkeypatch.setenv("OPENAI_API_KEY", SECRET)
    with pytest.raises(PlannerFailure, match="TENSORCOORD_LLM_MODEL.*config.llm.model"):
        LLMPlanner(LLMSettings(), kind="openai")


def test_azure_needs_its_endpoint(monkeypatch):
    monkeypatch.delenv("AZURE_OPENAI_ENDPOINT", raising=False)
    with pytest.raises(PlannerFailure, match="AZURE_OPENAI_ENDPOINT"):
        LLMPlanner(LLMSettings(model="deployment"), kind="azure")


# ---------------------------------------------------------------- calls against the server


async def test_valid_answer_is_used_and_recorded(server):
    constraint = Constraint(kind="avoid", agent="r0", t=2, cell=(2, 0), other="r1")
    server.push(VALID)
    planner = LLMPlanner(LLMSettings(), kind="openai")
    result = await planner.plan(problem(constraints=(constraint,), iteration=3))
    await planner.aclose()
    call = result.call
    assert result.actions == R0_PLAN
    assert call.valid and call.fallback is None and call.error is None
    assert (call.iteration, call.retries, call.prompt_tokens, call.completion_tokens) == (3, 0, 10, 5)
    assert call.response == VALID and call.latency_ms > 0
    for piece in (
        "4 x 3",
        "Obstacles: [1, 1]",
        "move-N is y+1",
        "Start [0, 0]",
        "[2, 0]",
        "goal [3, 0]",
        "exactly 6 actions",
        constraint.text,
    ):
        assert piece in call.prompt
    request = server.requests[0]
    assert request["model"] == "test-model"
    # a local server is OpenAI-compatible: max_tokens, from the horizon (6 tokens a step + 100), no schema
    assert request["temperature"] == 0.2 and request["max_tokens"] == 6 * 6 + 100
    assert "response_format" not in request and "max_completion_tokens" not in request
    assert request["seed"] == request_seed(0, "r0", 3)


async def test_wrong_answer_gets_one_follow_up_with_the_error(server):
    result, _ = await plan_once(server, json.dumps({"actions": R0_PLAN[:3]}), VALID)
    assert result.actions == R0_PLAN and result.call.valid
    assert result.call.retries == 1
    follow_up = last_user_message(server.requests[1])
    assert "not accepted" in follow_up and "exactly 6" in follow_up
    assert [m["role"] for m in server.requests[1]["messages"]] == ["system", "user", "assistant", "user"]


@pytest.mark.parametrize(
    "replies, error",
    [
        (["{not json", "still not json"], "no JSON"),
        ([json.dumps({"actions": R0_PLAN[:2]})] * 2, "exactly 6"),
        ([json.dumps({"actions": ["wait"] * 6})] * 2, "does not achieve"),
        ([Reply(content="")], "empty content"),
        ([Reply(content=None)], "empty content"),
        ([Reply(status=500)] * 3, "HTTP 500"),
        ([Reply(status=429)] * 3, "HTTP 429"),
        ([Reply(body="<html>gateway error</html>")], "not a chat completion"),
        ([Reply(body='{"choices": []}')], "empty content"),
        ([Reply(body='{"object": "list"}')], "empty content"),
    ],
)
async def test_failures_fall_back_to_waiting(server, replies, error):
    result, _ = await plan_once(server, *replies, retries=2)
    assert result.actions == ["wait"] * 6
    assert result.call.fallback == "wait" and not result.call.valid
    assert error in result.call.error


async def test_transport_errors_use_the_sdk_retries(server):
    result, _ = await plan_once(server, Reply(status=500), Reply(status=429), VALID, retries=2)
    assert result.actions == R0_PLAN and result.call.retries == 2
    assert len(server.requests) == 3
    result, _ = await plan_once(server, *[Reply(status=500)] * 2, retries=1)
    assert result.call.fallback == "wait" and result.call.retries == 1
    assert len(server.requests) == 5


async def test_timeout_falls_back(server):
    result, _ = await plan_once(server, Reply(content=VALID, delay=1.0), timeout=0.2, retries=0)
    assert result.call.fallback == "wait" and "timed out" in result.call.error


async def test_refused_connection_falls_back(monkeypatch):
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    monkeypatch.setenv("OPENAI_BASE_URL", f"http://127.0.0.1:{port}/v1")
    monkeypatch.setenv("OPENAI_API_KEY", SECRET)
    planner = LLMPlanner(LLMSettings(model="m", retries=0), kind="openai")
    result = await planner.plan(problem())
    await planner.aclose()
    assert result.call.fallback == "wait" and "connect" in result.call.error


async def test_builtin_fallback_gives_a_valid_plan(server):
    result, _ = await plan_once(server, "nonsense", "more nonsense", fallback="builtin")
    assert result.call.fallback == "builtin"
    check_plan(problem(), result.actions)


async def test_the_api_key_is_never_recorded(server):
    results = []
    for replies in ([VALID], [Reply(status=500)] * 3, ["junk", "junk"]):
        result, _ = await plan_once(server, *replies)
        results.append(result)
    assert server.headers[0]["authorization"] == f"Bearer {SECRET}"  # it was sent ...
    for result in results:
        assert SECRET not in result.call.model_dump_json()  # ... and never kept


async def test_concurrency_is_bounded(server):
    in_flight, peak, lock = [0], [0], threading.Lock()

    def slow(request):
        with lock:
            in_flight[0] += 1
            peak[0] = max(peak[0], in_flight[0])
        threading.Event().wait(0.05)
        with lock:
            in_flight[0] -= 1
        return Reply(content=VALID)

    server.responder = slow
    planner = LLMPlanner(LLMSettings(concurrency=2), kind="openai")
    results = await asyncio.gather(*[planner.plan(problem()) for _ in range(6)])
    await planner.aclose()
    assert all(r.call.valid for r in results)
    assert 1 <= peak[0] <= 2


async def test_plan_joint_is_one_request_validated_per_agent(server):
    server.push(json.dumps({"plans": {"r0": R0_PLAN, "r1": ["move-N"] * 6}}))
    planner = LLMPlanner(LLMSettings(), kind="openai", fallback="wait")
    results = await planner.plan_joint([problem("r0"), problem("r1")])
    await planner.aclose()
    assert len(server.requests) == 1
    assert "Robot r0" in last_user_message(server.requests[0]) and "Robot r1" in last_user_message(server.requests[0])
    assert results[0].actions == R0_PLAN and results[0].call.valid
    assert results[1].actions == ["wait"] * 6 and results[1].call.fallback == "wait"
    assert results[0].call.prompt and results[0].call.prompt_tokens == 10
    assert results[1].call.prompt is None and results[1].call.prompt_tokens is None


async def test_plan_joint_transport_error_falls_back_for_everyone(server):
    server.push(*[Reply(status=500)] * 2)
    planner = LLMPlanner(LLMSettings(retries=1), kind="openai", fallback="builtin")
    results = await planner.plan_joint([problem("r0"), problem("r1")])
    await planner.aclose()
    assert [r.call.fallback for r in results] == ["builtin", "builtin"]
    for p, r in zip([problem("r0"), problem("r1")], results):
        check_plan(p, r.actions)


async def test_cancellation_propagates(server):
    server.push(Reply(content=VALID, delay=2.0))
    planner = LLMPlanner(LLMSettings(), kind="openai")
    task = asyncio.create_task(planner.plan(problem()))
    while not server.requests:
        await asyncio.sleep(0.01)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    await planner.aclose()
