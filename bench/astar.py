"""The single-agent space-time A* (app/core/mapf/astar.py) against an earlier revision of it, on a recorded workload.

The workload is what the product really asks of the search: every call of ``plan_path`` (and every rule added
or removed) made by

- the repair (``app.core.mapf.repair.repair``, default ``auto``: the local and neighbourhood steps, LaCAM* and the
  MAPF-LNS refinement) of the agents' independent shortest plans on ``random-32-32-20`` with 200 and 400
  agents, on ``warehouse-10-20-10-2-1`` with 400 agents, and on ``random-32-32-20`` with 200 agents that each
  collect one package first;
- whole solves of the paper's presets with the built-in planner at noise 0.3 (random tie-breaking, avoidance
  tables, entry rules) and CBS repair (avoidance tables and cost bounds).

It is recorded once, running the current implementation, then replayed call by call through both
implementations in this one run: the current ``app.core.mapf.astar`` and the baseline, the module as it was at
``--baseline`` (default: the revision before its speed-up, when it was ``app/core/search.py``), read from the
repository's history with ``git show`` (so the bench needs a clone with that history). Each replay is repeated
(``--repeats``, alternating) and the fastest kept. Every call's result must have the same cost (or be None in
both): the optimum does not change. The table also counts the calls whose plan (cells and actions) is
identical. Time spent adding and removing rules is measured apart from
the searches. Writes ``docs/results/bench_astar.md`` and ``docs/results/bench_astar.json``.

    python bench/astar.py [--repair-time 4] [--repeats 3] [--max-calls 4000]
                          [--baseline 9cbd2c8:app/core/search.py]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import random
import subprocess
import sys
import time
import types
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import app.core.mapf.astar as current
from app.core.domain import Instance, parse_instance
from app.core.grid import grid_index
from app.core.instances import load_shipped_movingai, preset
from app.core.loop import builtin_planner as builtin
from app.core.loop.refine import solve
from app.core.mapf import cbs
from app.core.mapf import neighbourhood_search as lns
from app.core.mapf import repair as repair_module
from app.core.models import SolveConfig
from app.experiments import independent_plans

_USERS = (lns, repair_module, cbs, builtin)  # the modules whose plan_path and SpaceTimeRules are recorded
BASELINE = "9cbd2c8:app/core/search.py"  # the space-time A* before its speed-up


def load_revision(revision_and_path: str) -> types.ModuleType:
    """The module at ``revision:path`` of this repository, imported as a package module of ``app.core`` (its
    relative imports then find the current ``app.core`` modules)."""
    source = subprocess.run(
        ["git", "-C", str(ROOT), "show", revision_and_path], check=True, capture_output=True, text=True
    ).stdout
    module = types.ModuleType("baseline_search")
    module.__package__ = "app.core"
    sys.modules[module.__name__] = module  # dataclasses look their module up there
    exec(compile(source, revision_and_path, "exec"), module.__dict__)
    return module


MAX_HORIZON = 1024  # the longest horizon of these workloads (the limit when they were recorded)


@dataclass
class Workload:
    name: str
    grid: object
    events: list[tuple] = field(default_factory=list)

    def calls(self) -> int:
        return sum(e[0] == "plan" for e in self.events)


class _Recorder:
    """Swaps a recording plan_path and SpaceTimeRules into the modules that use them."""

    def __init__(self, workload: Workload, max_calls: int):
        self.workload, self.max_calls = workload, max_calls
        self.saved: list[tuple[object, str, object]] = []
        self.calls = 0

    def __enter__(self) -> _Recorder:
        events, max_calls, recorder = self.workload.events, self.max_calls, self
        real_plan = current.plan_path
        rules_ids: dict[int, int] = {}

        class RecordingRules(current.SpaceTimeRules):
            _depth = 0  # rules added by reserve_path itself are not recorded twice

            def __init__(self, *args, **kwargs):
                super().__init__(*args, **kwargs)
                rules_ids[id(self)] = len(rules_ids)
                events.append(("new", rules_ids[id(self)]))

            def _log(self, *event):
                if RecordingRules._depth == 0 and recorder.calls < max_calls:
                    events.append((event[0], rules_ids[id(self)]) + event[1:])

            def forbid_vertex(self, cell, t):
                self._log("vertex", cell, t)
                super().forbid_vertex(cell, t)

            def forbid_edge(self, t, a, b):
                self._log("edge", t, a, b)
                super().forbid_edge(t, a, b)

            def forbid_entry(self, region, t):
                self._log("entry", region, t)
                super().forbid_entry(region, t)

            def reserve_path(self, cells):
                self._logged_alone("reserve", super().reserve_path, cells)

            def release_path(self, cells):
                self._logged_alone("release", super().release_path, cells)

            def _logged_alone(self, kind, method, cells):
                """Log a path's call, not the rules it adds or removes itself."""
                self._log(kind, tuple(cells))
                RecordingRules._depth += 1
                try:
                    method(cells)
                finally:
                    RecordingRules._depth -= 1

        def recording_plan(
            index, task, horizon, rules=None, *, avoidance=None, cost_bound=None, rng=None, max_expansions=None
        ):
            result = real_plan(
                index,
                task,
                horizon,
                rules,
                avoidance=avoidance,
                cost_bound=cost_bound,
                rng=rng,
                max_expansions=max_expansions,
            )
            if self.calls < max_calls:
                self.calls += 1
                events.append(
                    (
                        "plan",
                        rules_ids[id(rules)] if rules is not None else -1,
                        (task.start, task.pickups, task.goal),
                        horizon,
                        dict(avoidance) if avoidance else None,
                        cost_bound,
                        rng is not None,
                        max_expansions,
                    )
                )
            return result

        for module in _USERS:
            for name, value in (("plan_path", recording_plan), ("SpaceTimeRules", RecordingRules)):
                if hasattr(module, name):
                    self.saved.append((module, name, getattr(module, name)))
                    setattr(module, name, value)
        return self

    def __exit__(self, *exc) -> None:
        for module, name, value in self.saved:
            setattr(module, name, value)


def with_pickups(map_name: str, agents: int) -> Instance:
    """The first ``agents`` scenario rows, each agent collecting one package first: the start of scenario row
    ``agents + i`` (a free cell, usually across the map)."""
    more = load_shipped_movingai(map_name, 2 * agents)
    rows = more.agents
    index = grid_index(more.grid)
    data = {
        "name": f"{map_name}-k{agents}-pickups",
        "grid": {
            "width": more.grid.width,
            "height": more.grid.height,
            "obstacles": [list(c) for c in sorted(more.grid.blocked)],
        },
        "horizon": MAX_HORIZON,
        "agents": [
            {
                "id": rows[i].id,
                "start": list(rows[i].start),
                "goal": list(rows[i].goal),
                "pickups": [list(rows[agents + i].start)],
            }
            for i in range(agents)
        ],
    }
    instance = parse_instance(data)
    longest = max(current.shortest_length(index, current.Task.of(index, a)) for a in instance.agents)
    data["horizon"] = min(MAX_HORIZON, 2 * longest + 10)
    return parse_instance(data)


def record_repair(name: str, instance: Instance, repair_time: float, max_calls: int) -> Workload:
    plans = independent_plans(instance)
    workload = Workload(name, instance.grid)
    with _Recorder(workload, max_calls):
        repair_module.repair(instance, plans, time_limit=repair_time)
    return workload


def record_presets(max_calls: int) -> list[Workload]:
    """Built-in planner (noise 0.3) and CBS repair on the presets: one workload per grid would be fairer to
    the index caches, but the presets are tiny; each instance gets its own event block."""
    blocks = []
    for name in ("hard", "very-hard", "complex"):
        for seed in range(3):
            instance = preset(name, seed)
            workload = Workload(f"{name}/{seed}", instance.grid)
            config = SolveConfig(planner="builtin", noise=0.3, seed=seed, repair="cbs", max_iterations=5)
            with _Recorder(workload, max_calls):
                asyncio.run(solve(instance, config))
            blocks.append(workload)
    return blocks


def replay(impl, workload: Workload) -> dict:
    """Run the workload's events through ``impl`` (a search module); the time of the searches and of the rule
    changes, the states expanded and each call's (cost, cells, actions)."""
    index = impl.GridIndex(workload.grid)
    rules: dict[int, object] = {}
    results = []
    search_seconds = rules_seconds = heuristic_seconds = found_seconds = 0.0
    expanded = 0
    for k, event in enumerate(workload.events):
        kind = event[0]
        if kind == "plan":
            _, rid, (start, pickups, goal), horizon, avoidance, cost_bound, seeded, max_expansions = event
            task = impl.Task(start, pickups, goal)
            began = time.process_time()
            index.heuristic(task)  # built on a task's first call, then cached (as in the product), timed apart
            heuristic_seconds += time.process_time() - began
            rng = random.Random(k) if seeded else None
            began = time.process_time()
            path = impl.plan_path(
                index,
                task,
                horizon,
                rules.get(rid),
                avoidance=avoidance,
                cost_bound=cost_bound,
                rng=rng,
                max_expansions=max_expansions,
            )
            spent = time.process_time() - began
            search_seconds += spent
            if path is None:
                results.append(None)
            else:
                expanded += path.expanded
                found_seconds += spent
                results.append((path.cost, tuple(path.cells), tuple(path.actions)))
            continue
        began = time.process_time()
        if kind == "new":
            rules[event[1]] = impl.SpaceTimeRules(index.ncells)
        elif kind == "vertex":
            rules[event[1]].forbid_vertex(event[2], event[3])
        elif kind == "edge":
            rules[event[1]].forbid_edge(event[2], event[3], event[4])
        elif kind == "entry":
            rules[event[1]].forbid_entry(event[2], event[3])
        elif kind == "reserve":
            rules[event[1]].reserve_path(list(event[2]))
        elif kind == "release":
            rules[event[1]].release_path(list(event[2]))
        rules_seconds += time.process_time() - began
    return {
        "search": search_seconds,
        "rules": rules_seconds,
        "heuristics": heuristic_seconds,
        "found": found_seconds,
        "expanded": expanded,
        "results": results,
    }


def compare(name: str, workloads: list[Workload], repeats: int, baseline: types.ModuleType) -> dict:
    """Both implementations on the same workloads, ``repeats`` times alternating; the fastest replay of each."""
    best = {"baseline": None, "current": None}
    for _ in range(repeats):
        for label, impl in (("baseline", baseline), ("current", current)):
            runs = [replay(impl, w) for w in workloads]
            parts = ("search", "rules", "heuristics", "found", "expanded")
            total = {part: sum(r[part] for r in runs) for part in parts}
            total["results"] = [x for r in runs for x in r["results"]]
            if best[label] is None or total["search"] < best[label]["search"]:
                best[label] = total
    old, new = best["baseline"], best["current"]
    same_cost = all(
        (a is None) == (b is None) and (a is None or a[0] == b[0]) for a, b in zip(old["results"], new["results"])
    )

    def ratio(part: str) -> float | None:
        return round(old[part] / new[part], 2) if new[part] else None

    return {
        "workload": name,
        "calls": len(old["results"]),
        "found": sum(a is not None for a in old["results"]),
        "same_cost": same_cost,
        "identical_plans": sum(a == b for a, b in zip(old["results"], new["results"])),
        "baseline_search_s": round(old["search"], 4),
        "current_search_s": round(new["search"], 4),
        "search_speedup": ratio("search"),
        "baseline_expanded": old["expanded"],
        "current_expanded": new["expanded"],
        # over the calls that found a plan (a call that gives up reports no count)
        "baseline_states_per_s": round(old["expanded"] / old["found"]) if old["found"] else None,
        "current_states_per_s": round(new["expanded"] / new["found"]) if new["found"] else None,
        "baseline_rules_s": round(old["rules"], 4),
        "current_rules_s": round(new["rules"], 4),
        "rules_speedup": ratio("rules"),
        "baseline_heuristics_s": round(old["heuristics"], 4),
        "current_heuristics_s": round(new["heuristics"], 4),
        "heuristics_speedup": ratio("heuristics"),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repair-time", type=float, default=4.0, help="seconds of each recorded repair")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--max-calls", type=int, default=4000, help="plan_path calls recorded per workload")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "results")
    parser.add_argument("--baseline", default=BASELINE, help="revision:path of the A* module to compare against")
    args = parser.parse_args()
    baseline = load_revision(args.baseline)

    cases = [
        ("repair random-32-32-20 k200", lambda: load_shipped_movingai("random-32-32-20", 200)),
        ("repair random-32-32-20 k400", lambda: load_shipped_movingai("random-32-32-20", 400)),
        ("repair warehouse-10-20-10-2-1 k400", lambda: load_shipped_movingai("warehouse-10-20-10-2-1", 400)),
        ("repair random-32-32-20 k200 pickups", lambda: with_pickups("random-32-32-20", 200)),
    ]
    rows = []
    for name, make in cases:
        began = time.perf_counter()
        workload = record_repair(name, make(), args.repair_time, args.max_calls)
        print(f"{name}: recorded {workload.calls()} calls in {time.perf_counter() - began:.1f} s", flush=True)
        rows.append(compare(name, [workload], args.repeats, baseline))
        print(json.dumps(rows[-1]), flush=True)
    blocks = record_presets(args.max_calls)
    rows.append(compare("presets: built-in planner + CBS", blocks, args.repeats, baseline))
    print(json.dumps(rows[-1]), flush=True)

    def overall(*parts: str) -> float:
        old = sum(r[f"baseline_{part}_s"] for r in rows for part in parts)
        new = sum(r[f"current_{part}_s"] for r in rows for part in parts)
        return round(old / new, 2)

    summary = {
        "search_speedup_overall": overall("search"),
        "search_and_heuristics_speedup": overall("search", "heuristics"),
        "all_same_cost": all(r["same_cost"] for r in rows),
    }
    load = os.getloadavg()
    document = {
        "rows": rows,
        "summary": summary,
        "repair_time": args.repair_time,
        "repeats": args.repeats,
        "baseline": args.baseline,
        "python": platform.python_version(),
        "load_average": [round(x, 2) for x in load],
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_astar.json").write_text(json.dumps(document, indent=2) + "\n")
    (args.out / "bench_astar.md").write_text(render(document))
    print(json.dumps(summary))


def render(document: dict) -> str:
    s = document["summary"]
    lines = [
        "# Space-time A*: the current implementation against its baseline",
        "",
        "Written by `python bench/astar.py` (the workload is described in its docstring). Both implementations",
        "replay the same recorded calls in one run; times are CPU seconds of this process (the machine is shared),",
        f"the fastest of {document['repeats']} replays each; load average at the end "
        f"{', '.join(str(x) for x in document['load_average'])} (Python {document['python']}).",
        "",
        "- search: the `plan_path` calls; states/s over the calls that found a plan;",
        "- rules: adding and removing rules (`reserve_path`, `release_path`, `forbid_*`);",
        "- heuristics: building a task's distance maps and bounds on its first call (cached afterwards).",
        "",
        "| workload | calls | found | same cost | identical plans | search s baseline | search s current | "
        "search speed-up | states/s baseline | states/s current | rules speed-up | heuristics s baseline | "
        "heuristics s current | heuristics speed-up |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in document["rows"]:
        lines.append(
            f"| {r['workload']} | {r['calls']} | {r['found']} | {'yes' if r['same_cost'] else 'NO'} | "
            f"{r['identical_plans']} | {r['baseline_search_s']} | {r['current_search_s']} | "
            f"{r['search_speedup']}x | {r['baseline_states_per_s']} | {r['current_states_per_s']} | "
            f"{r['rules_speedup']}x | {r['baseline_heuristics_s']} | {r['current_heuristics_s']} | "
            f"{r['heuristics_speedup']}x |"
        )
    lines += [
        "",
        f"All workloads: search {s['search_speedup_overall']}x, search + heuristics "
        f"{s['search_and_heuristics_speedup']}x; every call the same cost: "
        f"{'yes' if s['all_same_cost'] else 'NO'}.",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
