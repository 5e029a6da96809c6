"""What a large result weighs: the `tensor-coord solve --json` document in its default and full forms, part by
part, and the rows the service stores for it, against agents x timesteps (N x T).

Runs the loop (built-in planner, the whole analysis of every iteration) on a shipped MovingAI map, stores the
result in a fresh SQLite database through the service's repository, and writes
``docs/results/output_size.md`` and ``docs/results/output_size.json``.

    python bench/output_size.py [--map random-32-32-20] [--agents 200] [--iterations 3]
    python bench/output_size.py --report   # the tables again from docs/results/output_size.json
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from app.core.instances import load_shipped_movingai  # noqa: E402
from app.core.models import SolveConfig  # noqa: E402
from app.core.refine import solve  # noqa: E402
from app.service.db import make_engine, upgrade_database  # noqa: E402
from app.service.models import Job, JobStatus  # noqa: E402
from app.service.repository import Repository  # noqa: E402

MB = 1e6


def weight(value) -> int:
    return len(json.dumps(value, separators=(",", ":")))


def parts(document: dict, prefix: str = "") -> dict[str, int]:
    """Bytes of each top-level key (and of the keys of ``analysis`` / ``final_analysis``)."""
    out = {}
    for key, value in document.items():
        out[prefix + key] = weight(value)
        if key in ("analysis", "final_analysis") and isinstance(value, dict):
            out.update({f"{prefix}{key}.{k}": weight(v) for k, v in value.items()})
    return out


def stored_rows(result, instance) -> dict[str, int]:
    with tempfile.TemporaryDirectory() as folder:
        engine = make_engine(upgrade_database(f"sqlite:///{folder}/bench.db"))
        repository = Repository(engine)
        job = repository.add_job(Job(id="bench", status=JobStatus.running.value, source="instance",
                                     instance_name=instance.name, n_agents=len(instance.agents),
                                     max_iterations=len(result.iterations), instance=instance.to_json(),
                                     config=result.config.model_dump(mode="json"), attempts=1))
        for record in result.iterations:
            repository.add_iteration(job.id, record, attempt=1)
        repository.record_result(job.id, result, attempt=1)
        columns = ("analysis", "cp", "constraints", "next_constraints")
        with engine.connect() as connection:
            sums = connection.exec_driver_sql(
                "select " + ", ".join(f"sum(length(coalesce({c}, '')))" for c in columns) + " from iterations").one()
            final = connection.exec_driver_sql("select length(final_analysis) from jobs").scalar()
            calls = connection.exec_driver_sql("select count(*) from planner_calls").scalar()
        engine.dispose()
    return {**{f"iterations.{c}": int(v) for c, v in zip(columns, sums)}, "jobs.final_analysis": int(final),
            "planner_calls (rows)": int(calls)}


def main() -> None:
    parser = argparse.ArgumentParser(description="output and storage size of a large result")
    parser.add_argument("--map", default="random-32-32-20")
    parser.add_argument("--agents", type=int, default=200)
    parser.add_argument("--iterations", type=int, default=3)
    args = parser.parse_args()

    instance = load_shipped_movingai(args.map, args.agents)
    started = time.perf_counter()
    result = asyncio.run(solve(instance, SolveConfig(max_iterations=args.iterations, repair="none")))
    seconds = time.perf_counter() - started
    documents = {detail: result.document(detail) for detail in ("default", "full")}
    cells = len(instance.agents) * instance.horizon
    numbers = {
        "map": args.map, "agents": len(instance.agents), "horizon": instance.horizon, "cells": cells,
        "iterations": len(result.iterations), "cp_rank": result.final_analysis.cp_rank,
        "solve_seconds": round(seconds, 1),
        "document": {detail: weight(doc) for detail, doc in documents.items()},
        "top_level": {detail: parts({k: v for k, v in doc.items() if k != "iterations"})
                      for detail, doc in documents.items()},
        "iteration": {detail: [parts(it) for it in doc["iterations"]] for detail, doc in documents.items()},
        "constraints": [{"given": len(r.constraints), "next": len(r.next_constraints)} for r in result.iterations],
        "residual_conflicts": [len(r.analysis.residual_conflicts) for r in result.iterations],
        "stored": stored_rows(result, instance),
    }
    out = ROOT / "docs" / "results"
    (out / "output_size.json").write_text(json.dumps(numbers, indent=2) + "\n")
    (out / "output_size.md").write_text(report(numbers))
    print(report(numbers))


def report(n: dict) -> str:
    lines = [
        f"# Output size: {n['map']}, {n['agents']} agents, T = {n['horizon']}, {n['iterations']} iterations",
        "",
        f"Written by `python bench/output_size.py --map {n['map']} --agents {n['agents']} "
        f"--iterations {n['iterations']}` (loop alone, built-in planner, whole analysis; R* of the final plan "
        f"{n['cp_rank']}). N x T = {n['cells']:,} agent-timesteps.",
        "",
        "| document | MB | bytes per agent-timestep and iteration |",
        "|---|---:|---:|",
    ]
    for detail, size in n["document"].items():
        per_cell = size / n["cells"] / (n["iterations"] + 1)  # each iteration and the final analysis
        lines.append(f"| `solve --json --detail {detail}` | {size / MB:.2f} | {per_cell:.0f} |")
    lines += ["", "Parts of one iteration (the last), MB:", "", "| part | default | full |", "|---|---:|---:|"]
    default, full = n["iteration"]["default"][-1], n["iteration"]["full"][-1]
    for key in sorted(set(default) | set(full), key=lambda k: -full.get(k, default.get(k, 0))):
        size = max(default.get(key, 0), full.get(key, 0))
        if size >= 5000:
            cell = lambda part: f"{part[key] / MB:.3f}" if key in part else "-"  # noqa: E731
            lines.append(f"| `{key}` | {cell(default)} | {cell(full)} |")
    lines += ["", "Constraints (given, in force next) per iteration: "
              + ", ".join(f"{c['given']:,} / {c['next']:,}" for c in n["constraints"])
              + "; residual detections per iteration: " + ", ".join(f"{r:,}" for r in n["residual_conflicts"]) + ".",
              "", "Stored rows (SQLite, all iterations), MB:", "", "| column | MB |", "|---|---:|"]
    for key, size in n["stored"].items():
        lines.append(f"| `{key}` | {size:,} |" if "rows" in key else f"| `{key}` | {size / MB:.3f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    if sys.argv[1:] == ["--report"]:  # the tables again from the JSON of the last run
        print(report(json.loads((ROOT / "docs" / "results" / "output_size.json").read_text())), end="")
    else:
        main()
