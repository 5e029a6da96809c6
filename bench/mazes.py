"""Mazes with pickups, as a new user tries them: does the repair finish every task within the horizon?

Maps: ``maze-32-32-2`` (shipped, the MovingAI one) and two made here in the MovingAI format, written to a
temporary directory and read back by the product's importer (:func:`app.core.instances.load_movingai`): a
63x63 depth-first maze with corridors of 2 ("the 64x64 maze") and a 32x32 one with corridors of 4. Agents are
a scenario's first K; pickups are drawn at random from the free cells (seeded) and added to the imported
instance as a user adds them to its JSON, with the horizon a user would derive, ``min(1024, 2 x longest task
+ 10)``. ``random``: pickups as drawn, so some tasks alone may need more than 1024 steps (then no plan does
every task); ``fit``: an agent's pickups are drawn again until its task alone fits the horizon.

Each instance is repaired from the agents' independent shortest plans (what the loop's first iteration
gives) with the product's defaults (``repair: auto``, ``repair_time_limit`` 7 s), and the result is checked by
the simulator. Writes ``docs/results/mazes.json`` and ``docs/results/mazes.md``; the load average before and
after is recorded (the repair's result depends on the CPU it gets).

    python bench/mazes.py [--time-limit 7] [--agents 50 100 200 400]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import sys
import tempfile
import time
from collections import deque
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from app.core.domain import parse_instance
from app.core.grid import Task, grid_index
from app.core.instances import load_movingai, maze_rows
from app.core.mapf.astar import shortest_length
from app.core.mapf.repair import repair, warm_up
from app.core.models import SolveConfig
from app.core.simulate import simulate
from app.experiments import independent_plans

RESULTS = ROOT / "docs" / "results"
SHIPPED = ROOT / "app" / "data" / "movingai"
MAX_HORIZON = 1024
# (map, pickups per agent, pickups drawn: "random" or "fit", agent counts capped by the scenario)
CASES = [
    ("maze-64-64-2", 0, "random"),
    ("maze-64-64-2", 1, "random"),
    ("maze-64-64-2", 1, "fit"),
    ("maze-64-64-2", 2, "fit"),
    ("maze-32-32-2", 1, "random"),
    ("maze-32-32-2", 2, "random"),
    ("maze-32-32-4", 1, "random"),
    ("maze-32-32-4", 2, "random"),
]


def write_movingai(directory: Path, name: str, rows: list[str], agents: int, seed: int) -> None:
    """``name.map`` and ``name-random-1.scen`` (random distinct starts and goals on free cells)."""
    height, width = len(rows), len(rows[0])
    (directory / f"{name}.map").write_text(
        "\n".join(["type octile", f"height {height}", f"width {width}", "map", *rows]) + "\n"
    )
    rng = random.Random(seed)
    free = [(x, y) for y in range(height) for x in range(width) if rows[y][x] == "."]
    lines = ["version 1"] + [
        f"0\t{name}.map\t{width}\t{height}\t{sx}\t{sy}\t{gx}\t{gy}\t0"
        for (sx, sy), (gx, gy) in zip(rng.sample(free, agents), rng.sample(free, agents))
    ]
    (directory / f"{name}-random-1.scen").write_text("\n".join(lines) + "\n")


def make_maps(directory: Path) -> dict[str, tuple[Path, Path]]:
    rows_64 = maze_rows(21, 2, 5)  # 64 x 64 with its walls; the last row and column are walls, dropped: 63 x 63
    write_movingai(directory, "maze-64-64-2", [row[:63] for row in rows_64[:63]], 1000, 100)
    rows_32 = [row + "@" for row in maze_rows(6, 4, 11)] + ["@" * 32]  # 31 x 31, walled to 32 x 32
    write_movingai(directory, "maze-32-32-4", rows_32, 500, 100)
    maps = {
        name: (directory / f"{name}.map", directory / f"{name}-random-1.scen")
        for name in ("maze-64-64-2", "maze-32-32-4")
    }
    maps["maze-32-32-2"] = (SHIPPED / "maze-32-32-2.map", SHIPPED / "maze-32-32-2-random-1.scen")
    return maps


def scenario_rows(scen: Path) -> int:
    return sum(1 for line in scen.read_text().splitlines()[1:] if line.strip())


def with_pickups(instance, per_agent: int, drawn: str, seed: int):
    """Pickups added to each agent (free cells of its start's component, seeded), the horizon derived again."""
    if per_agent == 0:
        return instance
    rng = random.Random(seed)
    index = grid_index(instance.grid)
    data = instance.to_json()
    reachable = _component(index, index.cell_id(instance.agents[0].start))
    free = [list(index.cell(c)) for c in sorted(reachable)]
    for agent in data["agents"]:
        while True:
            agent["pickups"] = [rng.choice(free) for _ in range(per_agent)]
            need = shortest_length(index, Task.of(index, parse_instance({**data, "agents": [agent]}).agents[0]))
            if drawn == "random" or need <= MAX_HORIZON:
                break
    data["horizon"] = MAX_HORIZON
    longest = max(shortest_length(index, Task.of(index, a)) for a in parse_instance(data).agents)
    data["horizon"] = min(MAX_HORIZON, 2 * longest + 10)
    return parse_instance(data)


def _component(index, start: int) -> set[int]:
    seen, queue = {start}, deque([start])
    while queue:
        for n in index.neighbors[queue.popleft()]:
            if n not in seen:
                seen.add(n)
                queue.append(n)
    return seen


def run_case(maps, name: str, agents: int, per_agent: int, drawn: str, time_limit: float) -> dict:
    instance = with_pickups(load_movingai(*maps[name], agents), per_agent, drawn, seed=agents)
    index = grid_index(instance.grid)
    too_long = sum(shortest_length(index, Task.of(index, a)) > instance.horizon for a in instance.agents)
    plans = independent_plans(instance)
    wall, cpu = time.perf_counter(), time.process_time()
    outcome = repair(instance, plans, time_limit=time_limit)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    sim = simulate(instance, outcome.plans)
    lacam = next((note for note in outcome.report.message.split("; ") if note.startswith("LaCAM")), "")
    return {
        "map": name,
        "agents": agents,
        "pickups": per_agent,
        "drawn": drawn,
        "horizon": instance.horizon,
        "too_long": too_long,
        "conflict_free": sim.conflict_free,
        "success": sim.success,
        "failed": sum(not ok for ok in sim.agent_success.values()),
        "method": outcome.report.method,
        "seconds": round(wall, 2),
        "cpu_seconds": round(cpu, 2),
        "first_solution_seconds": None
        if outcome.first_solution_seconds is None
        else round(outcome.first_solution_seconds, 2),
        "lacam": lacam,
    }


def markdown(rows: list[dict], meta: dict) -> str:
    lines = [
        "# Mazes with pickups: the repair within the horizon",
        "",
        "Written by `python bench/mazes.py` (see its docstring for the maps, the pickups and the horizon).",
        f"Repair time limit {meta['time_limit']} s; load average {meta['load_before']} before, "
        f"{meta['load_after']} after (2 cores); {meta['seconds']:.0f} s in all.",
        "",
        "`too long`: agents whose task alone needs more steps than the horizon (no plan finishes them); `failed`:",
        "agents whose task the simulator finds not done in the returned plan; `first`: seconds to the first",
        "conflict-free plan doing every task; `cpu`: processor seconds of the repair (less than its wall time when",
        "the machine is shared).",
        "",
        "| map | pickups | agents | T | too long | conflict-free | failed | method | wall s | cpu s | first s "
        "| LaCAM |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        first = "" if r["first_solution_seconds"] is None else f"{r['first_solution_seconds']:.2f}"
        lines.append(
            f"| {r['map']} | {r['pickups']} {r['drawn'] if r['pickups'] else ''} | {r['agents']} | "
            f"{r['horizon']} | {r['too_long']} | {'yes' if r['conflict_free'] else 'NO'} | {r['failed']} | "
            f"{r['method']} | {r['seconds']:.2f} | {r['cpu_seconds']:.2f} | {first} | {r['lacam']} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--time-limit", type=float, default=SolveConfig().repair_seconds(0))
    parser.add_argument("--agents", type=int, nargs="+", default=[50, 100, 200, 400])
    args = parser.parse_args(argv)
    warm_up()
    started, load_before = time.perf_counter(), round(os.getloadavg()[0], 2)
    rows = []
    with tempfile.TemporaryDirectory() as directory:
        maps = make_maps(Path(directory))
        for name, per_agent, drawn in CASES:
            for agents in sorted({min(k, scenario_rows(maps[name][1])) for k in args.agents}):
                row = run_case(maps, name, agents, per_agent, drawn, args.time_limit)
                print(json.dumps(row), flush=True)
                rows.append(row)
    meta = {
        "time_limit": args.time_limit,
        "load_before": load_before,
        "load_after": round(os.getloadavg()[0], 2),
        "seconds": time.perf_counter() - started,
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "mazes.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1) + "\n")
    (RESULTS / "mazes.md").write_text(markdown(rows, meta))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
