"""How long each test tier takes: runs ``pytest -m <tier>`` once per tier, one after another, in child processes.

The tiers are markers (see tests/conftest.py): ``unit`` and ``service`` are what a plain ``pytest`` runs,
``postgres``, ``browser`` and ``slow`` the rest of what ``.ci/run`` runs. Their sum is the whole suite. Prints a
table and writes ``docs/results/test_tiers.md`` and ``docs/results/test_tiers.json``, with the load average, since
the wall time depends on what else the machine runs.

    python bench/test_tiers.py [--tier unit --tier service ...]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TIERS = {  # tier -> the marker expression that selects it, each test in exactly one
    "unit": "unit and not slow",
    "service": "service and not postgres and not browser and not slow",
    "postgres": "postgres and not browser and not slow",
    "browser": "browser and not slow",
    "slow": "slow",
}
_COUNTS = re.compile(r"(\d+) (passed|failed|skipped|errors?|deselected)")


def run_tier(name: str) -> dict:
    command = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-m", TIERS[name]]
    started = time.perf_counter()
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True)
    seconds = time.perf_counter() - started
    summary = done.stdout.strip().splitlines()[-1] if done.stdout.strip() else done.stderr.strip()[-300:]
    counts = {kind.rstrip("s") if kind.startswith("error") else kind: int(n) for n, kind in _COUNTS.findall(summary)}
    return {
        "tier": name,
        "markers": TIERS[name],
        "seconds": round(seconds, 1),
        "exit_code": done.returncode,
        "counts": counts,
        "summary": summary,
        "load_average_after": round(os.getloadavg()[0], 2),
    }


def render(document: dict) -> str:
    lines = [
        "# Test tiers: wall time of each",
        "",
        "Written by `python bench/test_tiers.py`: each tier in its own `pytest -m` run, one after another, on",
        f"{document['cpus']} CPUs (load average {document['load_average_before']} before the first run; the",
        "machine was shared, so these are upper bounds for a quiet one). The compiled searches' cache was warm.",
        "",
        "| tier | markers | tests passed | failed | skipped | wall s | load after |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in document["rows"]:
        c = row["counts"]
        lines.append(
            f"| {row['tier']} | `{row['markers']}` | {c.get('passed', 0)} | {c.get('failed', 0) + c.get('error', 0)} | "
            f"{c.get('skipped', 0)} | {row['seconds']} | {row['load_average_after']} |"
        )
    fast = sum(r["seconds"] for r in document["rows"] if r["tier"] in ("unit", "service"))
    lines += [
        "",
        f"A plain `pytest` (unit and service): {fast:.0f} s. Every tier (`pytest -m ''`, as `.ci/run`): "
        f"{document['total_seconds']:.0f} s.",
        "",
    ]
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tier", action="append", choices=list(TIERS), help="the tiers to run (default: all)")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "results")
    args = parser.parse_args()
    document = {
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
        "load_average_before": round(os.getloadavg()[0], 2),
        "rows": [],
    }
    for name in args.tier or list(TIERS):
        row = run_tier(name)
        document["rows"].append(row)
        print(f"{name:>9}: {row['seconds']:7.1f} s  {row['summary']}", flush=True)
    document["total_seconds"] = round(sum(r["seconds"] for r in document["rows"]), 1)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "test_tiers.json").write_text(json.dumps(document, indent=2) + "\n")
    (args.out / "test_tiers.md").write_text(render(document))
    print(f"wrote {args.out / 'test_tiers.md'}")
    return 0 if all(r["exit_code"] in (0, 5) for r in document["rows"]) else 1


if __name__ == "__main__":
    raise SystemExit(main())
