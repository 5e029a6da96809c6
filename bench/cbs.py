"""How many agents CBS solves on MovingAI ``random-32-32-20`` within a time limit.

The first k agents of ``random-32-32-20-random-1.scen`` (k = 5, 10, 15, ... until CBS fails), horizon
derived as documented in ``app.core.instances``. Each run starts from the agents' independent shortest
plans. Baseline measured in the same run: prioritized planning on the same instance (its time, and the
ratio of CBS's sum of costs to prioritized planning's). Writes ``docs/results/bench_cbs.json``.

    python bench/cbs.py [--time-limit 10] [--step 5] [--map random-32-32-20]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from app.core.grid import Task, grid_index
from app.core.instances import load_shipped_movingai
from app.core.mapf.astar import plan_path
from app.core.mapf.cbs import plans_of, prioritized, solve_cbs
from app.core.simulate import simulate


def independent_plans(instance) -> dict[str, list[str]]:
    index = grid_index(instance.grid)
    return {a.id: plan_path(index, Task.of(index, a), instance.horizon).actions for a in instance.agents}


def run(map_name: str, k: int, time_limit: float) -> dict:
    instance = load_shipped_movingai(map_name, k)
    plans = independent_plans(instance)
    before = simulate(instance, plans)
    started = time.perf_counter()
    paths, nodes = solve_cbs(instance, plans, node_limit=10**9, deadline=started + time_limit)
    cbs_seconds = time.perf_counter() - started
    started = time.perf_counter()
    baseline_sim = simulate(instance, plans_of(instance, prioritized(instance)))
    prioritized_seconds = time.perf_counter() - started
    # without a CBS solution in time, the row shows prioritized planning's plans as the result
    final = plans_of(instance, paths) if paths is not None else None
    sim = simulate(instance, final) if final is not None else baseline_sim
    return {
        "agents": k,
        "horizon": instance.horizon,
        "conflicts_before": before.total_conflicts,
        "method": "cbs" if final is not None else "prioritized",
        "solved_by_cbs": final is not None,
        "solved": sim.success,
        "nodes": nodes,
        "seconds": round(cbs_seconds, 3),
        "sum_of_costs_independent": before.sum_of_costs,
        "sum_of_costs": sim.sum_of_costs,
        "changed_agents": sum(final[aid] != plans[aid] for aid in plans) if final is not None else len(plans),
        "prioritized_seconds": round(prioritized_seconds, 3),
        "prioritized_success": baseline_sim.success,
        "prioritized_sum_of_costs": baseline_sim.sum_of_costs,
        "soc_ratio_cbs_to_prioritized": round(sim.sum_of_costs / baseline_sim.sum_of_costs, 4),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--map", default="random-32-32-20")
    parser.add_argument("--time-limit", type=float, default=10.0)
    parser.add_argument("--step", type=int, default=5)
    parser.add_argument("--max-agents", type=int, default=200)
    parser.add_argument("--out", default=str(ROOT / "docs" / "results" / "bench_cbs.json"))
    args = parser.parse_args()

    rows = []
    print(f"CBS on {args.map}, first k agents, time limit {args.time_limit:g} s")
    print(
        f"{'k':>4} {'T':>4} {'confl':>6} {'method':>12} {'nodes':>7} {'s':>7} {'SOC':>6} "
        f"{'prio s':>7} {'prio SOC':>8} {'SOC/prio':>8}"
    )
    for k in range(args.step, args.max_agents + 1, args.step):
        row = run(args.map, k, args.time_limit)
        rows.append(row)
        print(
            f"{k:>4} {row['horizon']:>4} {row['conflicts_before']:>6} {row['method']:>12} {row['nodes']:>7} "
            f"{row['seconds']:>7.2f} {row['sum_of_costs']:>6} {row['prioritized_seconds']:>7.2f} "
            f"{row['prioritized_sum_of_costs']:>8} {row['soc_ratio_cbs_to_prioritized']:>8.3f}",
            flush=True,
        )
        if not row["solved_by_cbs"]:
            break
    solved = [r["agents"] for r in rows if r["solved_by_cbs"]]
    most = max(solved, default=0)
    print(
        f"CBS solved up to {most} agents within {args.time_limit:g} s "
        f"(load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs: the limit is wall time)"
    )
    result = {
        "map": args.map,
        "scenario": f"{args.map}-random-1.scen",
        "time_limit_seconds": args.time_limit,
        "most_agents_solved": most,
        "runs": rows,
        "machine": {
            "python": platform.python_version(),
            "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(),
            "load_average_1min": round(os.getloadavg()[0], 2),
        },
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
