"""What a large result weighs: the `tensor-coord solve --json` document in its default and full forms, part by
part, and the rows the service stores for it, against agents x timesteps (N x T).

Runs the loop (built-in planner, the whole analysis of every iteration, the CP factors kept so that what they
would weigh is measured too) on a shipped MovingAI map for each agent count, stores each result in a fresh
SQLite database through the service's repository, as solved by default (``keep_cp_factors`` false: the same
result without the factors) and with ``keep_cp_factors``, and writes ``docs/results/output_size.md`` and
``docs/results/output_size.json``.

    python bench/output_size.py [--map random-32-32-20] [--agents 50 100 200 400] [--detail-agents 200]
                                [--iterations 2]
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

from app.api_models import result_document
from app.core.instances import load_shipped_movingai
from app.core.loop.refine import solve
from app.core.models import SolveConfig, SolveResult
from app.service.db import make_engine, upgrade_database
from app.service.models import Job, JobStatus
from app.service.repository import Repository

MB = 1e6
COLUMNS = ("analysis", "cp", "constraints", "next_constraints")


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


def without_cp(result: SolveResult) -> SolveResult:
    """The result as a solve without ``keep_cp_factors`` gives it (its warm starts do not read the factors)."""
    return result.model_copy(
        update={
            "config": result.config.model_copy(update={"keep_cp_factors": False}),
            "final_analysis": result.final_analysis.without_cp(),
            "iterations": [r.model_copy(update={"analysis": r.analysis.without_cp()}) for r in result.iterations],
        }
    )


def row_bytes(connection, table: str, where: str) -> list[int]:
    """The bytes of each row's values as stored (text lengths; numbers as written)."""
    rows = connection.exec_driver_sql(f"select * from {table} where {where} order by id").all()
    return [sum(len(str(value)) for value in row if value is not None) for row in rows]


def stored_rows(result: SolveResult, instance) -> dict:
    """Column sums, the bytes of each stored iteration (its row and its planner-call rows) and of the job row."""
    with tempfile.TemporaryDirectory() as folder:
        engine = make_engine(upgrade_database(f"sqlite:///{folder}/bench.db"))
        repository = Repository(engine)
        job = repository.add_job(
            Job(
                id="bench",
                status=JobStatus.running.value,
                source="instance",
                instance_name=instance.name,
                n_agents=len(instance.agents),
                max_iterations=len(result.iterations),
                instance=instance.to_json(),
                config=result.config.model_dump(mode="json"),
                attempts=1,
            )
        )
        for record in result.iterations:
            repository.add_iteration(job.id, record, attempt=1)
        repository.record_result(job.id, result, attempt=1)
        with engine.connect() as connection:
            sums = connection.exec_driver_sql(
                "select " + ", ".join(f"sum(length(coalesce({c}, '')))" for c in COLUMNS) + " from iterations"
            ).one()
            final = connection.exec_driver_sql("select length(final_analysis) from jobs").scalar()
            ids = [i for (i,) in connection.exec_driver_sql("select id from iterations order by number").all()]
            per_iteration = [
                row_bytes(connection, "iterations", f"id = {i}")[0]
                + sum(row_bytes(connection, "planner_calls", f"iteration_id = {i}"))
                for i in ids
            ]
            job_row = row_bytes(connection, "jobs", "true")[0]
        engine.dispose()
    return {
        "columns": {**{f"iterations.{c}": int(v) for c, v in zip(COLUMNS, sums)}, "jobs.final_analysis": int(final)},
        "per_iteration": per_iteration,
        "job": job_row,
    }


def measure(map_name: str, agents: int, iterations: int) -> tuple[dict, SolveResult, object]:
    instance = load_shipped_movingai(map_name, agents)
    started = time.perf_counter()
    kept = asyncio.run(solve(instance, SolveConfig(max_iterations=iterations, repair="none", keep_cp_factors=True)))
    seconds = time.perf_counter() - started
    stored = {"default": stored_rows(without_cp(kept), instance), "keep_cp_factors": stored_rows(kept, instance)}
    cells = agents * instance.horizon
    row = {
        "agents": agents,
        "horizon": instance.horizon,
        "cells": cells,
        "iterations": len(kept.iterations),
        "cp_rank": [r.analysis.cp_rank for r in kept.iterations],
        "solve_seconds": round(seconds, 1),
        "exact_conflicts": [r.n_conflicts for r in kept.iterations],
        "constraints_in_force": [len(r.next_constraints) for r in kept.iterations],
        "stored": stored,
    }
    print(
        f"{agents} agents, T = {instance.horizon}: {len(kept.iterations)} iterations in {seconds:.0f} s; "
        + ", ".join(
            f"{key} {sum(s['per_iteration']) / len(s['per_iteration']) / MB:.2f} MB per iteration"
            for key, s in stored.items()
        ),
        file=sys.stderr,
        flush=True,
    )
    return row, kept, instance


def main() -> None:
    parser = argparse.ArgumentParser(description="output and storage size of large results")
    parser.add_argument("--map", default="random-32-32-20")
    parser.add_argument("--agents", type=int, nargs="+", default=[50, 100, 200, 400])
    parser.add_argument("--detail-agents", type=int, default=200, help="the count whose documents are weighed")
    parser.add_argument("--iterations", type=int, default=2)
    args = parser.parse_args()

    numbers = {"map": args.map, "iterations": args.iterations, "scale": []}
    for agents in sorted(set(args.agents) | {args.detail_agents}):
        row, kept, instance = measure(args.map, agents, args.iterations)
        numbers["scale"].append(row)
        if agents == args.detail_agents:
            numbers["detail"] = detail_numbers(kept, instance, row)
    out = ROOT / "docs" / "results"
    (out / "output_size.json").write_text(json.dumps(numbers, indent=2) + "\n")
    (out / "output_size.md").write_text(report(numbers))
    print(report(numbers))


def detail_numbers(kept: SolveResult, instance, row: dict) -> dict:
    result = without_cp(kept)
    documents = {
        "default": result_document(result, "default"),
        "full": result_document(result, "full"),
        "full, keep_cp_factors": result_document(kept, "full"),
    }
    return {
        "agents": len(instance.agents),
        "horizon": instance.horizon,
        "cells": row["cells"],
        "iterations": len(result.iterations),
        "cp_rank": result.final_analysis.cp_rank,
        "document": {detail: weight(doc) for detail, doc in documents.items()},
        "iteration": {detail: [parts(it) for it in doc["iterations"]] for detail, doc in documents.items()},
        "constraints": [{"given": len(r.constraints), "next": len(r.next_constraints)} for r in result.iterations],
        "residual_conflicts": [len(r.analysis.residual_conflicts) for r in result.iterations],
    }


def report(n: dict) -> str:
    d = n["detail"]
    detail_row = next(row for row in n["scale"] if row["agents"] == d["agents"])
    lines = [
        f"# Output size: {n['map']}, {', '.join(str(r['agents']) for r in n['scale'])} agents, "
        f"{n['iterations']} iterations",
        "",
        f"Written by `python bench/output_size.py --map {n['map']} --agents "
        f"{' '.join(str(r['agents']) for r in n['scale'])} --detail-agents {d['agents']} "
        f"--iterations {n['iterations']}` (loop alone, built-in planner, whole analysis, derived horizon T).",
        "",
        "## Stored per iteration",
        "",
        "Bytes of one stored iteration: its `iterations` row and its `planner_calls` rows (the values as stored), "
        "averaged over the iterations, per agent-timestep (B/NT); a solve by default, and one with "
        "`keep_cp_factors` (its CP factors, agents x R*, stored in `iterations.cp`). The analysis column and the "
        "two constraint columns are shown apart: the first grows with N x T, the constraints with the exact "
        "conflicts (each gives reservations on the agent met and on those next to the meeting), whose number "
        "per agent rises with the density of agents on the map.",
        "",
        "| agents N | T | N x T | exact conflicts per iteration | constraints in force after each | R* "
        "| MB per iteration | B/NT | analysis B/NT | constraints B/NT | with `keep_cp_factors`: MB | B/NT |",
        "|---:|---:|---:|---|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for row in n["scale"]:
        stored, kept = row["stored"]["default"], row["stored"]["keep_cp_factors"]
        sizes = [sum(s["per_iteration"]) / len(s["per_iteration"]) for s in (stored, kept)]
        per_cell = row["cells"] * row["iterations"]
        columns = stored["columns"]
        analysis = columns["iterations.analysis"] / per_cell
        constraints = (columns["iterations.constraints"] + columns["iterations.next_constraints"]) / per_cell
        listed = lambda values: ", ".join(f"{v:,}" for v in values)  # noqa: E731
        lines.append(
            f"| {row['agents']} | {row['horizon']} | {row['cells']:,} | {listed(row['exact_conflicts'])} | "
            f"{listed(row['constraints_in_force'])} | {listed(row['cp_rank'])} | {sizes[0] / MB:.3f} | "
            f"{sizes[0] / row['cells']:.0f} | {analysis:.0f} | {constraints:.0f} | {sizes[1] / MB:.3f} | "
            f"{sizes[1] / row['cells']:.0f} |"
        )
    lines += [
        "",
        f"## Documents at {d['agents']} agents",
        "",
        f"T = {d['horizon']}, N x T = {d['cells']:,} agent-timesteps, R* of the final plan {d['cp_rank']}.",
        "",
        "| document | MB | bytes per agent-timestep and iteration |",
        "|---|---:|---:|",
    ]
    names = {
        "default": "`solve --json`",
        "full": "`solve --json --detail full`",
        "full, keep_cp_factors": "`solve --keep-cp-factors --json --detail full`",
    }
    for detail, size in d["document"].items():
        per_cell = size / d["cells"] / (d["iterations"] + 1)  # each iteration and the final analysis
        lines.append(f"| {names[detail]} | {size / MB:.2f} | {per_cell:.0f} |")
    lines += [
        "",
        "Parts of one iteration (the last), MB:",
        "",
        "| part | default | full | full, `keep_cp_factors` |",
        "|---|---:|---:|---:|",
    ]
    forms = [d["iteration"][key][-1] for key in ("default", "full", "full, keep_cp_factors")]
    for key in sorted(set().union(*forms), key=lambda k: (-max(form.get(k, 0) for form in forms), k)):
        if max(form.get(key, 0) for form in forms) >= 5000:
            cells = " | ".join(f"{form[key] / MB:.3f}" if key in form else "-" for form in forms)
            lines.append(f"| `{key}` | {cells} |")
    lines += [
        "",
        "Constraints (given, in force next) per iteration: "
        + ", ".join(f"{c['given']:,} / {c['next']:,}" for c in d["constraints"])
        + "; residual detections per iteration: "
        + ", ".join(f"{r:,}" for r in d["residual_conflicts"])
        + ".",
        "",
        "Stored columns (SQLite, all iterations), MB:",
        "",
        "| column | default | `keep_cp_factors` |",
        "|---|---:|---:|",
    ]
    default, kept = (detail_row["stored"][key]["columns"] for key in ("default", "keep_cp_factors"))
    for key in default:
        lines.append(f"| `{key}` | {default[key] / MB:.3f} | {kept[key] / MB:.3f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    if sys.argv[1:] == ["--report"]:  # the tables again from the JSON of the last run
        print(report(json.loads((ROOT / "docs" / "results" / "output_size.json").read_text())), end="")
    else:
        main()
