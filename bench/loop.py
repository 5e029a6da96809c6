"""Benchmark of the refinement loop against an OpenAI-protocol server that answers after a fixed delay.

Two ratios, each against a baseline measured in the same run:

1. One 5-agent, 5-iteration solve with the agents of an iteration asked at once (concurrency 8) against
   the same solve asking them one after another (concurrency 1). Goal: at least 4x faster.
2. Many solves at once on one event loop against one solve alone. Goal: at most 1.5x the wall time.

The server (``tests/openai_server.py``, run as a separate process) answers every agent with its shortest
plan alone, so the plans keep their conflicts and every solve runs all its iterations. Repair is off: this
measures the loop. The analysis of every iteration (simulation, CP rank search, Tucker) runs in a process
pool (``--executor process``, the default, as the service does) or in worker threads. Besides the wall
times it prints the planning phase alone (the time spent waiting for the planner, ``timings["plan"]``):
its ratio in the many-solve run is what the planner and HTTP client cost on the one event loop, a bound
on the many-vs-one ratio that no speed-up of the analysis can move. It also prints the CPU seconds the many
solves cost in each process (the event loop's process with its threads, the analysis workers, the test
server; from ``/proc``, so on Linux) and the wall-time floor they set on this machine: all that CPU shared by
its cores, and the analysis alone shared by the workers. Writes ``docs/results/bench_loop.json``.

    python bench/loop.py [--delay 0.2] [--solves 50] [--executor process|thread]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from app.core.instances import preset
from app.core.loop.builtin_planner import BuiltinPlanner
from app.core.loop.planner import AgentProblem
from app.core.loop.refine import solve
from app.core.models import LLMSettings, SolveConfig


def answer_book(instance) -> dict[str, str]:
    """Each agent's shortest plan alone, keyed by the line of its prompt that names it."""
    planner = BuiltinPlanner()
    book = {}
    for agent in instance.agents:
        plan = planner.plan_now(AgentProblem(instance, agent.id, instance.horizon)).actions
        book[f"You are Robot {agent.id}."] = json.dumps({"actions": plan})
    return book


def start_server(book: dict[str, str], delay: float) -> tuple[subprocess.Popen, str]:
    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
        json.dump(book, f)
    process = subprocess.Popen(
        [sys.executable, "-m", "tests.openai_server", "--book", f.name, "--delay", str(delay)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
    )
    return process, process.stdout.readline().strip()


def config(concurrency: int, iterations: int) -> SolveConfig:
    return SolveConfig(
        planner="openai",
        max_iterations=iterations,
        repair="none",
        llm=LLMSettings(concurrency=concurrency, retries=0, timeout=120),
    )


async def timed(coro) -> tuple[float, object]:
    started = time.perf_counter()
    result = await coro
    return time.perf_counter() - started, result


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of a process and its threads so far (Linux ``/proc``), else None."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def cpu_used(pids: dict[str, list[int]], before: dict[str, list[float | None]]) -> dict[str, float | None]:
    used = {}
    for role, role_pids in pids.items():
        now = [cpu_seconds(pid) for pid in role_pids]
        if None in now or None in before[role]:
            used[role] = None
        else:
            used[role] = round(sum(now) - sum(before[role]), 2)
    return used


def phase_seconds(result, phase: str) -> float:
    return sum(it.timings[phase] for it in result.iterations)


async def measure(instance, delay: float, solves: int, iterations: int, executor, server_pid: int) -> dict:
    await solve(instance, config(8, 1), executor=executor)  # warm-up: imports, first connections
    concurrent_s, one = await timed(solve(instance, config(8, iterations), executor=executor))
    sequential_s, sequential = await timed(solve(instance, config(1, iterations), executor=executor))
    pids = {
        "event_loop_process": [os.getpid()],
        "server": [server_pid],
        "analysis_workers": list(executor._processes) if executor else [],
    }
    before = {role: [cpu_seconds(pid) for pid in role_pids] for role, role_pids in pids.items()}
    many_s, results = await timed(
        asyncio.gather(*[solve(instance, config(8, iterations), executor=executor) for _ in range(solves)])
    )
    cpu = cpu_used(pids, before)
    fallbacks = sum(c.fallback is not None for r in results for it in r.iterations for c in it.planner_calls)
    many_plan_s = sum(phase_seconds(r, "plan") for r in results) / len(results)
    return {
        "instance": instance.name,
        "agents": len(instance.agents),
        "iterations": len(one.iterations),
        "delay_s": delay,
        "concurrent_solve_s": round(concurrent_s, 3),
        "sequential_solve_s": round(sequential_s, 3),
        "speedup_concurrent_vs_sequential": round(sequential_s / concurrent_s, 2),
        "goal_speedup_at_least": 4.0,
        "solves_at_once": solves,
        "many_solves_s": round(many_s, 3),
        "many_vs_one_wall_ratio": round(many_s / concurrent_s, 2),
        "goal_many_vs_one_at_most": 1.5,
        "executor": "process" if executor else "thread",
        "analysis_s_in_one_solve": round(phase_seconds(one, "analyze"), 3),
        "plan_phase_s_concurrent": round(phase_seconds(one, "plan"), 3),
        "plan_phase_s_sequential": round(phase_seconds(sequential, "plan"), 3),
        "plan_phase_speedup": round(phase_seconds(sequential, "plan") / phase_seconds(one, "plan"), 2),
        "plan_phase_s_mean_in_many": round(many_plan_s, 3),
        "plan_phase_many_vs_one_ratio": round(many_plan_s / phase_seconds(one, "plan"), 2),
        "fallbacks_in_many": fallbacks,
        **{f"cpu_s_in_many_{role}": seconds for role, seconds in cpu.items()},
        **floors(cpu, executor, concurrent_s),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "cpus": os.cpu_count(),
    }


def floors(cpu: dict[str, float | None], executor, one_solve_s: float) -> dict:
    """The wall time the many solves cannot beat on this machine, from the CPU they used, and its ratio."""
    if None in cpu.values():
        return {}
    cores = os.cpu_count() or 1
    floor = sum(cpu.values()) / cores
    if executor:
        floor = max(floor, cpu["analysis_workers"] / min(cores, len(executor._processes)))
    floor = max(floor, cpu["event_loop_process"])
    return {"cpu_floor_many_s": round(floor, 3), "cpu_floor_many_vs_one_ratio": round(floor / one_solve_s, 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description="refinement-loop concurrency benchmark")
    parser.add_argument("--delay", type=float, default=0.2, help="seconds the server waits before each answer")
    parser.add_argument("--solves", type=int, default=50)
    parser.add_argument("--iterations", type=int, default=5)
    parser.add_argument("--preset", default="very-hard", help="a 5-agent preset by default")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--executor",
        choices=["thread", "process"],
        default="process",
        help="where the analysis runs: a process pool with one worker per cpu (default) or threads",
    )
    args = parser.parse_args()

    instance = preset(args.preset, args.seed)
    process, base_url = start_server(answer_book(instance), args.delay)
    os.environ.update({"OPENAI_BASE_URL": base_url, "OPENAI_API_KEY": "bench", "TENSORCOORD_LLM_MODEL": "bench"})
    executor = ProcessPoolExecutor(os.cpu_count()) if args.executor == "process" else None
    if executor:
        list(executor.map(abs, range(4 * os.cpu_count())))  # start the workers before anything is timed
    load_before = os.getloadavg()[0]
    try:
        numbers = asyncio.run(measure(instance, args.delay, args.solves, args.iterations, executor, process.pid))
        numbers["load_average_1min_before"] = round(load_before, 2)
    finally:
        process.terminate()
        process.wait(timeout=10)
        if executor:
            executor.shutdown()
    for key, value in numbers.items():
        print(f"{key:36s} {value}")
    print(
        f"goal: concurrent solve >= {numbers['goal_speedup_at_least']}x faster than sequential: "
        f"{numbers['speedup_concurrent_vs_sequential']}x"
    )
    print(
        f"goal: {numbers['solves_at_once']} solves at once <= {numbers['goal_many_vs_one_at_most']}x one solve: "
        f"{numbers['many_vs_one_wall_ratio']}x; the planning phase alone (no analysis in it) takes "
        f"{numbers['plan_phase_many_vs_one_ratio']}x its time in one solve"
    )
    if "cpu_floor_many_s" in numbers:
        print(
            f"bound: the many solves used {sum(numbers[k] for k in numbers if k.startswith('cpu_s_in_many_')):.2f} "
            f"CPU seconds on {numbers['cpus']} cores, so they cannot take less than {numbers['cpu_floor_many_s']} s "
            f"here: {numbers['cpu_floor_many_vs_one_ratio']}x one solve"
        )
    out = ROOT / "docs" / "results" / "bench_loop.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(numbers, indent=2) + "\n")
    print(f"wrote {out.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
