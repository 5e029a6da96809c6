"""Peak memory and time of importing and simulating the benchmark's largest instances, each in its own process.

For each case: the import (``load_movingai``, the horizon derived), then the simulation of a wait-only joint
plan over that horizon (every agent, every step: the simulator's whole work). Reported per case: the grid, N,
T, N x T, seconds of each stage, and the process's peak resident memory after each (``ru_maxrss``), with the
interpreter's own at the start. Needs the benchmark files in ``../shared/data/movingai`` (``--data``).
Writes ``docs/results/memory.json`` and ``docs/results/memory.md``.

    python bench/memory.py [--data DIR]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

CASES = [
    ("orz900d", "orz900d-random-1", 1000),
    ("warehouse-20-40-10-2-2", "warehouse-20-40-10-2-2-uniform-10k", 10_000),
]


def _peak_mb() -> float:
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)


def measure(data: Path, map_name: str, scen_name: str, agents: int) -> dict:
    from app.core.instances import load_movingai
    from app.core.simulate import simulate

    start_mb = _peak_mb()
    started = time.perf_counter()
    instance = load_movingai(data / f"{map_name}.map", data / f"{scen_name}.scen", agents)
    loaded = time.perf_counter()
    load_mb = _peak_mb()
    result = simulate(instance, {a.id: ["wait"] * instance.horizon for a in instance.agents})
    simulated = time.perf_counter()
    return {
        "map": map_name,
        "scenario": scen_name,
        "grid": f"{instance.grid.width}x{instance.grid.height}",
        "agents": agents,
        "horizon": instance.horizon,
        "agent_steps": agents * instance.horizon,
        "import_seconds": round(loaded - started, 2),
        "simulate_seconds": round(simulated - loaded, 2),
        "peak_mb_at_start": start_mb,
        "peak_mb_after_import": load_mb,
        "peak_mb_after_simulation": _peak_mb(),
        "conflicts": result.total_conflicts,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "movingai")
    parser.add_argument("--case", type=int, help=argparse.SUPPRESS)  # one case, in a child process
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "results")
    args = parser.parse_args()
    if args.case is not None:
        print(json.dumps(measure(args.data, *CASES[args.case])))
        return
    if not args.data.is_dir():
        sys.exit(f"no benchmark data in {args.data} (give --data DIR)")
    rows = []
    for k in range(len(CASES)):
        child = [sys.executable, __file__, "--data", str(args.data), "--case", str(k)]
        rows.append(json.loads(subprocess.run(child, check=True, capture_output=True, text=True).stdout))
        print(rows[-1], flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "memory.json").write_text(json.dumps(rows, indent=2) + "\n")
    lines = [
        "# Importing and simulating the largest benchmark instances",
        "",
        "Written by `python bench/memory.py`: each case in its own process, a wait-only plan over the derived horizon.",
        "",
        "| map | scenario | grid | N | T | N x T | import s | simulate s | peak MB: start | after import "
        "| after simulation |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['map']} | {r['scenario']} | {r['grid']} | {r['agents']} | {r['horizon']} | {r['agent_steps']} | "
            f"{r['import_seconds']} | {r['simulate_seconds']} | {r['peak_mb_at_start']} | "
            f"{r['peak_mb_after_import']} | {r['peak_mb_after_simulation']} |"
        )
    (args.out / "memory.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
