"""The refinement loop (paper Algorithm 1) and the baselines; their models are in :mod:`app.core.models`.

How a solve runs (``config.method``):

- ``tensor_coord``: Algorithm 1 with K = ``max_iterations``. The first iteration asks the planner for every
  agent at once; each later one asks only the agents given a new constraint by the one before (the yielding
  agent of each detection), the others keep their plans. The agents asked go in rounds
  (:func:`app.core.loop.constraints.replan_rounds`): one that holds a reservation on another agent being replanned
  waits for that agent's new plan, so its reservation shows it; within a round all are asked at once.
  Every iteration simulates and analyses the joint plan; the loop stops (:func:`loop_stop`, the reason is
  ``SolveResult.loop_stopped``) when the configured detector sees nothing, after ``max_iterations``, or, when
  a repair is configured, as soon as the loop cannot converge in the iterations it has left: its exact
  conflicts did not fall in two iterations, or at the pace of the last iteration (``c_k / c_{k-1}`` per
  iteration; after the first, :data:`FASTEST_PACE`) more than the iterations left would be needed to bring
  them down to one. The repair then takes over at once rather
  than after iterations (planner calls, tokens) that would not converge. Otherwise the iteration turns the
  detections into constraints for the next iteration
  (:func:`app.core.loop.constraints.next_constraints`: reservations around the agents that keep their plans,
  priorities that change once per pair, accumulated and capped). With ``detector="residual"`` the loop stops when the
  residual detector sees no conflict, as the paper's does, even if exact conflicts remain: ``converged``
  in the result still means zero *exact* conflicts, so it can be False for a loop that stopped early.
  Before each iteration, the loop also stops when what was spent plus what the last iteration spent would
  pass a cap of ``config.llm`` (:func:`spending_stop`: ``max_total_tokens``, ``max_cost_usd``); the best
  iteration is kept and the repair runs as configured.
- ``independent`` (B1): one iteration, no constraints. ``round_robin`` (B2): one iteration, the agents
  asked one after another, each given the earlier agents' positions (``AgentProblem.reserved``).
  ``joint`` (B3): one ``planner.plan_joint`` request for all agents.

The best joint plan seen is the one with the fewest exact conflicts, ties broken by more agents
succeeding, then the lower sum of costs, then the earlier iteration. Repair (``config.repair``,
:mod:`app.core.mapf.repair`) runs on it only when it still has exact conflicts; a conflict-free plan in
which some agent misses its task is left as the planner made it (``success`` says so). Baselines get the
same repair setting. The iteration records always hold the pre-repair numbers; ``repaired`` says whether
repair changed the final plans.

The CP rank search (``config.analysis``, resolved by ``SolveConfig.analysis_mode``) runs in every iteration
(``inline``), or is left out of the iterations (their analyses have the exact part and Tucker, which is all the
exact detector and the constraints read): ``after`` returns the result with ``analysis_status`` "pending", and
:func:`analyse_final` then adds the CP analysis of the final plans, once the plans are out (the CLI prints
them first, the service stores them and marks the job succeeded first); ``none`` never runs it ("skipped").
``SolveResult.timings`` gives the seconds of each stage.
"""

from __future__ import annotations

import asyncio
import functools
import inspect
import math
import time
from collections.abc import Awaitable, Callable
from concurrent.futures import Executor
from dataclasses import replace

import numpy as np

from app.core.domain import Instance, parse_instance
from app.core.loop.builtin_planner import BuiltinPlanner
from app.core.loop.constraints import detections, next_constraints, refresh_reservations, replan_rounds
from app.core.loop.planner import AgentProblem, Planner, PlanResult, check_reached
from app.core.mapf.repair import repair
from app.core.models import Analysis, Constraint, IterationRecord, SolveConfig, SolveResult, total_cost
from app.core.simulate import simulate, single_agent_instance
from app.core.tensor.analysis import analyze_with_warm_start
from app.core.tensor.rank_search import WarmStart

ProgressCallback = Callable[[IterationRecord], Awaitable[None] | None]


async def solve(
    instance: Instance,
    config: SolveConfig | None = None,
    *,
    planner: Planner | None = None,
    progress: ProgressCallback | None = None,
    resume_from: list[IterationRecord] | None = None,
    executor: Executor | None = None,
) -> SolveResult:
    """Run ``config.method`` on ``instance`` and return the result.

    ``planner`` defaults to the built-in one (with ``config.noise``) when ``config.planner`` is ``builtin``; an
    LLM planner is made outside the core and handed in (:func:`app.llm.planner.solve_with_planner`). ``progress``
    is called (and awaited when it returns an awaitable) after every iteration. ``resume_from`` continues
    after already recorded iterations, from their last ``next_constraints`` and their best plan.
    ``executor`` runs the CPU work (simulation, analysis, repair); default: a worker thread.
    Cancelling the task cancels outstanding planner calls. A planner that cannot plan at all raises
    :class:`~app.core.loop.planner.PlannerFailure` (from any call, or when no call of the first iteration got an
    answer): it propagates, with no fallback and no repair.
    """
    config = config or SolveConfig()
    if planner is None:
        if config.planner != "builtin":
            raise ValueError(
                f"planner: the '{config.planner}' planner is made by app.llm.planner.make_planner and handed to solve()"
            )
        planner = BuiltinPlanner(noise=config.noise)
    run = _Run(instance, config, planner, progress, executor)
    records = await run.iterations(list(resume_from or []))
    return await run.result(records)


def _evaluate(
    instance: Instance,
    plans: dict[str, list[str]],
    config: SolveConfig,
    warm_start: WarmStart | None = None,
    skip_cp: str | None = None,
) -> tuple[Analysis, WarmStart | None]:
    """The analysis of one joint plan with its instance, which simulates it once (CPU work, off the loop).

    ``warm_start`` is the previous evaluation's: the rank search starts there (plans change little between
    iterations). ``skip_cp``: why the CP rank search is left out (see :func:`app.core.tensor.analysis.analyze`).
    Returns the analysis (without its CP factors unless ``config.keep_cp_factors``) and the warm start for the
    next evaluation.
    """
    return analyze_with_warm_start(
        plans,
        instance,
        params=config.analysis_params(),
        warm_start=warm_start,
        cp_factors=config.keep_cp_factors,
        skip_cp=skip_cp,
    )


def _deferred_reason(config: SolveConfig, n_agents: int) -> str | None:
    """Why the iterations' CP rank search is left out (None: it runs in every iteration)."""
    mode = config.analysis_mode(n_agents)
    if mode == "after":
        return (
            f"the CP rank search runs on the final plans once they are out ({n_agents} agents, above "
            f"analysis_after_agents {config.analysis_after_agents}, or analysis 'after')"
        )
    if mode == "none":
        return "the CP rank search was not asked for (analysis 'none')"
    return None


def _rank(record: IterationRecord) -> tuple[int, int, int]:
    """Smaller is better: exact conflicts, then agents failing, then sum of costs."""
    cost = record.analysis.sum_of_costs
    if cost is None:
        raise ValueError(f"iteration {record.index} has an analysis without the instance (no sum of costs)")
    return (record.n_conflicts, -sum(record.success.values()), cost)


class _Run:
    def __init__(
        self,
        instance: Instance,
        config: SolveConfig,
        planner: Planner,
        progress: ProgressCallback | None,
        executor: Executor | None,
    ):
        self.instance = instance
        self.config = config
        self.planner = planner
        self.progress = progress
        self.executor = executor
        self.warm_start: WarmStart | None = None  # the last CP decomposition: where the next rank search starts
        self.skip_cp = _deferred_reason(config, len(instance.agents))
        self.started = time.perf_counter()

    async def _off_loop(self, fn, *args):
        return await asyncio.get_running_loop().run_in_executor(self.executor, functools.partial(fn, *args))

    async def iterations(self, records: list[IterationRecord]) -> list[IterationRecord]:
        method = self.config.method
        if method != "tensor_coord":
            if not records:
                records.append(await self._iteration(1, method, []))
            return records
        while loop_stop(self.config, records) is None and spending_stop(self.config, records) is None:
            records.append(await self._iteration(len(records) + 1, method, records))
        return records

    async def _iteration(self, index: int, method: str, records: list[IterationRecord]) -> IterationRecord:
        started = time.perf_counter()
        previous = records[-1] if records else None
        constraints = previous.next_constraints if previous else []
        plans = previous.plans if previous else {}
        replan = _to_replan(self.instance, previous)
        rounds = replan_rounds(self.instance, replan, constraints, previous.priorities) if previous else [replan]
        calls = []
        given = _Given(self.instance, constraints, previous)
        for k, agents in enumerate(rounds):
            problems = [
                AgentProblem(
                    self.instance,
                    aid,
                    self.instance.horizon,
                    constraints=given.of(aid),
                    iteration=index,
                    seed=self.config.seed,
                )
                for aid in agents
            ]
            results = await self._plan(problems, method)
            made = {p.agent_id: list(r.actions) for p, r in zip(problems, results)}
            plans.update(made)
            if k + 1 < len(rounds):  # the next rounds' reservations show these plans
                given.replanned(made)
            calls += [r.call for r in results]
        if index == 1:
            check_reached(calls)
        constraints = given.items
        plans = {aid: plans[aid] for aid in self.instance.agent_ids}
        planned = time.perf_counter()
        analysis, self.warm_start = await self._off_loop(
            _evaluate, self.instance, plans, self.config, self.warm_start, self.skip_cp
        )
        analysed = time.perf_counter()
        conflicts = analysis.conflicts
        detected = len(detections(conflicts, analysis, self.config.detector))
        step = None
        counts = [r.n_conflicts for r in records] + [len(conflicts)]
        if method == "tensor_coord" and _stop_reason(self.config, index, detected, counts) is None:
            step = await self._off_loop(
                functools.partial(
                    next_constraints,
                    detector=self.config.detector,
                    iteration=index,
                    cap=self.config.max_constraints_per_agent,
                    levels=previous.priorities if previous else {},
                    raised=previous.raised if previous else [],
                ),
                self.instance,
                plans,
                analysis,
                conflicts,
                constraints,
            )
        finished = time.perf_counter()
        record = IterationRecord(
            index=index,
            detected=detected,
            analysis=analysis,
            constraints=list(constraints),
            next_constraints=step.constraints if step else list(constraints),
            planner_calls=calls,
            timings={
                "plan": planned - started,
                "analyze": analysed - planned,
                "constraints": finished - analysed,
                "total": finished - started,
            },
            replanned=[c.agent_id for c in calls],
            prompt_tokens=sum(c.prompt_tokens or 0 for c in calls),
            completion_tokens=sum(c.completion_tokens or 0 for c in calls),
            cost_usd=total_cost(c.cost_usd for c in calls),
            priorities=step.levels if step else (previous.priorities if previous else {}),
            raised=step.raised if step else (previous.raised if previous else []),
        )
        await self._report(record)
        return record

    async def _plan(self, problems: list[AgentProblem], method: str) -> list[PlanResult]:
        if method == "round_robin":
            return await self._plan_in_turn(problems)
        if method == "joint":
            return await self.planner.plan_joint(problems)
        return await _gather_all([self.planner.plan(p) for p in problems])

    async def _plan_in_turn(self, problems: list[AgentProblem]) -> list[PlanResult]:
        """Round-robin: each agent sees the positions of the agents planned before it."""
        results: list[PlanResult] = []
        reserved: dict[str, tuple[tuple[int, int], ...]] = {}
        for problem in problems:
            result = await self.planner.plan(replace(problem, reserved=dict(reserved)))
            results.append(result)
            alone = single_agent_instance(self.instance, problem.agent_id)
            cells = simulate(alone, {problem.agent_id: result.actions}).positions[0]
            reserved[problem.agent_id] = tuple((int(x), int(y)) for x, y in cells)
        return results

    async def _report(self, record: IterationRecord) -> None:
        if self.progress is not None:
            outcome = self.progress(record)
            if inspect.isawaitable(outcome):
                await outcome

    async def result(self, records: list[IterationRecord]) -> SolveResult:
        best = min(records, key=lambda r: (_rank(r), r.index))
        final_plans, report, analysis = best.plans, None, best.analysis
        timings = {
            "plan": sum(r.timings.get("plan", 0.0) for r in records),
            "analyze": sum(r.timings.get("analyze", 0.0) + r.timings.get("constraints", 0.0) for r in records),
            "repair": 0.0,
            "final_analysis": 0.0,
        }
        if self.config.repair != "none" and not best.analysis.conflict_free:
            started = time.perf_counter()
            outcome = await self._off_loop(_repair, self.instance, best.plans, self.config)
            final_plans, report = outcome.plans, outcome.report
            timings["repair"] = time.perf_counter() - started
        repaired = report is not None and bool(report.changed_agents)
        if report is not None and repaired:
            started = time.perf_counter()
            # plans longer than the horizon (a soft one) make another tensor: no warm start from the loop's
            warm = self.warm_start if report.fits_horizon else None
            analysis, _ = await self._off_loop(_evaluate, self.instance, final_plans, self.config, warm, self.skip_cp)
            timings["final_analysis"] = time.perf_counter() - started
        timings["plans_out"] = time.perf_counter() - self.started
        mode = self.config.analysis_mode(len(self.instance.agents))
        return SolveResult(
            instance=self.instance.to_json(),
            config=self.config,
            final_plans=final_plans,
            converged=bool(best.analysis.conflict_free),
            repaired=repaired,
            best_iteration=best.index,
            final_analysis=analysis,
            repair=report,
            iterations=records,
            loop_stopped=_stopped(self.config, records) if self.config.method == "tensor_coord" else None,
            analysis_status={"inline": "done", "after": "pending", "none": "skipped"}[mode],
            analysis_message=self.skip_cp if mode == "none" else None,
            timings=timings,
        )


async def analyse_final(result: SolveResult, *, executor: Executor | None = None) -> SolveResult:
    """The result with the CP analysis of its final plans landed, when it was left for after them
    (``analysis_status`` "pending"); any other result is returned as it is.

    The rank search has its own budget, ``config.rank_time_limit`` (past it R* is an upper bound, said in
    ``cp_rank_message``); above ``config.cp_max_agents`` agents it is skipped (``analysis_status``
    "skipped", ``analysis_message`` says why). The time it took is ``timings["final_analysis"]``. An
    exception of the analysis is raised: the caller records the status "failed".
    """
    if result.analysis_status != "pending":
        return result
    config = result.config
    n = len(result.final_plans)
    if n > config.cp_max_agents:  # the final analysis has everything else already: it only says why
        reason = (
            f"the CP rank search was skipped: {n} agents are above cp_max_agents {config.cp_max_agents} "
            f"(R* >= N = {n} needs {n} x R* numbers per factor and far more time than the plans)"
        )
        analysis = result.final_analysis.model_copy(update={"cp_rank_message": reason})
        return result.model_copy(
            update={"final_analysis": analysis, "analysis_status": "skipped", "analysis_message": reason}
        )
    started = time.perf_counter()
    instance = parse_instance(result.instance)
    analysis, _ = await asyncio.get_running_loop().run_in_executor(
        executor, functools.partial(_evaluate, instance, result.final_plans, config)
    )
    timings = {**result.timings, "final_analysis": result.timings.get("final_analysis", 0.0)}
    timings["final_analysis"] += time.perf_counter() - started
    return result.model_copy(update={"final_analysis": analysis, "analysis_status": "done", "timings": timings})


class _Given:
    """The constraints in force while one iteration replans in rounds, by agent, with the reservations on the
    agents replanned in a round refreshed before the next round (an agent's cells depend on its plan only)."""

    def __init__(self, instance: Instance, constraints: list[Constraint], previous: IterationRecord | None):
        self.instance = instance
        self.items = list(constraints)
        self.by_agent: dict[str, list[int]] = {}
        self.on_agent: dict[str, list[int]] = {}  # the reservations held on each agent
        for k, c in enumerate(self.items):
            self.by_agent.setdefault(c.agent, []).append(k)
            if c.kind == "reserve" and c.other is not None:
                self.on_agent.setdefault(c.other, []).append(k)
        self.previous = previous
        self.cells: np.ndarray | None = None  # (N, T+1, 2), read from the previous analysis when first needed

    def of(self, aid: str) -> tuple[Constraint, ...]:
        return tuple(self.items[k] for k in self.by_agent.get(aid, ()))

    def replanned(self, plans: dict[str, list[str]]) -> None:
        if self.cells is None:
            positions = self.previous.analysis.positions if self.previous is not None else None
            if positions is None:
                raise ValueError("reservations are refreshed from the previous iteration's positions: it has none")
            self.cells = np.array(positions, dtype=np.int64)
        rows = {aid: k for k, aid in enumerate(self.instance.agent_ids)}
        agents = tuple(self.instance.agent(aid) for aid in plans)
        alone = simulate(self.instance.model_copy(update={"agents": agents}), plans).positions
        self.cells[[rows[aid] for aid in plans]] = alone
        stale = [k for aid in plans for k in self.on_agent.get(aid, ())]
        for k, c in zip(stale, refresh_reservations(self.instance, [self.items[k] for k in stale], self.cells)):
            self.items[k] = c


def loop_stop(config: SolveConfig, records: list[IterationRecord]) -> str | None:
    """Why the loop of ``tensor_coord`` stops after ``records`` (None: it goes on; rules in the module docstring)."""
    if not records:
        return None
    last = records[-1]
    return _stop_reason(config, last.index, last.detected, [r.n_conflicts for r in records])


def _stopped(config: SolveConfig, records: list[IterationRecord]) -> str | None:
    return loop_stop(config, records) or spending_stop(config, records)


def spending_stop(config: SolveConfig, records: list[IterationRecord]) -> str | None:
    """Why the loop stops before its next iteration for a cap of ``config.llm`` (``max_total_tokens``,
    ``max_cost_usd``): what was spent plus what the last iteration spent would pass it. None: it may go on."""
    if not records:
        return None
    last = records[-1]
    cap = config.llm.max_total_tokens
    if cap is not None:
        spent = sum(r.prompt_tokens + r.completion_tokens for r in records)
        step = last.prompt_tokens + last.completion_tokens
        if spent + step > cap:
            return f"max_total_tokens ({cap}) would be passed: {spent} tokens spent, the last iteration took {step}"
    cap_usd = config.llm.max_cost_usd
    spent_usd = total_cost(r.cost_usd for r in records)
    if cap_usd is not None and spent_usd is not None:
        step_usd = last.cost_usd or 0.0
        if spent_usd + step_usd > cap_usd:
            return (
                f"max_cost_usd ({cap_usd:g}) would be passed: ${spent_usd:.6f} spent, the last iteration "
                f"cost ${step_usd:.6f}"
            )
    return None


def _stop_reason(config: SolveConfig, index: int, detected: int, counts: list[int]) -> str | None:
    if detected == 0:
        return f"the {config.detector} detector sees no conflict"
    if index >= config.max_iterations:
        return f"max_iterations ({config.max_iterations}) reached"
    if config.repair != "none":
        return _slow_pace(counts, config.max_iterations - index)
    return None


# The pace assumed after the first iteration, before any is known: the second iteration (the first with
# constraints) never divided the first one's exact conflicts by more than 3.7 on the shipped MovingAI maps (50
# agents on each, 200 and 400 on random-32-32-20, 400 on warehouse-10-20-10-2-1; built-in planner).
FASTEST_PACE = 4.0


def _slow_pace(counts: list[int], left: int) -> str | None:
    """Why the loop hands over to the repair now, given the exact conflicts ``counts`` (one per iteration so
    far) and the iterations ``left``: they did not fall in the last two iterations, or at the pace of the last
    one (after the first: :data:`FASTEST_PACE`) they would not come down to one in time. None while they
    still could."""
    now = counts[-1]
    if now == 0:
        return None
    if len(counts) == 1:
        if _iterations_needed(now, FASTEST_PACE) > left:
            return (
                f"{now} exact conflicts: even dividing them by {FASTEST_PACE:g} per iteration (faster than any "
                f"loop measured) would take more than the {left} iterations left"
            )
        return None
    before = counts[-2]
    if now >= before:
        if len(counts) >= 3 and before >= counts[-3]:
            return f"exact conflicts did not fall in two iterations ({counts[-3]} -> {before} -> {now})"
        return None
    needed = _iterations_needed(now, before / now)
    if needed > left:
        return (
            f"at the pace of the last iteration ({before} -> {now} exact conflicts) the loop would need "
            f"{needed} more iterations, {left} left"
        )
    return None


def _iterations_needed(conflicts: int, pace: float) -> int:
    """Iterations m that dividing by ``pace`` each takes to bring ``conflicts`` down to at most one."""
    return max(1, math.ceil(math.log(conflicts) / math.log(pace) - 1e-9))


def _to_replan(instance: Instance, previous: IterationRecord | None) -> list[str]:
    """Every agent in the first iteration; then the agents given a constraint by the previous one."""
    if previous is None:
        return instance.agent_ids
    told = {c.agent for c in previous.next_constraints if c.iteration == previous.index}
    return [aid for aid in instance.agent_ids if aid in told]


def _repair(instance: Instance, plans: dict[str, list[str]], config: SolveConfig):
    return repair(
        instance,
        plans,
        strategy=config.repair,
        time_limit=config.repair_seconds(len(instance.agents)),
        seed=config.seed,
        refine_share=config.refine_share(len(instance.agents)),
    )


async def _gather_all(awaitables: list[Awaitable]) -> list:
    """``asyncio.gather`` that leaves no task running when one fails or the caller is cancelled."""
    tasks = [asyncio.ensure_future(a) for a in awaitables]
    try:
        return await asyncio.gather(*tasks)
    except BaseException:
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        raise
