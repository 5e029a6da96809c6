"""LaCAM at 1000 to 10,000 agents: the repair alone against C++ lacam3 on the same instances (issue 20, item 3).

Goals, all measured in one run on this machine, lacam3 alongside:

- on each 1000-agent random-1 scenario (random-64-64-10, warehouse-10-20-10-2-1, den312d, Berlin_1_256,
  warehouse-20-40-10-2-1), the repair's first solution in at most lacam3's first-solution time;
- after the time limit (10 s), the sum of costs at or below lacam3's after the same time;
- the first 5000 agents of warehouse-20-40-10-2-2's uniform 10k scenario solved in less than 65 s, and all
  10,000 conflict-free with every agent at its goal within 240 s, at most 8 GB of peak memory.

Each case runs in a child process (its peak resident memory is that child's): the scenario is loaded and
LaCAM's compiled searches are warmed up (not timed), each agent's independent shortest plan is computed (timed
apart), then :func:`app.core.mapf.repair.repair` (``auto``) runs alone with the time limit. Its first solution is
the first conflict-free joint plan doing every task (above 1000 agents the shortest plans alone are read
off the distance tables instead); the returned plan is checked by the simulator and its
sum of costs (SoC) divided by the lower bound (LB, the sum of the agents' distances alone). lacam3 (``--lacam3
PATH`` to its ``main`` binary) gets the same map, scenario, agent count and time limit; its ``result.txt`` gives
``comp_time_initial_solution``, ``cost_initial_solution`` and ``soc`` (the same sum of costs and lower bound).

    python bench/lacam_scale.py --data ../shared/data/movingai [--lacam3 PATH] [--time-limit 10]
                                [--maps random-64-64-10,...|all] [--big 5000:65,10000:240] [--out FILE]
                                [--ablation random-64-64-10,...] [--pibt-ablation den312d,...]

Writes ``docs/results/bench_lacam_scale.json`` and ``docs/results/bench_lacam_scale.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

MAPS = ("random-64-64-10", "warehouse-10-20-10-2-1", "den312d", "Berlin_1_256", "warehouse-20-40-10-2-1")
BIG_MAP, BIG_SCEN = "warehouse-20-40-10-2-2", "warehouse-20-40-10-2-2-uniform-10k"
AGENTS = 1000
PIBT_RUNS = (1, 3, 10)  # PIBT steps per successor measured by --pibt-ablation


def ours(data: str, map_name: str, scen: str, agents: int, time_limit: float) -> dict:
    """The repair alone on one case, in this process (see the module docstring)."""
    import resource

    from app.core.instances import load_movingai
    from app.core.mapf.lacam import LacamProblem
    from app.core.mapf.repair import repair, warm_up
    from app.core.simulate import simulate
    from app.experiments import independent_plans

    warm_up()
    instance = load_movingai(Path(data) / f"{map_name}.map", Path(data) / f"{scen}.scen", agents)
    lower = LacamProblem(instance).lower_bound()
    started = time.perf_counter()
    plans = independent_plans(instance) if agents <= AGENTS else shortest_plans(instance)
    planned, cpu = time.perf_counter(), time.process_time()
    outcome = repair(instance, plans, time_limit=time_limit)
    repaired, cpu = time.perf_counter(), time.process_time() - cpu
    sim = simulate(instance, outcome.plans)
    first = outcome.first_solution_seconds
    return {
        "horizon": instance.horizon,
        "lower_bound": lower,
        "independent_plans_seconds": round(planned - started, 3),
        "first_solution_seconds": None if first is None else round(first, 3),
        "repair_seconds": round(repaired - planned, 3),
        "repair_cpu_seconds": round(cpu, 3),
        "method": outcome.report.method,
        "conflict_free": sim.conflict_free,
        "success": sim.success,
        "sum_of_costs": sim.sum_of_costs,
        "soc_over_lb": round(sim.sum_of_costs / lower, 4) if sim.success else None,
        "message": outcome.report.message,
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }


def ours_one_search(data: str, map_name: str, scen: str, agents: int, time_limit: float) -> dict:
    """The repair alone without its second LaCAM search (10 PIBT steps per successor): the first solution is
    what the refinement starts from."""
    from app.core.mapf import repair as ladder

    ladder._MORE_RUNS_SHARE = 0.0
    return ours(data, map_name, scen, agents, time_limit)


def shortest_plans(instance) -> dict[str, list[str]]:
    """Each agent's shortest plan alone down its goal's distance table (agents without pickups): what
    ``independent_plans`` gives, without its A* in Python, too slow for 10,000 agents."""
    from app.core.grid import grid_index

    index = grid_index(instance.grid)
    plans = {}
    for agent in instance.agents:
        goal, cell = index.cell_id(agent.goal), index.cell_id(agent.start)
        distance = index.distance_array(goal)
        actions = []
        while cell != goal:
            following = next(c for c in index.neighbors[cell] if distance[c] < distance[cell])
            actions.append(index.move_name(cell, following))
            cell = following
        plans[agent.id] = actions + ["wait"] * (instance.horizon - len(actions))
    return plans


def scatter_ablation(data: str, map_name: str, scen: str, agents: int, time_limit: float) -> dict:
    """LaCAM's first solution without and with the scatter, then the repair alone without and with it."""
    import functools

    from app.core.instances import load_movingai
    from app.core.mapf import lacam
    from app.core.mapf import repair as ladder
    from app.core.simulate import simulate
    from app.experiments import independent_plans

    ladder.warm_up()
    instance = load_movingai(Path(data) / f"{map_name}.map", Path(data) / f"{scen}.scen", agents)
    problem = lacam.LacamProblem(instance)
    lower = problem.lower_bound()
    plans = independent_plans(instance)
    out = {}
    for spread in (False, True):
        started = time.perf_counter()
        found = lacam.first_solution(problem, started + time_limit, spread=spread)
        seconds = time.perf_counter() - started
        ladder.first_solution = functools.partial(lacam.first_solution, spread=spread)
        outcome = ladder.repair(instance, plans, time_limit=time_limit)
        sim = simulate(instance, outcome.plans)
        out["scatter" if spread else "plain"] = {
            "first_solution_seconds": round(seconds, 3),
            "first_soc_over_lb": round(lacam.path_costs(found.cells) / lower, 4),
            "repair_first_solution_seconds": round(outcome.first_solution_seconds or -1, 3),
            "repair_soc_over_lb": round(sim.sum_of_costs / lower, 4),
            "repair_success": sim.success,
        }
    return out


def pibt_runs_ablation(data: str, map_name: str, scen: str, agents: int, time_limit: float) -> dict:
    """LaCAM's first solution after the same scatter with each of ``PIBT_RUNS`` PIBT steps per successor (the
    best kept): its search time, its SoC / LB and LaCAM's own cost over LB (what lacam3's
    ``cost_initial_solution`` counts: every step of an agent not resting at its goal); then LaCAM* (anytime,
    the default steps) for the whole time limit: the cost it reaches."""
    from app.core.instances import load_movingai
    from app.core.mapf import lacam

    lacam.warm_up()
    instance = load_movingai(Path(data) / f"{map_name}.map", Path(data) / f"{scen}.scen", agents)
    problem = lacam.LacamProblem(instance)
    lower = problem.lower_bound()
    guide = lacam.scattered(problem, 0, time.perf_counter() + time_limit)
    out = {}
    for runs in PIBT_RUNS:
        started = time.perf_counter()
        found = lacam.Lacam(problem, guide=guide, pibt_runs=runs).run(started + time_limit, anytime=False)
        out[f"runs_{runs}"] = {
            "seconds": round(time.perf_counter() - started, 3),
            "steps": None if found is None else found[0].shape[1] - 1,
            "soc_over_lb": None if found is None else round(lacam.path_costs(found[0]) / lower, 4),
            "cost_over_lb": None if found is None else round(problem.cost(*found) / lower, 4),
        }
    # LaCAM* (its refinement after the first solution, with the default PIBT steps) to the time limit
    search = lacam.Lacam(problem, guide=guide)
    found = search.run(time.perf_counter() + time_limit, anytime=True)
    out["anytime"] = {
        "nodes": search.nodes,
        "soc_over_lb": None if found is None else round(lacam.path_costs(found[0]) / lower, 4),
        "cost_over_lb": None if found is None else round(problem.cost(*found) / lower, 4),
    }
    return out


def ours_in_child(data: str, map_name: str, scen: str, agents: int, time_limit: float, function: str = "ours") -> dict:
    code = (
        f"import json, sys; sys.path.insert(0, sys.argv[1]); from bench.lacam_scale import {function}; "
        f"print(json.dumps({function}(sys.argv[2], sys.argv[3], sys.argv[4], int(sys.argv[5]), float(sys.argv[6]))))"
    )
    args = [sys.executable, "-c", code, str(ROOT), data, map_name, scen, str(agents), str(time_limit)]
    done = subprocess.run(args, capture_output=True, text=True, cwd=ROOT)
    if done.returncode != 0:
        return {"failed": done.stderr.strip()[-400:]}
    return json.loads(done.stdout.strip().splitlines()[-1])


def lacam3(binary: str, data: str, map_name: str, scen: str, agents: int, time_limit: float) -> dict:
    """lacam3 on one case: its first solution's time and cost and its SoC at the end, its peak memory."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "result.txt"
        args = [binary, "-m", f"{data}/{map_name}.map", "-i", f"{data}/{scen}.scen", "-N", str(agents)]
        args += ["-t", f"{time_limit:g}", "-o", str(out)]
        started = time.perf_counter()
        process = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        _, status, usage = os.wait4(process.pid, 0)
        seconds = time.perf_counter() - started
        fields = (
            dict(line.split("=", 1) for line in out.read_text().splitlines() if "=" in line) if out.exists() else {}
        )
    first_ms = int(fields.get("comp_time_initial_solution", "-1"))
    lower, soc = int(fields.get("soc_lb", "0")), int(fields.get("soc", "0"))
    solved = fields.get("solved") == "1" and soc > 0
    return {
        "seconds": round(seconds, 3),
        "cpu_seconds": round(usage.ru_utime + usage.ru_stime, 3),
        "exit_status": os.waitstatus_to_exitcode(status),
        "first_solution_seconds": None if first_ms < 0 else round(first_ms / 1000, 3),
        # lacam3's own cost of its first solution (steps of agents not resting at their goals), not its SoC
        "first_cost_over_lb": round(int(fields["cost_initial_solution"]) / lower, 4) if solved and lower else None,
        "soc_over_lb": round(soc / lower, 4) if solved and lower else None,
        "lower_bound": lower,
        "makespan": int(fields.get("makespan", "0")) or None,
        "peak_rss_mb": round(usage.ru_maxrss / 1024, 1),
    }


def every_map(data: str, agents: int) -> list[str]:
    """The maps of the folder whose random-1 scenario has at least ``agents`` agents, by name."""
    maps = []
    for scen in sorted(Path(data).glob("*-random-1.scen")):
        name = scen.name.removesuffix("-random-1.scen")
        lines = sum(1 for line in scen.read_text().splitlines()[1:] if line.strip())
        if lines >= agents and (Path(data) / f"{name}.map").exists():
            maps.append(name)
    return maps


def listed(text: str) -> list[str]:
    """The items of a comma-separated option (none for '')."""
    return [item for item in text.split(",") if item.strip()]


def goal(name: str, met: bool, measured: str) -> dict:
    print(f"[{'met' if met else 'MISSED'}] {name}: {measured}", flush=True)
    return {"goal": name, "met": met, "measured": measured}


def shown(value, suffix: str = "") -> str:
    return "n/a" if value is None else f"{value}{suffix}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="the folder of the MovingAI maps and scenarios")
    parser.add_argument("--lacam3", help="lacam3's main binary, run alongside on the same instances")
    parser.add_argument("--time-limit", type=float, default=10.0, help="seconds for each 1000-agent case")
    parser.add_argument(
        "--maps",
        default=",".join(MAPS),
        help="comma-separated maps (their random-1 scenario), or 'all': every map of --data whose random-1 "
        "scenario has --agents agents",
    )
    parser.add_argument("--agents", type=int, default=AGENTS)
    parser.add_argument(
        "--big", default="5000:65,10000:240", help=f"agents:seconds of {BIG_SCEN} ('' for none), each a goal"
    )
    parser.add_argument(
        "--ablation", default="", help="maps (comma-separated) where LaCAM and the repair also run without the scatter"
    )
    parser.add_argument(
        "--pibt-ablation",
        default="",
        help=f"maps (comma-separated) where LaCAM's first solution also runs with {PIBT_RUNS} PIBT steps per successor",
    )
    parser.add_argument(
        "--second-search-ablation",
        default="",
        help="maps (comma-separated) where the repair also runs without its second LaCAM search (10 PIBT steps per "
        "successor), the two alternated",
    )
    parser.add_argument("--out", default=str(ROOT / "docs" / "results" / "bench_lacam_scale.json"))
    parser.add_argument("--markdown-only", action="store_true", help="only write the table again from --out's JSON")
    args = parser.parse_args()
    if args.markdown_only:
        out = Path(args.out)
        out.with_suffix(".md").write_text(markdown(json.loads(out.read_text())))
        return 0
    data = str(Path(args.data).resolve())
    rows, goals = [], []
    maps = every_map(data, args.agents) if args.maps == "all" else listed(args.maps)
    cases = [(m, f"{m}-random-1", args.agents, args.time_limit) for m in maps]
    for part in listed(args.big):
        agents, seconds = part.split(":")
        cases.append((BIG_MAP, BIG_SCEN, int(agents), float(seconds)))
    for map_name, scen, agents, limit in cases:
        row = {"map": map_name, "scenario": scen, "agents": agents, "time_limit": limit}
        row["load_average"] = round(os.getloadavg()[0], 2)  # the machine is shared: how busy it was
        row["ours"] = ours_in_child(data, map_name, scen, agents, limit)
        if args.lacam3:
            row["lacam3"] = lacam3(args.lacam3, data, map_name, scen, agents, limit)
        print(json.dumps(row), flush=True)
        rows.append(row)
        o, c = row["ours"], row.get("lacam3")
        if "failed" in o:
            goals.append(goal(f"{scen} {agents}: the repair ran", False, o["failed"]))
            continue
        first = o["first_solution_seconds"]
        if scen == BIG_SCEN:
            goals.append(
                goal(
                    f"{scen} {agents}: every agent at its goal, conflict-free, first solution within {limit:g} s",
                    o["success"] and first is not None and first <= limit,
                    f"first solution {shown(first, ' s')}, success {o['success']}, SoC / LB {shown(o['soc_over_lb'])}, "
                    f"peak {o['peak_rss_mb']} MB; lacam3 {_lacam3_text(c)}",
                )
            )
            goals.append(
                goal(f"{scen} {agents}: peak memory <= 8 GB", o["peak_rss_mb"] <= 8192, f"{o['peak_rss_mb']} MB")
            )
            continue
        if c is None:
            continue
        theirs = c["first_solution_seconds"]
        goals.append(
            goal(
                f"{scen} {agents}: first solution at most lacam3's time",
                first is not None and (theirs is None or first <= theirs),
                f"ours {shown(first, ' s')}, lacam3 {shown(theirs, ' s')}",
            )
        )
        goals.append(
            goal(
                f"{scen} {agents}: SoC after {limit:g} s at or below lacam3's",
                o["success"] and (c["soc_over_lb"] is None or o["soc_over_lb"] <= c["soc_over_lb"]),
                f"ours {shown(o['soc_over_lb'])} (success {o['success']}), lacam3 {shown(c['soc_over_lb'])}",
            )
        )

    def ablation(function: str, maps: str) -> list[dict]:
        """``function`` of this module run in a child on each of ``maps``, one row each."""
        found = []
        for map_name in listed(maps):
            scen = f"{map_name}-random-1"
            measured = ours_in_child(data, map_name, scen, args.agents, args.time_limit, function)
            found.append({"map": map_name, "agents": args.agents, "time_limit": args.time_limit, **measured})
            print(json.dumps(found[-1]), flush=True)
        return found

    scatter_rows = ablation("scatter_ablation", args.ablation)
    pibt = ablation("pibt_runs_ablation", args.pibt_ablation)
    second = []
    for map_name in listed(args.second_search_ablation):
        scen = f"{map_name}-random-1"
        row = {"map": map_name, "agents": args.agents, "time_limit": args.time_limit}
        row["load_average"] = round(os.getloadavg()[0], 2)
        row["without"] = ours_in_child(data, map_name, scen, args.agents, args.time_limit, "ours_one_search")
        row["with"] = ours_in_child(data, map_name, scen, args.agents, args.time_limit)
        second.append(row)
        print(json.dumps(row), flush=True)
    result = {
        "time_limit": args.time_limit,
        "lacam3": bool(args.lacam3),
        "cases": rows,
        "goals": goals,
        "scatter_ablation": scatter_rows,
        "pibt_runs_ablation": pibt,
        "second_search_ablation": second,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    out.with_suffix(".md").write_text(markdown(result))
    print(f"wrote {out} and {out.with_suffix('.md')}")
    return 0


def _lacam3_text(c: dict | None) -> str:
    if c is None:
        return "not run"
    return (
        f"first solution {shown(c['first_solution_seconds'], ' s')}, SoC / LB {shown(c['soc_over_lb'])}, "
        f"peak {c['peak_rss_mb']} MB"
    )


def markdown(result: dict) -> str:
    lines = [
        "# LaCAM at 1000 to 10,000 agents: the repair alone against lacam3",
        "",
        "Written by `python bench/lacam_scale.py`; every number was measured in that one run, lacam3 (C++, "
        "Release) alongside on the same machine, map, scenario, agent count and time limit. *first*: the "
        "first conflict-free plan doing every task; *SoC / LB*: the sum of costs of the plan returned at the "
        "time limit over the sum of the agents' distances alone (n/a when not every task is done); CPU: the "
        "seconds of CPU the repair (or lacam3) got; peak: the process's resident memory; load: the "
        "machine's load average when the case started (it is shared: lacam3 runs 10 PIBT threads per "
        "step and slows most when the cores are busy).",
        "",
        "| goal | met | measured |",
        "| --- | --- | --- |",
    ]
    lines += [f"| {g['goal']} | {'yes' if g['met'] else 'no'} | {g['measured']} |" for g in result["goals"]]
    lines += [
        "",
        "| map | agents | load | time limit (s) | ours: first (s) | ours: SoC / LB | ours: solved | ours: CPU (s) | "
        "ours: peak (MB) | lacam3: first (s) | lacam3: SoC / LB | lacam3: CPU (s) | lacam3: peak (MB) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in result["cases"]:
        o, c = row["ours"], row.get("lacam3") or {}
        lines.append(
            f"| {row['scenario']} | {row['agents']} | {row['load_average']} | {row['time_limit']:g} | "
            f"{shown(o.get('first_solution_seconds'))} | {shown(o.get('soc_over_lb') if o.get('success') else None)} | "
            f"{shown(o.get('success'))} | {shown(o.get('repair_cpu_seconds'))} | {shown(o.get('peak_rss_mb'))} | "
            f"{shown(c.get('first_solution_seconds'))} | {shown(c.get('soc_over_lb'))} | "
            f"{shown(c.get('cpu_seconds'))} | {shown(c.get('peak_rss_mb'))} |"
        )
    if result.get("scatter_ablation"):
        lines += [
            "",
            "The scatter measured (`--ablation`): LaCAM's first solution alone, then the repair alone, without and "
            "with it, in the same child process.",
            "",
            "| map | agents | scatter | first (s) | first SoC / LB | repair: first (s) | repair: SoC / LB | solved |",
            "| --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        for row in result["scatter_ablation"]:
            for kind in ("plain", "scatter"):
                r = row.get(kind)
                if r is None:
                    lines.append(f"| {row['map']} | {row['agents']} | {kind} | failed: {row.get('failed', '')[:80]} |")
                    continue
                lines.append(
                    f"| {row['map']} | {row['agents']} | {kind == 'scatter'} | {r['first_solution_seconds']} | "
                    f"{r['first_soc_over_lb']} | {r['repair_first_solution_seconds']} | {r['repair_soc_over_lb']} | "
                    f"{r['repair_success']} |"
                )
    if result.get("pibt_runs_ablation"):
        lines += [
            "",
            "Monte-Carlo configuration generation measured (`--pibt-ablation`): LaCAM's first solution after the same "
            "scatter, each successor the best of k PIBT steps; *cost / LB*: LaCAM's own cost (every step of an agent "
            "not resting at its goal, lacam3's `cost_initial_solution`) over the lower bound.",
            "",
            "| map | agents | PIBT steps per successor | search (s) | steps | first SoC / LB | first cost / LB |",
            "| --- | --- | --- | --- | --- | --- | --- |",
        ]
        for row in result["pibt_runs_ablation"]:
            for runs in PIBT_RUNS:
                r = row.get(f"runs_{runs}")
                if r is None:
                    lines.append(f"| {row['map']} | {row['agents']} | {runs} | failed: {row.get('failed', '')[:80]} |")
                    continue
                lines.append(
                    f"| {row['map']} | {row['agents']} | {runs} | {r['seconds']} | {shown(r['steps'])} | "
                    f"{shown(r['soc_over_lb'])} | {shown(r['cost_over_lb'])} |"
                )
        lines += [
            "",
            "LaCAM* (anytime, the default PIBT steps per successor) for the whole time limit after the same scatter: "
            "the solution it holds at the end.",
            "",
            "| map | agents | time limit (s) | nodes | SoC / LB | cost / LB |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
        for row in result["pibt_runs_ablation"]:
            r = row.get("anytime")
            if r is not None:
                lines.append(
                    f"| {row['map']} | {row['agents']} | {row['time_limit']:g} | {r['nodes']} | "
                    f"{shown(r['soc_over_lb'])} | {shown(r['cost_over_lb'])} |"
                )
    if result.get("second_search_ablation"):
        lines += [
            "",
            "The repair's second LaCAM search measured (`--second-search-ablation`): after the first solution, LaCAM "
            "again with 10 PIBT steps per successor when its time fits, the cheaper solution refined; without it, "
            "the first solution is refined for all the time left (the two runs alternated, same time limit).",
            "",
            "| map | agents | load | without: first (s) | without: SoC / LB | with: first (s) | with: SoC / LB |",
            "| --- | --- | --- | --- | --- | --- | --- |",
        ]
        for row in result["second_search_ablation"]:
            a, b = row["without"], row["with"]
            lines.append(
                f"| {row['map']} | {row['agents']} | {row['load_average']} | "
                f"{shown(a.get('first_solution_seconds'))} | {shown(a.get('soc_over_lb'))} | "
                f"{shown(b.get('first_solution_seconds'))} | {shown(b.get('soc_over_lb'))} |"
            )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
