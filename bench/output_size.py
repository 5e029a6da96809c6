"""What a large result weighs: the `tensor-coord solve --json` document in its default and full forms, part by
part, and the rows the service stores for it, against agents x timesteps (N x T).

Runs the loop (built-in planner, the whole analysis of every iteration, the CP factors kept so that what they
would weigh is measured too) on a shipped MovingAI map for each agent count, stores each result in a fresh
SQLite database through the service's repository, as solved by default (``keep_cp_factors`` false: the same
result without the factors) and with ``keep_cp_factors``, and writes ``docs/results/output_size.md`` and
``docs/results/output_size.json``. The stored rows are weighed as stored (compressed) and as their JSON text
(what they weighed before the compression of migration 0011).

``--crowd N`` (default 10,000; 0: none) adds a result of N agents and ``--crowd-horizon`` timesteps built without
solving (bench/synthetic_run.py's warehouse walks), analysed as a solve of that size analyses it (the CP rank
search left out above ``cp_max_agents``): its stored rows, the time their reads take against the same reads of
the rows as the previous version stored them (uncompressed JSON, after a downgrade to 0010, in the same run), and
the sizes of `solve --json` and of `GET /jobs/{id}`.

    python bench/output_size.py [--map random-32-32-20] [--agents 50 100 200 400] [--detail-agents 200]
                                [--iterations 2] [--crowd 10000] [--crowd-horizon 500]
    python bench/output_size.py --report   # the tables again from docs/results/output_size.json
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

sys.path.insert(0, str(ROOT / "bench"))

import orjson
from alembic import command
from synthetic_run import one_iteration_result, synthetic_instance_and_plans

from app.api_models import result_document
from app.core.instances import load_shipped_movingai
from app.core.loop.compact import stored_iteration
from app.core.loop.refine import solve
from app.core.models import PlannerCall, SolveConfig, SolveResult
from app.core.plan_text import COMPACT_PLANS_ABOVE
from app.core.tensor.analysis import analyze
from app.service import compressed
from app.service.compressed import encode_json, json_bytes
from app.service.db import alembic_config, make_engine, upgrade_database
from app.service.models import Job, JobStatus, job_public
from app.service.repository import Repository

MB = 1e6
COLUMNS = ("analysis", "cp", "constraints", "next_constraints")
LEVELS = (1, 6, 9)  # zlib levels compared on the largest values
STORED_LEVEL = compressed.LEVEL
STORED, TEXT = 0, 1  # the two weights of a stored value: as stored (compressed), as JSON text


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


def value_bytes(value) -> tuple[int, int]:
    """A stored value's bytes as stored and as JSON text (a compressed column's decompressed, other values as
    written)."""
    if isinstance(value, bytes):
        return len(value), len(json_bytes(value))
    return len(str(value)), len(str(value))


def summed(values) -> list[int]:
    """The bytes of ``values``, as stored and as JSON text."""
    sizes = [value_bytes(v) for v in values if v is not None]
    return [sum(size[STORED] for size in sizes), sum(size[TEXT] for size in sizes)]


def row_bytes(connection, table: str, where: str) -> list[int]:
    """The bytes of the rows' values, as stored and as JSON text."""
    rows = connection.exec_driver_sql(f"select * from {table} where {where}").all()
    return summed(value for row in rows for value in row)


def column_bytes(connection, table: str, column: str) -> list[int]:
    """A column's bytes over every row, as stored and as JSON text."""
    return summed(connection.exec_driver_sql(f"select {column} from {table}").scalars())


def store_result(repository: Repository, result: SolveResult, instance) -> str:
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
    return job.id


def weighed_rows(engine) -> dict:
    """Column sums, the bytes of each stored iteration (its row and its planner-call rows) and of the job row,
    each as [stored, JSON text]."""
    with engine.connect() as connection:
        columns = {f"iterations.{c}": column_bytes(connection, "iterations", c) for c in COLUMNS}
        columns |= {f"jobs.{c}": column_bytes(connection, "jobs", c) for c in ("final_analysis", "final_plans")}
        ids = [i for (i,) in connection.exec_driver_sql("select id from iterations order by number").all()]
        per_iteration = []
        for i in ids:
            row, calls = (
                row_bytes(connection, "iterations", f"id = {i}"),
                row_bytes(connection, "planner_calls", f"iteration_id = {i}"),
            )
            per_iteration.append([row[STORED] + calls[STORED], row[TEXT] + calls[TEXT]])
        job_row = row_bytes(connection, "jobs", "true")
    return {"columns": columns, "per_iteration": per_iteration, "job": job_row}


def stored_rows(result: SolveResult, instance) -> dict:
    with tempfile.TemporaryDirectory() as folder:
        engine = make_engine(upgrade_database(f"sqlite:///{folder}/bench.db"))
        store_result(Repository(engine), result, instance)
        weighed = weighed_rows(engine)
        engine.dispose()
    return weighed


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
            f"{key} {mean_iteration(s, STORED) / MB:.2f} MB per iteration ({mean_iteration(s, TEXT) / MB:.2f} MB as "
            "JSON text)"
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
    parser.add_argument(
        "--crowd", type=int, default=10_000, help="agents of the result built without solving (0: none)"
    )
    parser.add_argument("--crowd-horizon", type=int, default=500)
    args = parser.parse_args()

    numbers = {"map": args.map, "iterations": args.iterations, "scale": []}
    for agents in sorted(set(args.agents) | {args.detail_agents}):
        row, kept, instance = measure(args.map, agents, args.iterations)
        numbers["scale"].append(row)
        if agents == args.detail_agents:
            numbers["detail"] = detail_numbers(kept, instance, row)
    if args.crowd:
        numbers["crowd"] = crowd_numbers(args.crowd, args.crowd_horizon)
    out = ROOT / "docs" / "results"
    (out / "output_size.json").write_text(json.dumps(numbers, indent=2) + "\n")
    (out / "output_size.md").write_text(report(numbers))
    print(report(numbers))


def mean_iteration(stored: dict, which: int) -> float:
    """Bytes of one stored iteration (as stored or as JSON text), averaged over the iterations."""
    return sum(sizes[which] for sizes in stored["per_iteration"]) / len(stored["per_iteration"])


def crowd_result(agents: int, horizon: int) -> tuple[SolveResult, object]:
    """A one-iteration result of ``agents`` synthetic walks, analysed as the loop analyses a solve of that size
    (default settings: above ``cp_max_agents`` agents, without the CP rank search), every agent planned once."""
    instance, plans = synthetic_instance_and_plans(agents, horizon)
    config = SolveConfig()
    reason = f"{agents} agents are above cp_max_agents {config.cp_max_agents}"
    if agents <= config.cp_max_agents:
        raise SystemExit(f"--crowd {agents}: a crowd is above cp_max_agents ({config.cp_max_agents})")
    analysis = analyze(plans, instance, params=config.analysis_params(), skip_cp=reason)
    calls = [PlannerCall(agent_id=aid, planner="builtin") for aid in plans]
    result = one_iteration_result(
        instance, config, plans, analysis, planner_calls=calls, analysis_status="skipped", analysis_message=reason
    )
    return result, instance


def seconds(read, repeats: int = 3) -> float:
    """The best of ``repeats`` timings of ``read()``."""
    best = float("inf")
    for _ in range(repeats):
        started = time.perf_counter()
        read()
        best = min(best, time.perf_counter() - started)
    return round(best, 3)


def reads_now(repository: Repository, job_id: str) -> dict[str, float]:
    """The repository's reads of a large job: what the dashboard's figures and GET /jobs/{id} read."""
    return {
        "iteration_analysis": seconds(lambda: repository.iteration_analysis(job_id, 1)),
        "final_analysis": seconds(lambda: repository.final_analysis(job_id)),
        "iteration_conflicts": seconds(lambda: repository.iteration_conflicts(job_id)),
        "get_job": seconds(lambda: repository.get_job(job_id)),
    }


def reads_before(engine, job_id: str) -> dict[str, float]:
    """The same reads of the rows as 0010 stored them (JSON text), as the repository of that version made them."""
    json_columns = ("instance", "config", "final_plans", "final_conflicts", "repair", "timings", "planner_errors")

    def query(sql: str):
        with engine.connect() as connection:
            return connection.exec_driver_sql(sql, (job_id,)).all()

    def job():
        [row] = query(f"select {', '.join(json_columns)} from jobs where id = ?")
        return [json.loads(value) for value in row if value is not None]

    return {
        "iteration_analysis": seconds(
            lambda: query("select cast(analysis as text) from iterations where job_id = ? and number = 1")[0][
                0
            ].encode()
        ),
        "final_analysis": seconds(
            lambda: query("select cast(final_analysis as text) from jobs where id = ?")[0][0].encode()
        ),
        "iteration_conflicts": seconds(
            lambda: [
                json.loads(conflicts)
                for _, conflicts in query(
                    "select number, json_quote(json_extract(analysis, '$.\"conflicts\"')) from iterations "
                    "where job_id = ? order by number"
                )
            ]
        ),
        "get_job": seconds(job),
    }


def compression_levels(result: SolveResult) -> dict[int, list[float]]:
    """Per zlib level, the bytes and seconds of compressing the largest stored values (the analyses and the
    final plans) and of decompressing them to JSON text; the service stores at ``compressed.LEVEL``."""
    values = [(stored_iteration(r)["analysis"], True) for r in result.iterations]
    values += [(result.final_analysis.model_dump(mode="json"), True), (result.final_plans, False)]
    out = {}
    for level in LEVELS:
        compressed.LEVEL = level
        started = time.perf_counter()
        blobs = [encode_json(value, by_member=by_member) for value, by_member in values]
        encoded = time.perf_counter() - started
        started = time.perf_counter()
        text = sum(len(json_bytes(blob)) for blob in blobs)
        out[level] = [sum(map(len, blobs)), text, round(encoded, 2), round(time.perf_counter() - started, 2)]
    compressed.LEVEL = STORED_LEVEL
    return out


def crowd_numbers(agents: int, horizon: int) -> dict:
    started = time.perf_counter()
    result, instance = crowd_result(agents, horizon)
    print(f"{agents} agents x {horizon} timesteps built in {time.perf_counter() - started:.0f} s", file=sys.stderr)
    steps = sum(map(len, result.final_plans.values()))
    numbers: dict = {"agents": agents, "horizon": horizon, "cells": steps, "map": instance.name}
    with tempfile.TemporaryDirectory() as folder:
        url = upgrade_database(f"sqlite:///{folder}/bench.db")
        engine = make_engine(url)
        repository = Repository(engine)
        started = time.perf_counter()
        job_id = store_result(repository, result, instance)
        numbers["store_seconds"] = round(time.perf_counter() - started, 1)
        numbers["levels"] = compression_levels(result)
        numbers["stored"] = weighed_rows(engine)
        numbers["reads"] = reads_now(repository, job_id)
        job = job_public(repository.get_job(job_id), COMPACT_PLANS_ABOVE)
        numbers["get_job"] = {
            "bytes": len(job.model_dump_json()),
            "plans_form": job.plans_form,
            "final_plans_bytes": weight(job.final_plans),
            "links_plans": job.links.plans,
        }
        engine.dispose()
        command.downgrade(alembic_config(url), "0010")
        engine = make_engine(url)
        numbers["reads_before"] = reads_before(engine, job_id)
        numbers["load_average"] = round(os.getloadavg()[0], 1)
        engine.dispose()
    numbers["plans_actions_bytes"] = weight(result.final_plans)  # GET /jobs/{id}/plans?format=actions, all agents
    started = time.perf_counter()
    numbers["document"] = {
        "default": len(orjson.dumps(result_document(result, "default", compact=steps > COMPACT_PLANS_ABOVE))),
        "full": len(orjson.dumps(result_document(result, "full"))),
    }
    print(f"documents weighed in {time.perf_counter() - started:.0f} s", file=sys.stderr)
    return numbers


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


def megabytes(sizes: list[int]) -> str:
    return f"{sizes[STORED] / MB:.3f} / {sizes[TEXT] / MB:.3f}"


def crowd_report(c: dict) -> list[str]:
    stored, cells = c["stored"], c["cells"]
    per_iteration = stored["per_iteration"][0]
    reads, before = c["reads"], c["reads_before"]
    job = c["get_job"]
    lines = [
        "",
        f"## {c['agents']:,} agents",
        "",
        f"A result of {c['agents']:,} agents x {c['horizon']} timesteps (N x T = {cells:,}) on `{c['map']}` built "
        "without solving (bench/synthetic_run.py: seeded walks), analysed as the loop analyses a solve of that size "
        "with the default settings (above `cp_max_agents` the CP rank search is left out: no rho, no CP factors; "
        "the exact conflicts, positions, success and Tucker are there), one iteration with one built-in planner "
        f"call per agent; stored through the repository in {c['store_seconds']} s (zlib level {STORED_LEVEL}). Load "
        f"average {c['load_average']} on {os.cpu_count()} cores when the reads were timed.",
        "",
        "| stored | MB as stored | MB as JSON text | B/NT stored | B/NT as text | ratio |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    rows = {"the iteration (its row and planner calls)": per_iteration, "the job row": stored["job"]}
    rows |= {f"`{key}`": sizes for key, sizes in stored["columns"].items() if sizes[TEXT] >= 100_000}
    for name, sizes in rows.items():
        lines.append(
            f"| {name} | {sizes[STORED] / MB:.2f} | {sizes[TEXT] / MB:.2f} | {sizes[STORED] / cells:.2f} | "
            f"{sizes[TEXT] / cells:.1f} | {sizes[TEXT] / sizes[STORED]:.1f} |"
        )
    lines += [
        "",
        "Reads of that job (best of 3, seconds): the repository's, against the same reads of the rows as migration "
        "0010 left them (JSON text; the conflicts picked out by SQLite's JSON functions; the job's JSON columns "
        "parsed with `json.loads`, without the ORM that read them then), after a downgrade in the same run:",
        "",
        "| read | compressed | JSON text | ratio |",
        "|---|---:|---:|---:|",
    ]
    for name, value in reads.items():
        lines.append(f"| `{name}` | {value:.3f} | {before[name]:.3f} | {value / max(before[name], 1e-6):.2f} |")
    lines += [
        "",
        "The largest values (the analyses and the final plans) at other zlib levels:",
        "",
        "| zlib level | MB stored | ratio to JSON text | seconds to compress | seconds to decompress to JSON text |",
        "|---:|---:|---:|---:|---:|",
    ]
    for level, (size, text, encode, decode) in c["levels"].items():
        marked = f"{level} (stored)" if int(level) == STORED_LEVEL else str(level)
        lines.append(f"| {marked} | {size / MB:.2f} | {text / size:.1f} | {encode:.2f} | {decode:.2f} |")
    documents = c["document"]
    lines += [
        "",
        "Documents:",
        "",
        "| document | MB | B/NT |",
        "|---|---:|---:|",
        f"| `solve --json` (plans as run-length strings above {COMPACT_PLANS_ABOVE:,} actions) | "
        f"{documents['default'] / MB:.1f} | {documents['default'] / cells:.2f} |",
        f"| `solve --json --detail full` | {documents['full'] / MB:.1f} | {documents['full'] / cells:.1f} |",
        f"| `GET /jobs/{{id}}` (final plans {job['plans_form']}: {job['final_plans_bytes'] / MB:.2f} MB, and "
        f"`links.plans` {job['links_plans'].replace('bench', '{id}')}) | {job['bytes'] / MB:.1f} | "
        f"{job['bytes'] / cells:.2f} |",
        f"| `GET /jobs/{{id}}/plans?format=actions` (all {c['agents']:,} agents: the default `limit`) | "
        f"{c['plans_actions_bytes'] / MB:.1f} | {c['plans_actions_bytes'] / cells:.1f} |",
        "",
        f"`solve --json` at {c['agents']:,} agents: {documents['default'] / MB:.1f} MB, "
        + ("within" if documents["default"] <= 50 * MB else "above")
        + " the goal of at most 50 MB.",
    ]
    return lines


def report(n: dict) -> str:
    d = n["detail"]
    detail_row = next(row for row in n["scale"] if row["agents"] == d["agents"])
    lines = [
        f"# Output size: {n['map']}, {', '.join(str(r['agents']) for r in n['scale'])} agents, "
        f"{n['iterations']} iterations",
        "",
        f"Written by `python bench/output_size.py --map {n['map']} --agents "
        f"{' '.join(str(r['agents']) for r in n['scale'])} --detail-agents {d['agents']} "
        f"--iterations {n['iterations']}"
        + (f" --crowd {n['crowd']['agents']} --crowd-horizon {n['crowd']['horizon']}" if "crowd" in n else " --crowd 0")
        + "` (loop alone, built-in planner, whole analysis, derived horizon T).",
        "",
        "## Stored per iteration",
        "",
        "Bytes of one stored iteration: its `iterations` row and its `planner_calls` rows, averaged over the "
        "iterations, per agent-timestep (B/NT), as stored (the columns that grow with N x T zlib-compressed, "
        "`app/service/compressed.py`) and as their JSON text (what the rows weighed before migration 0011); a solve "
        "by default, and one with `keep_cp_factors` (its CP factors, agents x R*, stored in `iterations.cp`). The "
        "analysis column and the two constraint columns are shown apart (stored / as text): the first grows with "
        "N x T, the constraints with the exact conflicts (each gives reservations on the agent met and on those "
        "next to the meeting), whose number per agent rises with the density of agents on the map.",
        "",
        "| agents N | T | N x T | exact conflicts per iteration | constraints in force after each | R* "
        "| MB per iteration | B/NT stored | B/NT as JSON text | ratio | analysis B/NT | constraints B/NT "
        "| with `keep_cp_factors`: MB | B/NT stored / as text |",
        "|---:|---:|---:|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in n["scale"]:
        stored, kept = row["stored"]["default"], row["stored"]["keep_cp_factors"]
        per_cell = row["cells"] * row["iterations"]
        columns = stored["columns"]
        analysis = [size / per_cell for size in columns["iterations.analysis"]]
        constraints = [
            (given + in_force) / per_cell
            for given, in_force in zip(columns["iterations.constraints"], columns["iterations.next_constraints"])
        ]
        size, text, kept_size, kept_text = (
            mean_iteration(s, which) for s in (stored, kept) for which in (STORED, TEXT)
        )
        listed = lambda values: ", ".join(f"{v:,}" for v in values)  # noqa: E731
        lines.append(
            f"| {row['agents']} | {row['horizon']} | {row['cells']:,} | {listed(row['exact_conflicts'])} | "
            f"{listed(row['constraints_in_force'])} | {listed(row['cp_rank'])} | {size / MB:.3f} | "
            f"{size / row['cells']:.1f} | {text / row['cells']:.0f} | {text / size:.1f} | "
            f"{analysis[STORED]:.1f} / {analysis[TEXT]:.0f} | {constraints[STORED]:.1f} / {constraints[TEXT]:.0f} | "
            f"{kept_size / MB:.3f} | {kept_size / row['cells']:.1f} / {kept_text / row['cells']:.0f} |"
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
        "Stored columns (SQLite, all iterations), MB, as stored / as JSON text:",
        "",
        "| column | default | `keep_cp_factors` |",
        "|---|---:|---:|",
    ]
    default, kept = (detail_row["stored"][key]["columns"] for key in ("default", "keep_cp_factors"))
    for key in default:
        lines.append(f"| `{key}` | {megabytes(default[key])} | {megabytes(kept[key])} |")
    if "crowd" in n:
        lines += crowd_report(n["crowd"])
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    if sys.argv[1:] == ["--report"]:  # the tables again from the JSON of the last run
        print(report(json.loads((ROOT / "docs" / "results" / "output_size.json").read_text())), end="")
    else:
        main()
