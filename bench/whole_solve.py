"""The whole solve at scale, as a user runs it: `tensor-coord solve FILE --json` with default settings, the
whole process (imports, planning, the iterations' analysis, repair, the document written), against the goal of
at most twice lacam3's first-solution time plus 2 s.

For each map the first ``--agents`` agents of its random-1 scenario are imported (``import-movingai``), then
solved ``--runs`` times; the first run warms the compiled searches' cache and is not counted. Per run: the
wall time of the process, its peak memory (the child's maximum resident set), the size of its output, the
`timings` it reports per stage, and when the plans were out (``plans_out``: the CP analysis of the final plans
follows them). The goal's anchor is lacam3's first-solution time on the same instance on this machine: given
with ``--lacam3-first MAP=SECONDS`` (default: the times measured for issue 20 at 1000 agents), printed as the
ratio of our wall time to the goal. A busy machine slows both sides: compare on an idle one.

Writes ``docs/results/whole_solve.json`` and ``docs/results/whole_solve.md``.

    python bench/whole_solve.py [--agents 1000] [--runs 2] [--maps random-64-64-10 ...] [--data DIR]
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
# lacam3 (Kei18/lacam3 at 1a269b7, Release) first solution at 1000 agents, random-1 scenarios, this machine
LACAM3_FIRST = {"random-64-64-10": 2.9, "warehouse-10-20-10-2-1": 3.7, "den312d": 4.4, "Berlin_1_256": 6.4}


def run_cli(*args: str, output: Path | None = None) -> tuple[float, int, int]:
    """``python -m app.cli ARGS``: (wall seconds, peak resident kB, exit code), stdout to ``output``."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    started = time.perf_counter()
    with open(output or os.devnull, "wb") as out:
        process = subprocess.Popen([sys.executable, "-m", "app.cli", *args], stdout=out, env=env, cwd=ROOT)
        _, status, usage = os.wait4(process.pid, 0)
    process.returncode = os.waitstatus_to_exitcode(status)
    return time.perf_counter() - started, usage.ru_maxrss, process.returncode


def measure(map_name: str, agents: int, runs: int, data: Path, work: Path) -> dict:
    instance = work / f"{map_name}-{agents}.json"
    _, _, code = run_cli(
        "import-movingai", str(data / f"{map_name}.map"), str(data / f"{map_name}-random-1.scen"),
        "--agents", str(agents), output=instance,
    )  # fmt: skip
    if code:
        return {"map": map_name, "error": f"import-movingai exited with {code}"}
    rows = []
    for k in range(runs):
        result = work / f"{map_name}-{agents}-result.json"
        wall, peak_kb, code = run_cli("solve", str(instance), "--json", output=result)
        if code:
            return {"map": map_name, "error": f"solve exited with {code}"}
        document = json.loads(result.read_text())
        repair = document["repair"] or {}
        rows.append(
            {
                "warm_up": k == 0,
                "wall": wall,
                "peak_mb": peak_kb / 1024,
                "json_mb": result.stat().st_size / 2**20,
                "timings": document["timings"],
                "conflict_free": document["conflict_free"],
                "success": document["success"],
                "sum_of_costs": document["sum_of_costs"],
                "repair": repair.get("method"),
                "analysis_status": document["analysis_status"],
            }
        )
        print(f"  {map_name} run {k + 1}: {wall:.1f} s, {peak_kb / 1024:.0f} MB, {rows[-1]['json_mb']:.1f} MB")
    counted = [r for r in rows if not r["warm_up"]] or rows
    best = min(counted, key=lambda r: r["wall"])
    first = LACAM3_FIRST.get(map_name)
    goal = 2 * first + 2 if first is not None else None
    return {"map": map_name, "agents": agents, "runs": rows, "best": best, "lacam3_first": first, "goal": goal}


def markdown(results: list[dict], agents: int, load: float) -> str:
    lines = [
        f"# The whole solve at {agents} agents",
        "",
        "Written by `python bench/whole_solve.py` (see its docstring): `tensor-coord solve FILE --json` with",
        f"default settings, the whole process, cache warm; the best counted run. Load average {load:.1f} on",
        f"{os.cpu_count()} cores when it ran ({datetime.now().strftime('%Y-%m-%d %H:%M')}).",
        "",
        "| map | wall | goal (2 x lacam3 first + 2 s) | wall / goal | plans out | plan | analyze | repair | "
        "final analysis (after the plans) | encode | peak memory | --json | result |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        if "error" in r:
            lines.append(f"| {r['map']} | {r['error']} |" + " |" * 11)
            continue
        b, t = r["best"], r["best"]["timings"]
        goal = f"{r['goal']:.1f} s" if r["goal"] else "n/a"
        ratio = f"{b['wall'] / r['goal']:.2f}" if r["goal"] else "n/a"
        state = "solved" if b["conflict_free"] and b["success"] else "not solved"
        lines.append(
            f"| {r['map']} | {b['wall']:.1f} s | {goal} | {ratio} | {t['plans_out']:.1f} s | {t['plan']:.1f} s | "
            f"{t['analyze']:.1f} s | {t['repair']:.1f} s | {t['final_analysis']:.1f} s | {t['encode']:.1f} s | "
            f"{b['peak_mb']:.0f} MB | {b['json_mb']:.1f} MB | {state} ({b['repair']}), SoC {b['sum_of_costs']} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--agents", type=int, default=1000)
    parser.add_argument("--runs", type=int, default=2, help="solves per map, the first a warm-up")
    parser.add_argument("--maps", nargs="+", default=list(LACAM3_FIRST))
    parser.add_argument("--data", type=Path, default=DATA, help="directory of the .map and -random-1.scen files")
    parser.add_argument("--lacam3-first", nargs="*", default=[], metavar="MAP=SECONDS")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "results")
    args = parser.parse_args()
    for item in args.lacam3_first:
        name, seconds = item.split("=", 1)
        LACAM3_FIRST[name] = float(seconds)
    with tempfile.TemporaryDirectory() as work:
        results = [measure(m, args.agents, args.runs, args.data, Path(work)) for m in args.maps]
    load = os.getloadavg()[0]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "whole_solve.json").write_text(json.dumps({"load_average": load, "results": results}, indent=2))
    text = markdown(results, args.agents, load)
    (args.out / "whole_solve.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
