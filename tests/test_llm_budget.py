"""LLM calls within budget: one cap on requests at once and per minute for every solve a server runs, in
whatever process, and a provider's 429 pausing all of them."""

from __future__ import annotations

import asyncio
import multiprocessing

import pytest
from conftest import both_backends, wait_for_job
from openai_server import TWO_ROBOTS, OpenAIServer, Reply, answer_two_robots

from app.core.domain import parse_instance
from app.core.instances import preset
from app.core.loop.planner import AgentProblem
from app.core.models import LLMSettings
from app.llm import budget as budget_module
from app.llm.budget import LLMBudget, LLMBudgetSettings
from app.llm.planner import LLMPlanner, request_budget
from app.llm.profiles import read_environment
from app.llm.requests import expected_tokens
from app.llm.retry import retry_after_seconds

LLM_SOLVE = {
    "preset": "hard",
    "config": {
        "planner": "openai",
        "max_iterations": 1,
        "repair": "none",
        "llm": {"model": "test-model", "retries": 0},
    },
}


@both_backends
async def test_ten_solves_never_send_more_than_max_in_flight(make_client, llm_server, monkeypatch):
    monkeypatch.setenv("TENSORCOORD_LLM_MAX_IN_FLIGHT", "4")
    async with make_client(max_concurrent_jobs=10) as client:
        ids = [(await client.post("/solve", json={**LLM_SOLVE, "seed": k})).json()["job_id"] for k in range(10)]
        jobs = [await wait_for_job(client, job_id, timeout=300) for job_id in ids]
    assert {job["status"] for job in jobs} == {"succeeded"}
    assert sum(job["usage"]["planner_calls"] for job in jobs) == 10 * 4  # one call per agent, each asked twice
    assert len(llm_server.requests) == 10 * 4 * 2
    assert llm_server.max_in_flight == 4  # four solves' planners alone would ask for 32 at once


async def test_a_429_pauses_every_planner_of_the_budget(tmp_path, llm_server):
    shared = LLMBudgetSettings(directory=str(tmp_path), max_in_flight=16)
    environment = read_environment(str(tmp_path))
    instance = preset("easy", 0)
    first, second = (LLMPlanner(LLMSettings(model="m", retries=1), environment=environment) for _ in range(2))
    llm_server.responder = None
    llm_server.push(Reply(status=429, headers={"retry-after": "1"}), "junk", "junk", "junk", "junk")
    try:
        problem = AgentProblem(instance, instance.agents[0].id, instance.horizon)
        limited = asyncio.create_task(first.plan(problem))
        while not llm_server.arrivals:
            await asyncio.sleep(0.01)
        while LLMBudget(shared).paused_for() == 0:
            await asyncio.sleep(0.01)
        other = await second.plan(AgentProblem(instance, instance.agents[1].id, instance.horizon))
        await limited
    finally:
        await first.aclose()
        await second.aclose()
    answered_429 = llm_server.arrivals[0]
    assert other.call.fallback == "wait"
    assert all(t >= answered_429 + 1.0 for t in llm_server.arrivals[1:]), "a request went out during the pause"


def _start_requests(directory: str, count: int, starts) -> None:
    async def run() -> None:
        limited = LLMBudget(LLMBudgetSettings(directory=directory, requests_per_minute=2))

        async def one() -> None:
            async with limited.request() as started:
                starts.append(started.time)

        await asyncio.gather(*(one() for _ in range(count)))

    budget_module.WINDOW_SECONDS = 0.5
    asyncio.run(run())


def test_requests_per_minute_holds_across_processes(tmp_path):
    context = multiprocessing.get_context("fork")
    with context.Manager() as manager:
        starts = manager.list()
        processes = [context.Process(target=_start_requests, args=(str(tmp_path), 3, starts)) for _ in range(2)]
        for process in processes:
            process.start()
        for process in processes:
            process.join(timeout=60)
        times = sorted(starts)
    assert len(times) == 6
    for k in range(len(times) - 2):  # any three starts span at least the (shortened) window
        assert times[k + 2] - times[k] >= 0.5


def _token_limited_planner(directory, server: OpenAIServer, tokens_per_minute: int) -> LLMPlanner:
    """A planner whose requests are counted for about 2000 tokens before their answer (their token limit)."""
    environment = read_environment(str(directory)).model_copy(
        update={"base_url": server.base_url, "max_in_flight": 0, "tokens_per_minute": tokens_per_minute}
    )
    settings = LLMSettings(model="m", retries=0, max_completion_tokens=2000, structured_output=False)
    return LLMPlanner(settings, environment=environment)


TWO_ROBOT_PROBLEM = AgentProblem(parse_instance(TWO_ROBOTS), "r0", TWO_ROBOTS["horizon"])


async def test_tokens_per_minute_count_a_request_for_its_token_limit_then_for_what_its_answer_reports(tmp_path):
    def reply(request) -> Reply:
        return Reply(content=answer_two_robots(request), prompt_tokens=40, completion_tokens=20, delay=0.5)

    with OpenAIServer(reply) as server:
        planner = _token_limited_planner(tmp_path, server, tokens_per_minute=5500)
        try:
            results = await asyncio.gather(*(planner.plan(TWO_ROBOT_PROBLEM) for _ in range(6)))
        finally:
            await planner.aclose()
    expected = [expected_tokens(request) for request in server.requests]
    assert [r.call.valid for r in results] == [True] * 6 and len(server.requests) == 6
    assert 2 * max(expected) + 6 * 60 <= 5500 < 3 * min(expected)  # two requests fit at once, three never do
    assert server.max_in_flight == 2
    # the six were sent in one minute: each counts for the 60 tokens its answer reported, not its expected ones
    assert sum(expected) > 5500
    assert LLMBudget(LLMBudgetSettings(directory=str(tmp_path), tokens_per_minute=5500)).wait_for(max(expected)) == 0


async def test_an_answer_that_reports_more_tokens_than_expected_holds_back_the_next_requests(tmp_path):
    def reply(request) -> Reply:
        return Reply(content=answer_two_robots(request), prompt_tokens=2500, completion_tokens=500)

    with OpenAIServer(reply) as server:
        planner = _token_limited_planner(tmp_path, server, tokens_per_minute=9000)
        try:
            await asyncio.gather(*(planner.plan(TWO_ROBOT_PROBLEM) for _ in range(3)))
        finally:
            await planner.aclose()
    expected = max(expected_tokens(request) for request in server.requests)
    assert len(server.requests) == 3 and 3 * expected <= 9000  # the three fit at once; their answers spend 9000
    budget = LLMBudget(LLMBudgetSettings(directory=str(tmp_path), tokens_per_minute=9000))
    assert budget.wait_for(expected) > 50  # the next request waits for the minute to pass


def test_a_request_waits_until_the_tokens_of_the_last_minute_leave_room():
    starts = [(100.0, 400), (110.0, 300), (120.0, 200)]
    budget_window = budget_module.WINDOW_SECONDS
    assert budget_module.rate_wait(130.0, starts, rpm=None, tpm=1000, tokens=100) == 0  # 1000: it fits
    assert budget_module.rate_wait(130.0, starts, rpm=None, tpm=1000, tokens=101) == 100.0 + budget_window - 130.0
    assert budget_module.rate_wait(130.0, starts, rpm=None, tpm=1000, tokens=600) == 110.0 + budget_window - 130.0
    assert budget_module.rate_wait(130.0, [], rpm=None, tpm=1000, tokens=5000) == 0  # alone, a large one starts
    assert budget_module.rate_wait(130.0, starts, rpm=None, tpm=1000, tokens=5000) == 120.0 + budget_window - 130.0
    assert budget_module.rate_wait(130.0, starts, rpm=3, tpm=None, tokens=0) == 100.0 + budget_window - 130.0


def test_in_flight_slots_are_shared_and_released_by_a_killed_process(tmp_path):
    shared = LLMBudgetSettings(directory=str(tmp_path), max_in_flight=1)
    context = multiprocessing.get_context("fork")
    holding = context.Event()
    holder = context.Process(target=_hold_a_slot, args=(shared, holding))
    holder.start()
    assert holding.wait(timeout=30)

    async def take() -> bool:
        try:
            async with asyncio.timeout(0.3):
                async with LLMBudget(shared).request():
                    return True
        except TimeoutError:
            return False

    assert asyncio.run(take()) is False, "the other process holds the only slot"
    holder.kill()
    holder.join(timeout=10)
    assert asyncio.run(take()) is True


def _hold_a_slot(shared: LLMBudgetSettings, holding) -> None:
    async def run() -> None:
        async with LLMBudget(shared).request():
            holding.set()
            await asyncio.sleep(3600)

    asyncio.run(run())


def test_retry_after_forms():
    assert retry_after_seconds({"retry-after-ms": "250"}) == 0.25
    assert retry_after_seconds({"retry-after": "3"}) == 3.0
    assert retry_after_seconds({}) is None
    assert 0 < retry_after_seconds({"retry-after": "Wed, 21 Oct 2099 07:28:00 GMT"})


def test_the_limits_come_from_the_llm_environment(tmp_path, monkeypatch):
    def limits(**variables):
        for name in ("MAX_IN_FLIGHT", "REQUESTS_PER_MINUTE", "TOKENS_PER_MINUTE"):
            monkeypatch.delenv(f"TENSORCOORD_LLM_{name}", raising=False)
        for name, value in variables.items():
            monkeypatch.setenv(f"TENSORCOORD_LLM_{name.upper()}", value)
        settings = request_budget(read_environment(str(tmp_path))).settings
        return settings.max_in_flight, settings.requests_per_minute, settings.tokens_per_minute

    assert limits() == (16, None, None)
    assert limits(max_in_flight="4", requests_per_minute="600", tokens_per_minute="30000") == (4, 600, 30000)
    assert limits(max_in_flight="0") == (None, None, None)
    assert request_budget(read_environment()) is None
    with pytest.raises(ValueError, match="TENSORCOORD_LLM_MAX_IN_FLIGHT"):
        limits(max_in_flight="-1")
