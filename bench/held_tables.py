"""The refinement's held tables: dense arrays against hash tables, on the same neighbourhoods (issue 20, item 1).

For each map (1000 agents of its random-1 scenario): LaCAM's first solution, then the same ``--neighbourhoods``
groups of 8 agents (drawn with one seed) proposed on a dense table and on a hashed one
(:meth:`app.core.mapf.spacetime.HeldTable.propose`, one lane, nothing exchanged, so both do exactly the same
searches), timed apart; the proposals must be identical. Where dense arrays do not fit
(``MAX_DENSE_STATES``, e.g. brc202d) only the hashed table is timed. Reported per map: ncells, horizon,
milliseconds per neighbourhood on each and their ratio, and the tables' bytes.

    python bench/held_tables.py --data ../shared/data/movingai [--maps random-64-64-10,den312d,brc202d]
                                [--neighbourhoods 300] [--out FILE]

Writes ``docs/results/bench_held_tables.json`` and ``docs/results/bench_held_tables.md``.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

MAPS = ("random-64-64-10", "den312d", "brc202d")
AGENTS = 1000
SIZE = 8


def table_bytes(table) -> int:
    return sum(a.nbytes for a in (table.at, table.at_keys, table.moves, table.move_keys))


def measure(data: Path, map_name: str, neighbourhoods: int) -> dict:
    from app.core.grid import Task, grid_index
    from app.core.instances import load_movingai
    from app.core.mapf.lacam import LacamProblem, first_solution
    from app.core.mapf.neighbourhood_search import paths_from, stage_rows
    from app.core.mapf.repair import warm_up
    from app.core.mapf.spacetime import Fleet, FleetPlans, HeldTable, fits

    warm_up()
    instance = load_movingai(data / f"{map_name}.map", data / f"{map_name}-random-1.scen", AGENTS)
    found = first_solution(LacamProblem(instance), time.perf_counter() + 60.0, seed=0)
    index = grid_index(instance.grid)
    tasks = [Task.of(index, a) for a in instance.agents]
    horizon = found.steps
    paths = paths_from(found.cells, found.actions)
    plans = FleetPlans(
        found.cells.copy(),
        stage_rows(paths.actions),
        np.array(paths.costs, dtype=np.int64),
        np.array(paths.finish, dtype=np.int64),
    )
    fleet = Fleet(index, tasks)
    expansions = 4 * sum(index.free)
    rng = random.Random(0)
    orders = [np.array(rng.sample(range(len(tasks)), SIZE), dtype=np.int64) for _ in range(neighbourhoods)]
    kinds = (True, False) if fits(index, horizon, tasks) else (False,)
    row: dict = {"map": map_name, "ncells": index.ncells, "free": sum(index.free), "horizon": horizon}
    proposals = {}
    for dense in kinds:
        table = HeldTable(index, horizon, dense=dense)
        for cells in plans.cells:
            table.add(cells)
        table.propose(fleet, plans, orders[0], instance.horizon, expansions)  # the workspace's first allocation
        began = time.perf_counter()
        proposals[dense] = [table.propose(fleet, plans, o, instance.horizon, expansions) for o in orders]
        name = "dense" if dense else "hashed"
        row[f"{name}_ms_per_neighbourhood"] = round(1000 * (time.perf_counter() - began) / neighbourhoods, 3)
        row[f"{name}_table_mb"] = round(table_bytes(table) / 1e6, 1)
    if len(kinds) == 2:
        same = all(
            a.gain == b.gain and (a.gain < 0 or (a.cells == b.cells).all())
            for a, b in zip(proposals[True], proposals[False], strict=True)
        )
        row["same_proposals"] = same
        row["hashed_over_dense"] = round(row["hashed_ms_per_neighbourhood"] / row["dense_ms_per_neighbourhood"], 3)
    row["improving"] = sum(p.gain > 0 for p in proposals[False])
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "movingai")
    parser.add_argument("--maps", default=",".join(MAPS))
    parser.add_argument("--neighbourhoods", type=int, default=300)
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "bench_held_tables.json")
    args = parser.parse_args()
    rows = []
    for name in args.maps.split(","):
        rows.append(measure(args.data, name, args.neighbourhoods))
        print(json.dumps(rows[-1]), flush=True)
    args.out.write_text(json.dumps({"agents": AGENTS, "size": SIZE, "rows": rows}, indent=2) + "\n")
    lines = [
        f"# Held tables: dense arrays against hash tables ({AGENTS} agents, {args.neighbourhoods} neighbourhoods "
        f"of {SIZE})",
        "",
        "Written by `python bench/held_tables.py`. The same neighbourhoods of LaCAM's first solution proposed on",
        "each table (one lane, nothing exchanged); ms per neighbourhood; MB of the table's counts and keys.",
        "",
        "| map | cells | free | horizon | dense ms | hashed ms | hashed / dense | dense MB | hashed MB | same |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        cells = [r["map"], r["ncells"], r["free"], r["horizon"], r.get("dense_ms_per_neighbourhood", "-")]
        cells += [r["hashed_ms_per_neighbourhood"], r.get("hashed_over_dense", "-"), r.get("dense_table_mb", "-")]
        cells += [r["hashed_table_mb"], r.get("same_proposals", "-")]
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    args.out.with_suffix(".md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
