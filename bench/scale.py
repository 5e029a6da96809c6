"""Hundreds of agents: the repair (and the whole solve) against pymapf's LaCAM on the same instances.

Goals (issue 9), all measured in this one run:

- random-32-32-20, 200 agents: the whole solve (loop + analysis + repair, defaults) in at most 10 s and
  conflict-free; the repair alone at least as fast as pymapf's LaCAM, with a sum of costs at most 1.3x the
  lower bound (the sum of the agents' shortest path lengths);
- random-32-32-20, 400 agents: the repair at least 8x faster than pymapf's LaCAM, sum of costs at most 1.5x;
- warehouse-10-20-10-2-1, 400 agents: solved within 30 s;
- peak memory of a 400-agent solve at most 1 GB (measured in a child process: its peak resident set).

"Repair alone" is :func:`app.core.mapf.repair.repair` (default ``auto``) given each agent's independent shortest
plan, the loop's first plans without constraints; their planning time is printed beside it. Its speed is the
time to its first conflict-free joint plan doing every task within the horizon (pymapf's LaCAM, pure Python and
non-anytime, returns its first solution too); its quality is the sum of costs of the plan it returns after its
refinement, whose time is printed as well. pymapf's LaCAM gets the same instance and 60 s; the repair gets
10 s (the issue's comparison with lacam3 after 10 s; the product's default ``repair_time_limit`` is 7 s, which
the whole solves use). ``--skip-solve`` keeps the whole-solve rows of the previous JSON. Writes
``docs/results/bench_scale.json`` and ``docs/results/bench_scale.md``.

pymapf is a bench-only dependency:  pip install 'tensor-coord[bench]'   (or: pip install pymapf)

    python bench/scale.py [--time-limit 10] [--baseline-time-limit 60] [--longer 30,60,120]
                          [--skip-solve | --only-solve]

``--longer`` also gives the 400-agent repair on random-32-32-20 those time limits, to show how far its sum of
costs goes with time (the goal's 1.5x against the 10 s row).

``--only-solve`` runs only the whole solves and keeps the repair and baseline rows of the previous JSON (the
tables say so).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from app.core.instances import load_shipped_movingai
from app.core.loop.refine import solve
from app.core.mapf.lacam import LacamProblem
from app.core.mapf.repair import repair, warm_up
from app.core.models import SolveConfig
from app.core.simulate import simulate
from app.experiments import PYMAPF_INSTALL, independent_plans, pymapf_lacam


def repair_alone(map_name: str, agents: int, time_limit: float) -> dict:
    """The repair of the agents' independent plans: when its first conflict-free joint plan doing every task
    within the horizon was found, and when (and how good) the returned one is, after the refinement."""
    instance = load_shipped_movingai(map_name, agents)
    lower = LacamProblem(instance).lower_bound()
    started = time.perf_counter()
    plans = independent_plans(instance)
    planned = time.perf_counter()
    outcome = repair(instance, plans, time_limit=time_limit)
    repaired = time.perf_counter()
    sim = simulate(instance, outcome.plans)
    first = outcome.first_solution_seconds
    return {
        "map": map_name,
        "agents": agents,
        "horizon": instance.horizon,
        "lower_bound": lower,
        "time_limit": time_limit,
        "independent_plans_seconds": round(planned - started, 3),
        "first_solution_seconds": round(first, 3) if first is not None else None,
        "repair_seconds": round(repaired - planned, 3),
        "method": outcome.report.method,
        "changed_agents": len(outcome.report.changed_agents),
        "conflict_free": sim.conflict_free,
        "success": sim.success,
        "sum_of_costs": sim.sum_of_costs,
        "soc_over_lb": round(sim.sum_of_costs / lower, 4),
        "message": outcome.report.message,
    }


def baseline(map_name: str, agents: int, time_limit: float) -> dict:
    instance = load_shipped_movingai(map_name, agents)
    lower = LacamProblem(instance).lower_bound()
    run = pymapf_lacam(instance, time_limit)
    cost = run["sum_of_costs"]
    return {
        **run,
        "seconds": round(run["seconds"], 3),
        "soc_over_lb": round(cost / lower, 4) if cost is not None else None,
    }


def ratio(theirs: float, ours: float | None) -> str:
    return f"x{theirs / ours:.2f}" if ours else "n/a"


def shown(value, suffix: str = "") -> str:
    return "n/a" if value is None else f"{value}{suffix}"


def baseline_text(b: dict) -> str:
    return (
        f"pymapf {b['seconds']} s, found {b.get('found')}, {shown(b.get('steps'))} steps (fits the horizon "
        f"{b.get('fits_horizon')}), SOC/LB {shown(b.get('soc_over_lb'), 'x')}"
    )


def whole_solve(map_name: str, agents: int) -> dict:
    """A default solve (built-in planner, loop, analysis, repair auto) in this process."""
    instance = load_shipped_movingai(map_name, agents)
    started = time.perf_counter()
    result = asyncio.run(solve(instance, SolveConfig()))
    seconds = time.perf_counter() - started
    sim = simulate(instance, result.final_plans)
    timings = [r.timings for r in result.iterations]
    return {
        "map": map_name,
        "agents": agents,
        "seconds": round(seconds, 3),
        "conflict_free": sim.conflict_free,
        "success": sim.success,
        "iterations": len(result.iterations),
        "converged": result.converged,
        "loop_conflicts": [r.n_conflicts for r in result.iterations],
        "loop_stopped": result.loop_stopped,
        "cp_rank_exact": [r.analysis.cp_rank_exact for r in result.iterations],
        "repair": result.repair.method if result.repair else None,
        "repair_seconds": round(result.repair.seconds, 3) if result.repair else 0.0,
        "plan_seconds": round(sum(t.get("plan", 0.0) for t in timings), 3),
        "analyze_seconds": round(sum(t.get("analyze", 0.0) for t in timings), 3),
        "constraints_seconds": round(sum(t.get("constraints", 0.0) for t in timings), 3),
        "soc_over_lb": round(sim.sum_of_costs / LacamProblem(instance).lower_bound(), 4),
    }


def solve_in_child(map_name: str, agents: int, timeout: float) -> dict:
    """The whole solve in a child process: its wall time and peak resident memory (ru_maxrss)."""
    code = (
        "import json, resource, sys; sys.path.insert(0, sys.argv[1]); from bench.scale import whole_solve; "
        "out = whole_solve(sys.argv[2], int(sys.argv[3])); "
        "out['peak_rss_mb'] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1); "
        "print(json.dumps(out))"
    )
    try:
        done = subprocess.run(
            [sys.executable, "-c", code, str(ROOT), map_name, str(agents)],
            capture_output=True,
            text=True,
            timeout=timeout,
            cwd=ROOT,
        )
    except subprocess.TimeoutExpired:  # killed and waited for: its peak counts in RUSAGE_CHILDREN
        children_peak = round(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024, 1)
        return {
            "map": map_name,
            "agents": agents,
            "finished": False,
            "seconds": timeout,
            "peak_rss_mb": children_peak,
            "note": f"no answer within {timeout:g} s (peak: the largest child so far)",
        }
    if done.returncode != 0:
        return {"map": map_name, "agents": agents, "finished": False, "note": done.stderr.strip()[-300:]}
    return {"finished": True, **json.loads(done.stdout.strip().splitlines()[-1])}


def goal(name: str, met: bool, measured: str) -> dict:
    print(f"[{'met' if met else 'MISSED'}] {name}: {measured}")
    return {"goal": name, "met": met, "measured": measured}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--time-limit",
        type=float,
        default=10.0,
        help="seconds the repair alone may take (the whole solves use the product's defaults)",
    )
    parser.add_argument("--baseline-time-limit", type=float, default=60.0, help="seconds pymapf's LaCAM may take")
    parser.add_argument("--solve-timeout", type=float, default=300.0, help="seconds for a whole solve in a child")
    parser.add_argument("--skip-solve", action="store_true", help="only the repair against the baseline")
    parser.add_argument(
        "--only-solve",
        action="store_true",
        help="only the whole solves; the repair and baseline rows are the previous JSON's",
    )
    parser.add_argument(
        "--longer",
        default="30,60,120",
        help="seconds (comma-separated) the 400-agent repair on random-32-32-20 is also given, to "
        "show how its sum of costs goes on with time ('' for none)",
    )
    parser.add_argument("--out", default=str(ROOT / "docs" / "results" / "bench_scale.json"))
    args = parser.parse_args()
    try:
        import pymapf  # noqa: F401
    except ImportError:
        print(f"pymapf is needed for the baseline: {PYMAPF_INSTALL}", file=sys.stderr)
        return 2
    warm_up()  # the compiled searches loaded, as in a running service (a fresh CLI process pays ~0.3 s more)
    limit = args.time_limit
    cases = [("random-32-32-20", 200), ("random-32-32-20", 400), ("warehouse-10-20-10-2-1", 400)]
    ours, theirs = {}, {}
    previous = json.loads(Path(args.out).read_text()) if args.only_solve and Path(args.out).exists() else {}
    for o, b in zip(previous.get("repair", []), previous.get("pymapf_lacam", [])):
        ours[(o["map"], o["agents"])], theirs[(b["map"], b["agents"])] = o, b
    for map_name, k in [] if args.only_solve else cases:
        ours[(map_name, k)] = repair_alone(map_name, k, limit)
        theirs[(map_name, k)] = baseline(map_name, k, args.baseline_time_limit)
        o, b = ours[(map_name, k)], theirs[(map_name, k)]
        print(
            f"{map_name} k={k}: repair first solution {shown(o['first_solution_seconds'], ' s')}, returned after "
            f"{o['repair_seconds']} s ({o['method']}, +{o['independent_plans_seconds']} s independent plans) SOC/LB "
            f"{o['soc_over_lb']} success {o['success']} | {baseline_text(b)}"
        )
    longer = (
        []
        if args.only_solve
        else [
            repair_alone("random-32-32-20", 400, float(seconds))
            for seconds in args.longer.split(",")
            if seconds.strip()
        ]
    )
    for o in longer:
        print(f"random-32-32-20 k=400 given {o['repair_seconds']} s: SOC/LB {o['soc_over_lb']} ({o['message']})")
    solves = {}
    if args.skip_solve and Path(args.out).exists():  # keep the whole-solve rows of the last run that made them
        for row in json.loads(Path(args.out).read_text()).get("whole_solve", []):
            solves[(row["map"], row["agents"])] = row
    if not args.skip_solve:
        for map_name, k in [("random-32-32-20", 200), ("random-32-32-20", 400), ("warehouse-10-20-10-2-1", 400)]:
            solves[(map_name, k)] = solve_in_child(map_name, k, args.solve_timeout)
            print(f"whole solve {map_name} k={k}: {solves[(map_name, k)]}")

    goals = []
    for k, factor, quality in ((200, 1.0, 1.3), (400, 8.0, 1.5)):
        r, b = ours[("random-32-32-20", k)], theirs[("random-32-32-20", k)]
        first = r.get("first_solution_seconds")  # absent in rows of runs before it was measured
        speed = b["seconds"] / first if first else 0.0
        found = b.get("found", b["solved"])
        goals.append(
            goal(
                f"random-32-32-20 {k}: repair's first solution >= {factor:g}x as fast as pymapf LaCAM",
                found and speed >= factor or not found and first is not None,
                f"{ratio(b['seconds'], first)} (first solution {shown(first, ' s')} vs "
                f"{baseline_text(b)}); returned after {r['repair_seconds']} s: "
                f"{ratio(b['seconds'], r['repair_seconds'])}",
            )
        )
        goals.append(
            goal(
                f"random-32-32-20 {k}: repair SOC <= {quality:g} x LB",
                r["success"] and r["soc_over_lb"] <= quality,
                f"{r['soc_over_lb']}x after {r['repair_seconds']} s, success {r['success']} "
                f"(pymapf {shown(b['soc_over_lb'], 'x')})",
            )
        )
    w400, bw = ours[("warehouse-10-20-10-2-1", 400)], theirs[("warehouse-10-20-10-2-1", 400)]
    wall = w400["repair_seconds"] + w400["independent_plans_seconds"]
    goals.append(
        goal(
            "warehouse-10-20-10-2-1 400: solved within 30 s",
            w400["success"] and wall <= 30,
            f"repair alone {wall:.2f} s incl. independent plans (first solution "
            f"{shown(w400.get('first_solution_seconds'), ' s')}), success {w400['success']}, "
            f"SOC/LB {w400['soc_over_lb']} ({baseline_text(bw)})",
        )
    )
    if solves:
        s200 = solves[("random-32-32-20", 200)]
        goals.append(
            goal(
                "random-32-32-20 200: whole solve <= 10 s, conflict-free",
                s200.get("finished", False) and s200["seconds"] <= 10 and s200["conflict_free"],
                f"{s200.get('seconds')} s, conflict-free {s200.get('conflict_free')}, analysis "
                f"{s200.get('analyze_seconds')} s, repair {s200.get('repair_seconds')} s",
            )
        )
        peak = max((s.get("peak_rss_mb") or 0) for (m, k), s in solves.items() if k == 400)
        finished = all(s.get("finished") for (m, k), s in solves.items() if k == 400)
        goals.append(
            goal(
                "400-agent solve peak memory <= 1 GB",
                finished and peak <= 1024,
                f"{peak} MB peak resident (finished: {finished})",
            )
        )
        for map_name in ("warehouse-10-20-10-2-1", "random-32-32-20"):
            sw = solves[(map_name, 400)]
            goals.append(
                goal(
                    f"{map_name} 400: whole solve within 30 s",
                    sw.get("finished", False) and sw["seconds"] <= 30 and sw["success"],
                    f"{sw.get('seconds')} s, success {sw.get('success')}",
                )
            )

    result = {
        "time_limit": limit,
        "baseline_time_limit": args.baseline_time_limit,
        "repair": list(ours.values()),
        "repair_given_longer": longer if not args.only_solve else previous.get("repair_given_longer", []),
        "pymapf_lacam": [{"map": m, "agents": k, **v} for (m, k), v in theirs.items()],
        "whole_solve": list(solves.values()),
        "repair_rows_from_previous_run": args.only_solve,
        "whole_solve_from_previous_run": bool(args.skip_solve and solves),
        "goals": goals,
        "peak_rss_mb_this_process": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    out.with_suffix(".md").write_text(markdown(result))
    print(f"wrote {out} and {out.with_suffix('.md')}")
    return 0


def markdown(result: dict) -> str:
    lines = [
        "# Hundreds of agents: repair against pymapf's LaCAM",
        "",
        "Written by `python bench/scale.py`; every number below was measured in that one run. Repair alone "
        "starts from the agents' independent shortest plans (their planning time is listed apart), with "
        f"{result['time_limit']:g} s; pymapf's LaCAM gets the same instances and "
        f"{result['baseline_time_limit']:g} s. The repair's first solution is the first conflict-free joint plan "
        "doing every task within the horizon; the refinement (LNS) then goes on until it stagnates or the "
        "time limit, and the returned plan's time and SOC are listed too. pymapf's LaCAM returns its first "
        "solution; *found* counts it whatever its length, *fits* says whether it is within the horizon "
        "(our repair must be). SOC / LB: sum of costs over the sum of the agents' shortest path lengths.",
        "",
        "| goal | met | measured |",
        "| --- | --- | --- |",
    ]
    lines += [f"| {g['goal']} | {'yes' if g['met'] else 'no'} | {g['measured']} |" for g in result["goals"]]
    lines += [
        "",
        "| map | agents | first solution (s) | returned (s) | step | independent plans (s) | SOC / LB | "
        "solved | pymapf (s) | pymapf found | pymapf steps (horizon) | pymapf SOC / LB |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for o, b in zip(result["repair"], result["pymapf_lacam"]):
        lines.append(
            f"| {o['map']} | {o['agents']} | {shown(o.get('first_solution_seconds'))} | "
            f"{o['repair_seconds']} | {o['method']} | {o['independent_plans_seconds']} | {o['soc_over_lb']} | "
            f"{o['success']} | {b['seconds']} | {b.get('found')} | {shown(b.get('steps'))} ({o['horizon']}) | "
            f"{shown(b.get('soc_over_lb'))} |"
        )
    if result.get("repair_given_longer"):
        lines += [
            "",
            "The 400-agent repair on random-32-32-20 given more time (`--longer`): its sum of costs "
            "over the lower bound as the refinement goes on.",
            "",
            "| time limit (s) | returned (s) | SOC / LB | success | refinement |",
            "| --- | --- | --- | --- | --- |",
        ]
        for o in result["repair_given_longer"]:
            lns = next((part for part in o["message"].split("; ") if part.startswith("LNS:")), "")
            lines.append(f"| {o['time_limit']} | {o['repair_seconds']} | {o['soc_over_lb']} | {o['success']} | {lns} |")
    if result["whole_solve"]:
        lines += [
            "",
            "Whole solves (default settings, a child process each; the wall time includes the analysis "
            "of the final plans)"
            + (
                ", measured in a later run than the rows above (`--only-solve`)"
                if result.get("repair_rows_from_previous_run")
                else ""
            )
            + (
                ", kept from the previous run (this one ran with `--skip-solve`)"
                if result.get("whole_solve_from_previous_run")
                else ""
            )
            + ":",
            "",
            "| map | agents | finished | wall (s) | planning (s) | analysis (s) | constraints (s) | repair (s) | "
            "step | conflict-free | success | peak memory (MB) | loop: exact conflicts | R* exact | loop stopped |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        for s in result["whole_solve"]:
            lines.append(
                f"| {s['map']} | {s['agents']} | {s['finished']} | {s.get('seconds')} | "
                f"{s.get('plan_seconds')} | {s.get('analyze_seconds')} | {s.get('constraints_seconds')} | "
                f"{s.get('repair_seconds')} | {s.get('repair')} | {s.get('conflict_free')} | "
                f"{s.get('success')} | {s.get('peak_rss_mb')} | {_arrows(s.get('loop_conflicts'))} | "
                f"{_arrows(s.get('cp_rank_exact'))} | {s.get('loop_stopped') or ''} |"
            )
    return "\n".join(lines) + "\n"


def _arrows(values) -> str:
    return " -> ".join(map(str, values)) if values else ""


if __name__ == "__main__":
    sys.exit(main())
