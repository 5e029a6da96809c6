"""The LLM planner against endpoints that answer as today's do (tests/openai_server.py emulates OpenAI's error
bodies and codes): what each kind of endpoint is sent, the errors that fail a solve, the ones that are adapted
to once and remembered, cut answers, refusals, retries, and the first iteration that reaches nobody."""

from __future__ import annotations

import json

import pytest
from openai_server import ERRORS, OpenAIServer, Reply, api_error, last_user_message

from app.core.domain import parse_instance
from app.core.loop.planner import AgentProblem, PlannerFailure
from app.core.models import LLMSettings, SolveConfig
from app.llm.planner import LLMPlanner, solve_with_planner
from app.llm.profiles import read_environment
from app.llm.requests import request_seed

SECRET = "sk-test-0123456789-secret"
INSTANCE = parse_instance(
    {
        "name": "endpoints",
        "grid": {"width": 4, "height": 3, "obstacles": [[1, 1]]},
        "horizon": 6,
        "agents": [
            {"id": "r0", "start": [0, 0], "pickups": [[2, 0]], "goal": [3, 0]},
            {"id": "r1", "start": [3, 2], "goal": [0, 2]},
        ],
    }
)
PLANS = {
    "r0": ["move-E", "move-E", "pick-up", "move-E", "put-down", "wait"],
    "r1": ["move-W", "move-W", "move-W", "wait", "wait", "wait"],
}
VALID = json.dumps({"actions": PLANS["r0"]})
FIRST_BUDGET = 6 * INSTANCE.horizon + 100  # 6 tokens a step plus 100


def problem(agent: str = "r0", **kw) -> AgentProblem:
    return AgentProblem(INSTANCE, agent, INSTANCE.horizon, **kw)


def answer_by_robot(request) -> str:
    text = last_user_message(request)
    if "Robots:" in text:  # the joint request
        return json.dumps({"plans": PLANS})
    return json.dumps({"actions": PLANS["r1" if "You are Robot r1" in text else "r0"]})


@pytest.fixture
def server(monkeypatch):
    for name in ("STYLE", "MODEL", "TEMPERATURE", "MAX_TOKENS", "REASONING_EFFORT", "STRUCTURED_OUTPUT"):
        monkeypatch.delenv(f"TENSORCOORD_LLM_{name}", raising=False)
    with OpenAIServer() as srv:
        monkeypatch.setenv("OPENAI_BASE_URL", srv.base_url)
        monkeypatch.setenv("OPENAI_API_KEY", SECRET)
        monkeypatch.setenv("TENSORCOORD_LLM_MODEL", "gpt-4o")
        yield srv


async def plan(server: OpenAIServer, *replies, budget_directory=None, agent="r0", **settings):
    """One agent planned by a new planner, after pushing ``replies`` onto the server's queue."""
    server.push(*replies)
    planner = LLMPlanner(LLMSettings(**settings), environment=read_environment(budget_directory))
    try:
        return await planner.plan(problem(agent))
    finally:
        await planner.aclose()


# ---------------------------------------------------------------- what each kind of endpoint is sent


@pytest.mark.parametrize(
    "style, settings, expected, absent",
    [
        (None, {}, {"max_tokens": FIRST_BUDGET, "temperature": 0.2}, ["max_completion_tokens", "response_format"]),
        (None, {"structured_output": True}, {"max_tokens": FIRST_BUDGET}, ["max_completion_tokens"]),
        ("openai", {}, {"max_completion_tokens": FIRST_BUDGET, "temperature": 0.2}, ["max_tokens", "reasoning_effort"]),
        (
            "openai",
            {"model": "o3-mini", "reasoning_effort": "low"},
            {"max_completion_tokens": FIRST_BUDGET + 2048, "reasoning_effort": "low"},
            ["max_tokens", "temperature"],
        ),
        ("openai", {"model": "gpt-5-mini"}, {"max_completion_tokens": FIRST_BUDGET + 4096}, ["temperature"]),
        ("openai", {"max_completion_tokens": 700}, {"max_completion_tokens": 700}, ["max_tokens"]),
    ],
)
async def test_the_request_each_kind_of_endpoint_gets(server, monkeypatch, style, settings, expected, absent):
    if style:
        monkeypatch.setenv("TENSORCOORD_LLM_STYLE", style)
    result = await plan(server, VALID, **settings)
    assert result.call.valid
    [request] = server.requests
    assert {name: request.get(name) for name in expected} == expected
    assert [name for name in absent if name in request] == []
    assert request["seed"] == request_seed(0, "r0", 1)
    structured = style == "openai" or settings.get("structured_output")
    assert ("response_format" in request) == bool(structured)
    if structured:
        form = request["response_format"]
        assert form["type"] == "json_schema" and form["json_schema"]["strict"] is True
        schema = form["json_schema"]["schema"]
        assert schema["required"] == ["actions"] and "wait" in schema["properties"]["actions"]["items"]["enum"]


async def test_azure_gets_what_openai_gets_at_its_deployment(server, monkeypatch):
    monkeypatch.setenv("AZURE_OPENAI_ENDPOINT", server.base_url.removesuffix("/v1"))
    monkeypatch.setenv("AZURE_OPENAI_API_KEY", SECRET)
    monkeypatch.setenv("OPENAI_API_VERSION", "2024-10-21")
    server.push(VALID)
    planner = LLMPlanner(LLMSettings(model="my-deployment"), kind="azure", environment=read_environment())
    result = await planner.plan(problem())
    await planner.aclose()
    assert result.call.valid
    [request] = server.requests
    assert request["max_completion_tokens"] == FIRST_BUDGET and "max_tokens" not in request
    assert request["response_format"]["json_schema"]["strict"] is True


async def test_the_joint_request_asks_for_one_array_per_agent(server, monkeypatch):
    monkeypatch.setenv("TENSORCOORD_LLM_STYLE", "openai")
    server.responder = answer_by_robot
    planner = LLMPlanner(LLMSettings(), environment=read_environment())
    results = await planner.plan_joint([problem("r0"), problem("r1")])
    await planner.aclose()
    assert [r.actions for r in results] == [PLANS["r0"], PLANS["r1"]]
    [request] = server.requests
    plans = request["response_format"]["json_schema"]["schema"]["properties"]["plans"]
    assert plans["required"] == ["r0", "r1"] and set(plans["properties"]) == {"r0", "r1"}
    assert request["max_completion_tokens"] == 6 * 2 * INSTANCE.horizon + 100
    assert request["seed"] == request_seed(0, "*", 1)


def test_seeds_follow_the_solve_the_agent_and_the_iteration():
    seeds = {request_seed(s, a, k) for s in (0, 1) for a in ("r0", "r1") for k in (1, 2)}
    assert len(seeds) == 8 and request_seed(0, "r0", 1) == request_seed(0, "r0", 1)


# ---------------------------------------------------------------- errors retrying cannot fix


@pytest.mark.parametrize(
    "reply, words",
    [
        (ERRORS["invalid_api_key"], ["HTTP 401 invalid_api_key", "Incorrect API key provided"]),
        (ERRORS["model_not_found"], ["HTTP 404 model_not_found", "does not exist"]),
        (Reply(status=403, error=api_error("Project does not have access.", "model_access_denied")), ["HTTP 403"]),
        (Reply(status=400, error=api_error("Invalid 'messages': empty.", "invalid_value", "messages")), ["HTTP 400"]),
        (Reply(status=429, error=api_error("You exceeded your quota.", "insufficient_quota")), ["insufficient_quota"]),
    ],
)
async def test_fatal_answers_fail_at_once_quoting_the_endpoint(server, reply, words):
    with pytest.raises(PlannerFailure) as failure:
        await plan(server, reply, VALID, retries=2)
    message = str(failure.value)
    assert all(word in message for word in words) and server.base_url in message and "'gpt-4o'" in message
    assert SECRET not in message and "sk-test-***" not in message.replace("sk-***", "")
    assert len(server.requests) == 1  # no retry, no fallback


async def test_a_wrong_key_and_a_wrong_model_as_the_real_api_answers_them(server, monkeypatch):
    server.key, server.models = "sk-the-right-key", {"gpt-4o": "chat"}
    with pytest.raises(PlannerFailure, match="invalid_api_key"):
        await plan(server, VALID)
    monkeypatch.setenv("OPENAI_API_KEY", "sk-the-right-key")
    with pytest.raises(PlannerFailure, match="model_not_found.*gpt-4oo"):
        await plan(server, VALID, model="gpt-4oo")


@pytest.mark.parametrize("method", ["tensor_coord", "independent", "round_robin", "joint"])
async def test_a_fatal_answer_fails_every_method(server, method):
    server.responder = lambda request: ERRORS["invalid_api_key"]
    config = SolveConfig(planner="openai", method=method, repair="auto", llm=LLMSettings(retries=0))
    with pytest.raises(PlannerFailure, match="HTTP 401"):
        await solve_with_planner(INSTANCE, config)


@pytest.mark.parametrize("method", ["tensor_coord", "independent", "round_robin", "joint"])
async def test_a_first_iteration_that_reaches_nobody_fails(server, method):
    server.responder = lambda request: ERRORS["overloaded"]
    config = SolveConfig(planner="openai", method=method, llm=LLMSettings(retries=1))
    with pytest.raises(PlannerFailure, match="no planner call of the first iteration reached the endpoint.*503"):
        await solve_with_planner(INSTANCE, config)


async def test_transport_failures_of_some_calls_keep_the_fallback(server):
    server.responder = lambda request: (
        ERRORS["overloaded"] if "You are Robot r1" in last_user_message(request) else answer_by_robot(request)
    )
    config = SolveConfig(planner="openai", max_iterations=1, repair="none", llm=LLMSettings(retries=0))
    result = await solve_with_planner(INSTANCE, config)
    calls = {c.agent_id: c for c in result.iterations[0].planner_calls}
    assert calls["r0"].valid and calls["r1"].fallback == "wait" and calls["r1"].error_kinds == ["server_error"]


# ---------------------------------------------------------------- adapted once, remembered


async def test_a_reasoning_model_unknown_by_name_is_adapted_to_once_and_remembered(server, tmp_path):
    server.models = {"think-1": "reasoning"}
    first = await plan(server, VALID, VALID, VALID, model="think-1", budget_directory=str(tmp_path))
    assert first.call.valid and first.call.error_kinds == ["unsupported_parameter"]
    sent = server.requests
    assert "max_tokens" in sent[0] and "max_completion_tokens" in sent[1] and "temperature" in sent[1]
    assert sent[2]["max_completion_tokens"] == FIRST_BUDGET and "temperature" not in sent[2]
    # another planner (another solve's process) of the same server starts with what was learned
    again = await plan(server, model="think-1", budget_directory=str(tmp_path))
    assert again.call.valid and again.call.error_kinds == [] and len(server.requests) == 4
    assert "max_tokens" not in server.requests[3] and "temperature" not in server.requests[3]


async def test_a_400_about_response_format_turns_it_off_for_that_model(server, monkeypatch, tmp_path):
    monkeypatch.setenv("TENSORCOORD_LLM_STYLE", "openai")
    server.push(ERRORS["response_format"], VALID, VALID, VALID)
    result = await plan(server, budget_directory=str(tmp_path))
    assert result.call.valid and result.call.error_kinds == ["structured_output_unsupported"]
    assert "response_format" in server.requests[0] and "response_format" not in server.requests[1]
    await plan(server, budget_directory=str(tmp_path))
    assert "response_format" not in server.requests[2]
    await plan(server, budget_directory=str(tmp_path), model="gpt-4.1")  # another model: asked again
    assert "response_format" in server.requests[3]


# ---------------------------------------------------------------- per-call errors


CUT = Reply(content='{"actions": ["move-E", "move-E", "pi', finish_reason="length")


async def test_a_cut_answer_is_asked_again_with_twice_the_budget(server):
    result = await plan(server, CUT, VALID)
    assert result.call.valid and result.call.error_kinds == ["truncated"] and result.call.retries == 1
    assert [r["max_tokens"] for r in server.requests] == [FIRST_BUDGET, 2 * FIRST_BUDGET]
    assert server.requests[1]["messages"] == server.requests[0]["messages"]  # the same question


async def test_an_agent_costs_at_most_four_requests(server):
    result = await plan(server, CUT, CUT, CUT, CUT, VALID)
    assert result.call.fallback == "wait" and result.call.error_kinds == ["truncated"]
    assert result.call.error == f"the answer was cut at {4 * FIRST_BUDGET} tokens (finish_reason length)"
    assert [r["max_tokens"] for r in server.requests] == [
        FIRST_BUDGET,
        2 * FIRST_BUDGET,
        2 * FIRST_BUDGET,
        4 * FIRST_BUDGET,
    ]
    assert "cut at" in last_user_message(server.requests[2])  # the follow-up says why


async def test_the_budget_never_passes_the_cap(server, monkeypatch):
    monkeypatch.setenv("TENSORCOORD_LLM_MAX_COMPLETION_TOKENS_CAP", "200")
    await plan(server, CUT, CUT, CUT, VALID)
    assert [r["max_tokens"] for r in server.requests] == [FIRST_BUDGET, 200, 200]


@pytest.mark.parametrize(
    "reply, kind, error",
    [
        (Reply(content=None, refusal="I'm sorry, I can't help with that."), "refusal", "the model refused"),
        (ERRORS["context_length"], "context_length", "maximum context length"),
        (Reply(content="", finish_reason="content_filter"), "content_filter", "content filter"),
    ],
)
async def test_per_call_errors_fall_back_without_asking_again(server, reply, kind, error):
    result = await plan(server, reply, VALID)
    assert result.call.fallback == "wait" and result.call.error_kinds == [kind] and error in result.call.error
    assert len(server.requests) == 1


async def test_429_waits_as_told_then_gives_up_as_rate_limited(server):
    result = await plan(server, ERRORS["rate_limited"], VALID, retries=2)
    assert result.call.valid and result.call.retries == 1 and result.call.error_kinds == []
    result = await plan(server, *[ERRORS["rate_limited"]] * 3, retries=2)
    assert result.call.fallback == "wait" and result.call.error_kinds == ["rate_limited"]
    assert "Rate limit reached" in result.call.error and len(server.requests) == 5


async def test_503_is_retried_then_falls_back(server):
    result = await plan(server, *[ERRORS["overloaded"]] * 2, VALID, retries=2)
    assert result.call.valid and result.call.retries == 2
    result = await plan(server, *[ERRORS["overloaded"]] * 2, retries=1)
    assert result.call.fallback == "wait" and result.call.error_kinds == ["server_error"]


async def test_reasoning_and_cached_tokens_are_recorded(server):
    result = await plan(server, Reply(content=VALID, completion_tokens=90, reasoning_tokens=64, cached_tokens=8))
    call = result.call
    assert (call.completion_tokens, call.reasoning_tokens, call.cached_tokens) == (90, 64, 8)
