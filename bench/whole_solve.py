"""The whole solve at scale, as a user runs it: `tensor-coord solve FILE --json` with default settings, the
whole process (imports, planning, the iterations' analysis, repair, the document written), against the goal of
at most twice lacam3's first-solution time plus 2 s.

For each map the first ``--agents`` agents of its random-1 scenario are imported (``import-movingai``), then
solved ``--runs`` times; the first run warms the compiled searches' cache and is not counted. Per run: the
wall time of the process, its peak memory (the child's maximum resident set), the size of its output, the
`timings` it reports per stage, and when the plans were out (``plans_out``: the process's seconds until it
printed the plans' line, before the analysis that follows them). The goal's anchor is lacam3's first-solution
time on the same instance on a quiet machine: given with ``--lacam3-first MAP=SECONDS`` (default: the times
measured for issue 20 at 1000 agents, load < 1), printed as the ratio of our wall time to the goal. A busy
machine slows both sides: the load average when each case started is in the table.

``--big 5000:65,10000:240`` also solves the first 5000 and all 10,000 agents of the uniform 10k scenario on
warehouse-20-40-10-2-2, one run each (the cache is warm by then): the goal is the plans out within the seconds
given, conflict-free with every agent at its goal, at a peak memory of at most 8 GB.

Writes ``docs/results/whole_solve.json`` and ``docs/results/whole_solve.md``.

    python bench/whole_solve.py [--agents 1000] [--runs 2] [--maps random-64-64-10 ...] [--data DIR]
                                [--big 5000:65,10000:240]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT.parent / "shared" / "data" / "movingai"
# lacam3 (Kei18/lacam3 at 1a269b7, Release) first solution at 1000 agents, random-1 scenarios, this machine quiet
LACAM3_FIRST = {
    "random-64-64-10": 3.7,
    "warehouse-10-20-10-2-1": 4.7,
    "den312d": 5.1,
    "Berlin_1_256": 7.2,
    "warehouse-20-40-10-2-1": 6.9,
}
BIG_MAP, BIG_SCEN = "warehouse-20-40-10-2-2", "warehouse-20-40-10-2-2-uniform-10k"
MAX_PEAK_MB = 8 * 1024


def run_cli(*args: str, output: Path | None = None) -> tuple[float, int, int, float | None]:
    """``python -m app.cli ARGS``: (wall seconds, peak resident kB, exit code, seconds until it printed the
    plans' line or None), stdout to ``output``."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    started = time.perf_counter()
    plans_out = None
    with open(output or os.devnull, "wb") as out:
        process = subprocess.Popen(
            [sys.executable, "-m", "app.cli", *args], stdout=out, stderr=subprocess.PIPE, env=env, cwd=ROOT, text=True
        )
        assert process.stderr is not None
        for line in process.stderr:
            if plans_out is None and line.startswith("plans:"):
                plans_out = time.perf_counter() - started
        _, status, usage = os.wait4(process.pid, 0)
    process.returncode = os.waitstatus_to_exitcode(status)
    return time.perf_counter() - started, usage.ru_maxrss, process.returncode, plans_out


def solve_rows(instance: Path, runs: int, work: Path) -> list[dict] | str:
    """``runs`` whole solves of ``instance`` (the first a warm-up): one row each, or why it failed."""
    rows = []
    for k in range(runs):
        result = work / f"{instance.stem}-result.json"
        load = os.getloadavg()[0]
        wall, peak_kb, code, plans_out = run_cli("solve", str(instance), "--json", output=result)
        if code not in (0, 3):  # 3: a result that falls short, still a document
            return f"solve exited with {code}"
        document = json.loads(result.read_text())
        repair = document["repair"] or {}
        rows.append(
            {
                "warm_up": k == 0 and runs > 1,
                "load_average": load,
                "wall": wall,
                "plans_out": plans_out,
                "peak_mb": peak_kb / 1024,
                "json_mb": result.stat().st_size / 2**20,
                "timings": document["timings"],
                "conflict_free": document["conflict_free"],
                "success": document["success"],
                "sum_of_costs": document["sum_of_costs"],
                "repair": repair.get("method"),
                "repair_message": repair.get("message"),
                "analysis_status": document["analysis_status"],
            }
        )
        print(f"  {instance.stem} run {k + 1}: {wall:.1f} s, plans out {plans_out}, {peak_kb / 1024:.0f} MB")
    return rows


def measure(map_name: str, agents: int, runs: int, data: Path, work: Path, scen: str | None = None) -> dict:
    instance = work / f"{map_name}-{agents}.json"
    scenario = data / f"{scen or map_name + '-random-1'}.scen"
    _, _, code, _ = run_cli(
        "import-movingai", str(data / f"{map_name}.map"), str(scenario), "--agents", str(agents), output=instance
    )
    if code:
        return {"map": map_name, "agents": agents, "error": f"import-movingai exited with {code}"}
    rows = solve_rows(instance, runs, work)
    if isinstance(rows, str):
        return {"map": map_name, "agents": agents, "error": rows}
    counted = [r for r in rows if not r["warm_up"]] or rows
    best = min(counted, key=lambda r: r["wall"])
    first = LACAM3_FIRST.get(map_name) if scen is None else None
    goal = 2 * first + 2 if first is not None else None
    return {"map": map_name, "agents": agents, "runs": rows, "best": best, "lacam3_first": first, "goal": goal}


def markdown(results: list[dict], big: list[dict], agents: int, load: float) -> str:
    lines = [
        f"# The whole solve at {agents} agents",
        "",
        "Written by `python bench/whole_solve.py` (see its docstring): `tensor-coord solve FILE --json` with",
        "default settings, the whole process, cache warm; the best counted run. The goal's anchor is lacam3's",
        "first solution on a quiet machine (load < 1); *load*: the machine's load average when the case started",
        f"({os.cpu_count()} cores, shared; {load:.1f} at the end, {datetime.now().strftime('%Y-%m-%d %H:%M')}).",
        "*plans out*: the process's seconds until it printed the plans' result (the CP analysis, when it runs,",
        "follows it).",
        "",
        "| map | load | wall | goal (2 x lacam3 first + 2 s) | wall / goal | plans out | plan | analyze | repair | "
        "final analysis | encode | peak memory | --json | result |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        if "error" in r:
            lines.append(f"| {r['map']} | {r['error']} |" + " |" * 12)
            continue
        lines.append(_row(r, f"{r['goal']:.1f} s" if r["goal"] else "n/a", r["goal"]))
    if big:
        lines += [
            "",
            f"## {BIG_MAP}, the uniform 10k scenario",
            "",
            "One run per agent count. Goal: the plans out within the seconds given, conflict-free with every agent",
            f"at its goal, peak memory at most {MAX_PEAK_MB // 1024} GB.",
            "",
            "| agents | load | wall | goal (plans out within) | met | plans out | plan | analyze | repair | "
            "final analysis | encode | peak memory | --json | result |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in big:
            if "error" in r:
                lines.append(f"| {r['agents']} | {r['error']} |" + " |" * 12)
                continue
            b = r["best"]
            met = (
                b["plans_out"] is not None
                and b["plans_out"] <= r["seconds"]
                and b["conflict_free"]
                and b["success"]
                and b["peak_mb"] <= MAX_PEAK_MB
            )
            lines.append(_row(r, f"{r['seconds']:.0f} s", None, met=met, name=str(r["agents"])))
    return "\n".join(lines) + "\n"


def _row(r: dict, goal: str, goal_seconds: float | None, met: bool | None = None, name: str | None = None) -> str:
    b, t = r["best"], r["best"]["timings"]
    check = f"{b['wall'] / goal_seconds:.2f}" if goal_seconds else ("yes" if met else "no")
    state = "solved" if b["conflict_free"] and b["success"] else "not solved"
    out = f"{b['plans_out']:.1f} s" if b["plans_out"] is not None else "n/a"
    return (
        f"| {name or r['map']} | {b['load_average']:.1f} | {b['wall']:.1f} s | {goal} | {check} | {out} | "
        f"{t['plan']:.1f} s | {t['analyze']:.1f} s | {t['repair']:.1f} s | {t['final_analysis']:.1f} s | "
        f"{t['encode']:.1f} s | {b['peak_mb']:.0f} MB | {b['json_mb']:.1f} MB | {state} ({b['repair']}), "
        f"SoC {b['sum_of_costs']}, analysis {b['analysis_status']} |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--agents", type=int, default=1000)
    parser.add_argument("--runs", type=int, default=2, help="solves per map, the first a warm-up")
    parser.add_argument("--maps", nargs="*", default=list(LACAM3_FIRST))
    parser.add_argument("--data", type=Path, default=DATA, help="directory of the .map and -random-1.scen files")
    parser.add_argument("--lacam3-first", nargs="*", default=[], metavar="MAP=SECONDS")
    parser.add_argument("--big", default="", help="AGENTS:SECONDS,... on the uniform 10k scenario, e.g. 5000:65")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "results")
    args = parser.parse_args()
    for item in args.lacam3_first:
        name, seconds = item.split("=", 1)
        LACAM3_FIRST[name] = float(seconds)
    with tempfile.TemporaryDirectory() as work:
        results = [measure(m, args.agents, args.runs, args.data, Path(work)) for m in args.maps]
        big = []
        for item in filter(None, args.big.split(",")):
            agents, seconds = item.split(":")
            case = measure(BIG_MAP, int(agents), 1, args.data, Path(work), scen=BIG_SCEN)
            big.append({**case, "seconds": float(seconds)})
    load = os.getloadavg()[0]
    args.out.mkdir(parents=True, exist_ok=True)
    document = {"load_average": load, "results": results, "big": big}
    (args.out / "whole_solve.json").write_text(json.dumps(document, indent=2))
    text = markdown(results, big, args.agents, load)
    (args.out / "whole_solve.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
