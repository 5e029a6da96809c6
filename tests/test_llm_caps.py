"""Spending caps: the loop stops before an iteration that would pass config.llm.max_total_tokens or
max_cost_usd, keeps its best iteration, says which cap, and the repair still runs."""

from __future__ import annotations

import pytest
from test_refine import A_PLAN, B_MEETS, CROSSING, ScriptedPlanner

from app.core.loop.planner import AgentProblem, PlanResult
from app.core.loop.refine import solve
from app.core.models import LLMSettings, SolveConfig


class PayingPlanner(ScriptedPlanner):
    """Always the colliding plans; each call costs 100 prompt + 50 completion tokens and $0.01."""

    async def plan(self, problem: AgentProblem) -> PlanResult:
        result = await super().plan(problem)
        result.call.prompt_tokens, result.call.completion_tokens, result.call.cost_usd = 100, 50, 0.01
        return result


def run(repair: str = "none", **caps):
    config = SolveConfig(max_iterations=5, repair=repair, llm=LLMSettings(**caps))
    return solve(CROSSING, config, planner=PayingPlanner([{"a": A_PLAN, "b": B_MEETS}]))


async def test_without_caps_the_loop_runs_its_iterations():
    result = await run()
    assert len(result.iterations) == 5 and result.loop_stopped.startswith("max_iterations")


@pytest.mark.parametrize("cap", [400, 600, 700, 800])
async def test_the_token_cap_stops_before_an_iteration_that_would_pass_it(cap):
    result = await run(max_total_tokens=cap)
    spent = [r.prompt_tokens + r.completion_tokens for r in result.iterations]
    assert len(result.iterations) < 5
    for k in range(1, len(spent)):  # each iteration run was allowed: spent so far plus the last one's fit
        assert sum(spent[:k]) + spent[k - 1] <= cap
    assert sum(spent) + spent[-1] > cap  # and the next one was not
    assert result.loop_stopped.startswith(f"max_total_tokens ({cap}) would be passed: {sum(spent)} tokens spent")
    assert result.best_iteration in [r.index for r in result.iterations]


async def test_the_cost_cap_stops_the_loop_and_the_repair_still_runs():
    result = await run(repair="cbs", max_cost_usd=0.03)
    assert len(result.iterations) == 1 and result.iterations[0].cost_usd == pytest.approx(0.02)
    assert result.loop_stopped.startswith("max_cost_usd (0.03) would be passed: $0.020000 spent")
    assert not result.converged and result.repaired and result.conflict_free


async def test_the_server_default_cap_is_written_into_the_job(make_client):
    async with make_client(llm_max_total_tokens=1234, llm_max_cost_usd=0.5) as client:
        body = {"preset": "easy", "config": {"max_iterations": 1, "llm": {"max_cost_usd": 2.0}}}
        job_id = (await client.post("/solve", json=body)).json()["job_id"]
        llm = (await client.get(f"/jobs/{job_id}")).json()["config"]["llm"]
        assert (llm["max_total_tokens"], llm["max_cost_usd"]) == (1234, 2.0)  # the solve's own beats the server's
        await client.post(f"/jobs/{job_id}/cancel")
