"""The refinement loop and the baselines: convergence on the presets, records, resume, cancellation, the
LLM planner end to end against the loopback OpenAI-protocol server."""

from __future__ import annotations

import asyncio
import json

import pytest
from openai_server import OpenAIServer, Reply, last_user_message

from app.core.domain import parse_instance
from app.core.instances import PRESET_SPECS, load_shipped_movingai, preset
from app.core.loop.planner import AgentProblem, PlannerCall, PlanResult
from app.core.loop.refine import loop_stop, solve
from app.core.models import IterationRecord, LLMSettings, SolveConfig
from app.core.simulate import simulate
from app.core.tensor.analysis import analyze
from app.llm.planner import solve_with_planner

SEEDS = range(5)
CROSSING = parse_instance(
    {
        "grid": {"width": 5, "height": 3},
        "horizon": 6,
        "agents": [{"id": "a", "start": [0, 1], "goal": [4, 1]}, {"id": "b", "start": [2, 0], "goal": [2, 2]}],
    }
)
A_PLAN = ["move-E"] * 4 + ["wait"] * 2
B_MEETS = ["wait", "move-N", "move-N"] + ["wait"] * 3  # meets a at (2,1) at t=2
B_LATER = ["wait"] * 3 + ["move-N", "move-N", "wait"]  # passes after a
B_IDLE = ["wait"] * 6  # conflict-free, fails its task


class ScriptedPlanner:
    """Returns ``script[iteration][agent]`` (the last iteration's plans once the script runs out)."""

    name = "scripted"

    def __init__(self, script: list[dict[str, list[str]]], delay: float = 0.0):
        self.script = script
        self.delay = delay
        self.problems: list[AgentProblem] = []
        self.joint_calls = 0
        self.cancelled = 0

    async def plan(self, problem: AgentProblem) -> PlanResult:
        self.problems.append(problem)
        try:
            await asyncio.sleep(self.delay)
        except asyncio.CancelledError:
            self.cancelled += 1
            raise
        plans = self.script[min(problem.iteration, len(self.script)) - 1]
        return PlanResult(
            actions=plans[problem.agent_id],
            call=PlannerCall(agent_id=problem.agent_id, planner=self.name, iteration=problem.iteration),
        )

    async def plan_joint(self, problems: list[AgentProblem]) -> list[PlanResult]:
        self.joint_calls += 1
        return [await self.plan(p) for p in problems]


def comparable(result) -> dict:
    """The result without wall-clock numbers."""
    data = result.model_dump(mode="json")
    data["timings"] = {}
    for record in data["iterations"]:
        record["timings"] = {}
        for call in record["planner_calls"]:
            call["latency_ms"] = 0.0
    if data["repair"]:
        data["repair"]["seconds"] = 0.0
    return data


# ---------------------------------------------------------------- the built-in planner on every preset


@pytest.fixture(scope="module")
def preset_results():
    async def run_all():
        return {
            (name, seed): await solve(preset(name, seed), SolveConfig(seed=seed))
            for name in PRESET_SPECS
            for seed in SEEDS
        }

    return asyncio.run(run_all())


@pytest.mark.parametrize("name", list(PRESET_SPECS))
def test_every_preset_ends_conflict_free_and_successful(preset_results, name):
    for seed in SEEDS:
        result = preset_results[(name, seed)]
        assert result.conflict_free and result.success, (name, seed)
        assert len(result.iterations) <= 5
        best = result.iterations[result.best_iteration - 1]
        assert result.converged == (best.n_conflicts == 0)
        if result.converged:
            assert not result.repaired and result.repair is None
            assert result.final_plans == best.plans
        else:
            assert result.repaired and result.repair.method in ("cbs", "prioritized")


def test_most_presets_converge_by_themselves(preset_results):
    by_itself = [key for key, result in preset_results.items() if result.converged]
    # 21 of 25 before the built-in planner kept off the cells next to its AVOIDs in time; all 25 since
    assert len(by_itself) == len(preset_results), sorted(set(preset_results) - set(by_itself))
    assert all(preset_results[("easy", seed)].converged for seed in SEEDS)


def instance_ids(result) -> list[str]:
    return [a["id"] for a in result.instance["agents"]]


def test_iteration_records_chain(preset_results):
    result = preset_results[("very-hard", 0)]
    records = result.iterations
    assert [r.index for r in records] == list(range(1, len(records) + 1))
    assert records[0].constraints == []
    assert records[0].replanned == instance_ids(result)
    for before, after in zip(records, records[1:]):
        # what the agents were given: the constraints in force, reservations showing the plans made before
        assert [c.model_copy(update={"path": ()}) for c in after.constraints] == [
            c.model_copy(update={"path": ()}) for c in before.next_constraints
        ]
        told = {c.agent for c in before.next_constraints if c.iteration == before.index}
        assert set(after.replanned) == told and told
        assert all(after.plans[aid] == before.plans[aid] for aid in before.plans if aid not in told)
    instance = preset("very-hard", 0)
    for record in records:
        sim = simulate(instance, record.plans)
        assert record.n_conflicts == len(record.conflicts) == sim.total_conflicts
        assert (record.n_vertex, record.n_swap) == (sim.vertex_conflicts, sim.swap_conflicts)
        assert record.detected == record.n_conflicts  # exact detector
        assert record.n_residual == len(record.residual_conflicts)
        assert [c.agent_id for c in record.planner_calls] == record.replanned
        assert record.prompt_tokens == record.completion_tokens == 0  # the built-in planner
        assert record.analysis.cp_rank >= 1 and record.analysis.tucker.ranks
        assert set(record.timings) == {"plan", "analyze", "constraints", "total"}
        per_agent = {}
        for c in record.next_constraints:
            per_agent[c.agent] = per_agent.get(c.agent, 0) + 1
        assert max(per_agent.values(), default=0) <= 15


async def test_same_seed_same_result():
    first = await solve(preset("hard", 3), SolveConfig(seed=3))
    second = await solve(preset("hard", 3), SolveConfig(seed=3))
    assert comparable(first) == comparable(second)


async def test_resume_continues_where_the_records_stop():
    instance, config = preset("hard", 0), SolveConfig(seed=0)
    full = await solve(instance, config)
    assert len(full.iterations) >= 3
    head: list[IterationRecord] = []

    def stop_after_two(record: IterationRecord):  # as if the process died after committing iteration 2
        head.append(record)
        if record.index == 2:
            raise RuntimeError("stopped")

    with pytest.raises(RuntimeError):
        await solve(instance, config, progress=stop_after_two)
    resumed = await solve(instance, config, resume_from=head)
    assert [r.plans for r in resumed.iterations] == [r.plans for r in full.iterations]
    assert resumed.final_plans == full.final_plans and resumed.converged == full.converged
    again = await solve(instance, config, resume_from=full.iterations)  # nothing left to do
    assert len(again.iterations) == len(full.iterations)


async def test_each_rank_search_starts_from_the_previous_iteration_and_agrees_with_a_cold_one():
    """Shortest-path plans of 40 agents: R* = N in iteration 1, so iteration 2's search starts from its
    decomposition; every R* the loop reports is the one a cold search without a time limit finds."""
    instance = load_shipped_movingai("random-32-32-20", 40)
    result = await solve(instance, SolveConfig(max_iterations=3, repair="none"))
    records = result.iterations
    assert len(records) >= 2 and records[0].analysis.cp_rank == 40
    assert records[1].analysis.warm_started
    for record in records:
        assert record.analysis.cp is None  # not kept (keep_cp_factors), yet the next search started from them
        cold = analyze(record.plans, instance, rank_time_limit=600)
        assert not cold.warm_started and cold.cp_rank_exact and record.analysis.cp_rank_exact
        assert record.analysis.cp_rank == cold.cp_rank


async def test_a_spent_analysis_budget_gives_bounds_and_the_solve_goes_on():
    """A rank search stopped by its time limit reports an upper bound on R* (flagged); the loop and the repair
    carry on and the result is conflict-free."""
    instance = load_shipped_movingai("random-32-32-20", 40)
    result = await solve(instance, SolveConfig(max_iterations=2, rank_time_limit=1e-6))
    bounded = [r.analysis for r in result.iterations if not r.analysis.cp_rank_exact]
    assert bounded and all(a.budget_exhausted and "R* <=" in a.cp_rank_message for a in bounded)
    assert all(a.cp_rank >= 40 and a.relative_error <= 0.1 for a in bounded)
    assert result.conflict_free and result.success


async def test_progress_after_every_iteration_sync_or_async():
    seen: list[int] = []

    async def async_progress(record: IterationRecord):
        seen.append(-record.index)

    result = await solve(preset("hard", 2), SolveConfig(seed=2), progress=lambda r: seen.append(r.index))
    assert seen == [r.index for r in result.iterations]
    seen.clear()
    await solve(preset("hard", 2), SolveConfig(seed=2), progress=async_progress)
    assert seen == [-r.index for r in result.iterations]


# ---------------------------------------------------------------- best plan, detectors, repair


async def test_best_plan_fewest_conflicts_then_success():
    planner = ScriptedPlanner([{"a": A_PLAN, "b": B_MEETS}, {"a": A_PLAN, "b": B_IDLE}, {"a": A_PLAN, "b": B_LATER}])
    result = await solve(CROSSING, SolveConfig(repair="none"), planner=planner)
    assert [r.n_conflicts for r in result.iterations] == [1, 0]  # stops at zero exact conflicts
    assert result.converged and result.best_iteration == 2 and not result.success  # b idles
    planner = ScriptedPlanner([{"a": A_PLAN, "b": B_MEETS}])
    result = await solve(CROSSING, SolveConfig(repair="none", max_iterations=3), planner=planner)
    assert len(result.iterations) == 3 and result.best_iteration == 1
    assert not result.converged and not result.conflict_free and result.repair is None


async def test_repair_fixes_what_the_loop_leaves():
    planner = ScriptedPlanner([{"a": A_PLAN, "b": B_MEETS}])
    result = await solve(CROSSING, SolveConfig(max_iterations=2), planner=planner)
    assert not result.converged and result.repaired and result.conflict_free and result.success
    assert result.repair.changed_agents and result.final_conflicts == []
    assert all(r.n_conflicts == 1 for r in result.iterations)  # the records keep the pre-repair numbers


async def test_the_loop_hands_over_to_the_repair_once_it_stalls():
    planner = ScriptedPlanner([{"a": A_PLAN, "b": B_MEETS}])  # the conflict never goes away
    result = await solve(CROSSING, SolveConfig(max_iterations=5), planner=planner)
    assert [r.n_conflicts for r in result.iterations] == [1, 1, 1]  # did not fall twice: the repair takes over
    assert "did not fall in two iterations" in result.loop_stopped and result.repaired and result.conflict_free
    assert result.iterations[-1].next_constraints == result.iterations[-1].constraints  # none made for nothing
    alone = await solve(
        CROSSING, SolveConfig(max_iterations=5, repair="none"), planner=ScriptedPlanner([{"a": A_PLAN, "b": B_MEETS}])
    )
    assert len(alone.iterations) == 5 and alone.loop_stopped == "max_iterations (5) reached"


@pytest.mark.parametrize(
    "counts, left, hands_over",
    [
        ([1082, 762], 3, True),  # at that pace it needs about 19 more iterations
        ([84, 24], 3, False),  # 24 * (24/84)^3 < 1
        ([24, 9], 2, True),
        ([3, 3], 3, False),  # one iteration without progress is not yet a stall
        ([3, 3, 3], 2, True),
        ([5, 3, 3], 2, False),
        ([3, 1], 1, False),
        ([2, 0], 3, False),
        ([500], 4, True),  # 500 / 4^4 > 1: faster than any loop measured would still not do
        ([200], 4, False),
    ],
)
def test_the_pace_rule(counts, left, hands_over):
    config = SolveConfig(max_iterations=len(counts) + left)
    records = [type("R", (), {"index": k + 1, "detected": c, "n_conflicts": c}) for k, c in enumerate(counts)]
    assert (loop_stop(config, records) is not None) == (hands_over or counts[-1] == 0)
    assert loop_stop(config.model_copy(update={"repair": "none"}), records) is None or counts[-1] == 0


async def test_residual_detector_stops_on_its_own_signal_but_converged_is_exact():
    planner = ScriptedPlanner([{"a": A_PLAN, "b": B_MEETS}])
    result = await solve(CROSSING, SolveConfig(detector="residual", repair="none", max_iterations=3), planner=planner)
    last = result.iterations[-1]
    assert last.detected == last.n_residual
    assert last.detected == 0 or len(result.iterations) == 3
    assert not result.converged  # the exact conflict is still there


# ---------------------------------------------------------------- baselines


async def test_independent_is_one_unconstrained_iteration():
    planner = ScriptedPlanner([{"a": A_PLAN, "b": B_MEETS}])
    result = await solve(CROSSING, SolveConfig(method="independent", repair="none"), planner=planner)
    assert len(result.iterations) == 1 and result.iterations[0].next_constraints == []
    assert all(p.constraints == () and p.reserved == {} for p in planner.problems)


async def test_round_robin_shows_earlier_plans():
    planner = ScriptedPlanner([{"a": A_PLAN, "b": B_LATER}])
    await solve(CROSSING, SolveConfig(method="round_robin"), planner=planner)
    first, second = planner.problems
    assert first.reserved == {} and list(second.reserved) == ["a"]
    assert second.reserved["a"][:3] == ((0, 1), (1, 1), (2, 1))


async def test_joint_is_one_plan_joint_call():
    planner = ScriptedPlanner([{"a": A_PLAN, "b": B_LATER}])
    result = await solve(CROSSING, SolveConfig(method="joint"), planner=planner)
    assert planner.joint_calls == 1 and len(result.iterations) == 1 and result.converged


@pytest.mark.parametrize("method", ["independent", "round_robin", "joint"])
async def test_baselines_with_the_builtin_planner(method):
    result = await solve(preset("medium", 4), SolveConfig(method=method, seed=4))
    assert len(result.iterations) == 1 and result.conflict_free and result.success
    if method in ("round_robin", "joint"):  # prioritized planning
        assert result.converged


# ---------------------------------------------------------------- cancellation and errors


async def test_cancellation_leaves_no_task_running():
    planner = ScriptedPlanner([{"a": A_PLAN, "b": B_MEETS}], delay=30.0)
    before = asyncio.all_tasks()
    task = asyncio.create_task(solve(CROSSING, SolveConfig(), planner=planner))
    while len(planner.problems) < 2:
        await asyncio.sleep(0.01)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    assert planner.cancelled == 2
    assert asyncio.all_tasks() - before - {asyncio.current_task()} == set()


async def test_a_failing_planner_cancels_the_other_calls():
    class Broken(ScriptedPlanner):
        async def plan(self, problem):
            if problem.agent_id == "a":
                raise RuntimeError("planner bug")
            return await super().plan(problem)

    planner = Broken([{"a": A_PLAN, "b": B_MEETS}], delay=30.0)
    with pytest.raises(RuntimeError, match="planner bug"):
        await solve(CROSSING, SolveConfig(), planner=planner)
    assert planner.cancelled == 1


# ---------------------------------------------------------------- the LLM planner end to end


GOOD_A = json.dumps({"actions": A_PLAN})
GOOD_B = json.dumps({"actions": B_LATER})
FAILURES = {
    "malformed": "{this is not json",
    "wrong_length": json.dumps({"actions": B_LATER[:4]}),
    "empty": Reply(content=""),
    "http_500": Reply(status=500),
    "http_429": Reply(status=429),
    "timeout": Reply(content=GOOD_B, delay=1.0),
}


@pytest.fixture
def llm_env(monkeypatch):
    def point_at(server: OpenAIServer) -> None:
        monkeypatch.setenv("OPENAI_BASE_URL", server.base_url)
        monkeypatch.setenv("OPENAI_API_KEY", "sk-loop-test")
        monkeypatch.setenv("TENSORCOORD_LLM_MODEL", "loop-model")

    return point_at


@pytest.mark.parametrize("failure", list(FAILURES))
@pytest.mark.parametrize("fallback", ["wait", "builtin"])
async def test_llm_loop_never_crashes_and_records_each_fallback(llm_env, failure, fallback):
    def answer(request):
        text = last_user_message(request)
        if "You are Robot a" in text:
            return GOOD_A
        return FAILURES[failure] if "You are Robot b" in text or "not accepted" in text else GOOD_A

    with OpenAIServer(answer) as server:
        llm_env(server)
        config = SolveConfig(
            planner="openai",
            fallback=fallback,
            max_iterations=2,
            repair="none",
            llm=LLMSettings(timeout=0.3, retries=1),
        )
        result = await solve_with_planner(CROSSING, config)
    for record in result.iterations:
        calls = {c.agent_id: c for c in record.planner_calls}
        assert calls["a"].valid and calls["a"].fallback is None
        assert calls["b"].fallback == fallback and calls["b"].error and not calls["b"].valid
        assert record.plans["b"] == (B_IDLE if fallback == "wait" else record.plans["b"])
    if fallback == "wait":
        assert result.converged and not result.success  # a wait-only b cannot collide, nor deliver
    else:
        assert simulate(CROSSING, result.final_plans).agent_success["b"]


async def test_llm_loop_replans_with_the_constraints_in_the_prompt(llm_env):
    def answer(request):
        text = last_user_message(request)
        if "You are Robot a" in text:
            return GOOD_A
        return (
            GOOD_B
            if "Robot a keeps its route and will be at" in text and "(2,1) at t=2" in text
            else json.dumps({"actions": B_MEETS})
        )

    with OpenAIServer(answer) as server:
        llm_env(server)
        result = await solve_with_planner(CROSSING, SolveConfig(planner="openai"))
    assert [r.n_conflicts for r in result.iterations] == [1, 0]
    assert result.converged and result.success and not result.repaired
    [call] = result.iterations[1].planner_calls  # only b, the agent that yields, is asked again
    assert call.agent_id == "b" and call.prompt.count("RESERVED: Robot a") == 1
    assert (
        result.iterations[1].replanned == ["b"] and result.iterations[1].plans["a"] == result.iterations[0].plans["a"]
    )
    assert [(r.prompt_tokens, r.completion_tokens) for r in result.iterations] == [(20, 10), (10, 5)]
