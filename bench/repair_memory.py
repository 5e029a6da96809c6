"""Peak memory of the repair on the benchmark's largest map, stage by stage, in one process (issue 20, item 2).

orz900d (978k cells, 96.6k free) with 1000 agents of its random-1 scenario: the peak resident memory
(``ru_maxrss``) and the seconds after each stage: the import, LaCAM's problem (its distance tables), its first
solution, the agents' independent plans (the Python A*), then :func:`app.core.mapf.repair.repair` with
``--time-limit`` (LaCAM again, then the refinement on hashed tables). Needs the benchmark files (``--data``).

    python bench/repair_memory.py [--data DIR] [--map orz900d] [--agents 1000] [--time-limit 10] [--out FILE]

Writes ``docs/results/bench_repair_memory.json`` and ``docs/results/bench_repair_memory.md``.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def peak_mb() -> float:
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "movingai")
    parser.add_argument("--map", default="orz900d")
    parser.add_argument("--agents", type=int, default=1000)
    parser.add_argument("--time-limit", type=float, default=10.0)
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "bench_repair_memory.json")
    args = parser.parse_args()

    from app.core.instances import load_movingai
    from app.core.mapf.lacam import LacamProblem, first_solution
    from app.core.mapf.repair import repair, warm_up
    from app.experiments import independent_plans

    warm_up()
    stages = [{"stage": "start (searches loaded)", "seconds": 0.0, "peak_mb": peak_mb()}]

    def stage(name: str, began: float) -> None:
        stages.append({"stage": name, "seconds": round(time.perf_counter() - began, 2), "peak_mb": peak_mb()})
        print(json.dumps(stages[-1]), flush=True)

    began = time.perf_counter()
    instance = load_movingai(args.data / f"{args.map}.map", args.data / f"{args.map}-random-1.scen", args.agents)
    stage("import", began)
    began = time.perf_counter()
    problem = LacamProblem(instance)
    stage("LaCAM's problem", began)
    began = time.perf_counter()
    found = first_solution(problem, time.perf_counter() + 60.0)
    stage(f"LaCAM's first solution ({found.steps} steps)", began)
    del problem, found
    began = time.perf_counter()
    plans = independent_plans(instance)
    stage("independent plans", began)
    began = time.perf_counter()
    outcome = repair(instance, plans, time_limit=args.time_limit)
    stage(f"repair, time limit {args.time_limit:g} s", began)
    result = {"map": args.map, "agents": args.agents, "stages": stages, "message": outcome.report.message}
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    lines = [
        f"# Peak memory of the repair: {args.map}, {args.agents} agents",
        "",
        "Written by `python bench/repair_memory.py`: one process, the peak resident memory after each stage.",
        "",
        "| stage | seconds | peak MB |",
        "|---|---|---|",
        *(f"| {s['stage']} | {s['seconds']} | {s['peak_mb']} |" for s in stages),
        "",
        f"The repair's report: {outcome.report.message}",
    ]
    args.out.with_suffix(".md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
