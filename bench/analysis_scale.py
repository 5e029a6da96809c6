"""The analysis of one joint plan at 100 to 1000 agents: warm against cold rank search, against the previous
implementation, and peak memory, all measured in the same run.

1. MovingAI plans: ``random-32-32-20`` (N = 100, 200, 400; its scenario has 409 rows) and
   ``warehouse-10-20-10-2-1`` (N = 100, 200, 400, 1000), the scenario's first N agents, horizon derived as
   by ``tensor-coord import-movingai``. Iteration 1 is every agent's shortest path alone; each later
   iteration delays (one wait first) the agents of every exact conflict of the iteration before: a loop
   whose plans change little between iterations. Every iteration is analysed three ways: the previous
   implementation (``analyze`` of commit ``PREVIOUS``, loaded from git; only while its dense N x N x T
   conflict scores stay under ``--previous-limit`` entries), the current one cold, and the current one warm
   (started from the previous iteration's analysis). Times are wall seconds of the whole ``analyze`` call
   (the default rank budget of 10 s applies); peak memory is tracemalloc's peak over one call, measured in a
   separate call.
2. R* agreement on the paper's presets: the refinement loop (built-in planner, noise 0.3, repair none) on
   every preset x seeds; every iteration after the first is searched cold and warm. Where they differ, the
   converged reference of bench/analysis.py (tensorly: the SVD start and 5 random starts, 2000 iterations
   each) decides; the cold search with another seed is the yardstick of how much ALS alone varies.

Writes docs/results/bench_analysis_scale.json and .md. ``--quick`` runs N = 100 and 200 and fewer seeds.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import asyncio
import importlib.util
import json
import subprocess
import sys
import tempfile
import time
import tracemalloc
from functools import partial
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from analysis import independent_plans, reference_rank  # noqa: E402  (bench/analysis.py)

from app.core.domain import Instance, JointPlan, parse_joint_plan
from app.core.instances import PRESET_SPECS, load_shipped_movingai, preset
from app.core.loop.refine import SolveConfig, solve
from app.core.simulate import action_indices, simulate
from app.core.tensor.analysis import analyze, warm_start_from
from app.core.tensor.encoding import soft_tensor
from app.core.tensor.rank_search import cp_rank_search

PREVIOUS = "bc3cb9a"  # the last commit before warm starts, budgets and sparse conflict scores
OUT = ROOT / "docs" / "results" / "bench_analysis_scale.json"
SIZES = {"random-32-32-20": [100, 200, 400], "warehouse-10-20-10-2-1": [100, 200, 400, 1000]}


# ---------------------------------------------------------------- the previous implementation


def previous_analyze():
    """``analyze`` as of commit PREVIOUS: its analysis.py and tensor.py from git, on today's domain and
    simulator (unchanged since, but for the agent limit)."""
    package = Path(tempfile.mkdtemp(prefix="previous_analysis_")) / "previous_core"
    package.mkdir()
    for name in ("analysis", "tensor"):
        text = subprocess.run(
            ["git", "-C", str(ROOT), "show", f"{PREVIOUS}:app/core/{name}.py"],
            check=True,
            capture_output=True,
            text=True,
        ).stdout
        (package / f"{name}.py").write_text(text)
    (package / "domain.py").write_text("from app.core.domain import *  # noqa\n")
    (package / "simulate.py").write_text(
        "from app.core.simulate import *  # noqa\n"
        "from app.core.simulate import SimulationResult\n"
        "if not hasattr(SimulationResult, 'positions_array'):  # renamed since: the positions array itself\n"
        "    SimulationResult.positions_array = lambda self: self.positions\n"
    )
    (package / "__init__.py").write_text("")
    spec = importlib.util.spec_from_file_location(
        "previous_core", package / "__init__.py", submodule_search_locations=[str(package)]
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules["previous_core"] = module
    spec.loader.exec_module(module)
    from previous_core.analysis import analyze as old

    return old


# ---------------------------------------------------------------- plan sequences


def delayed(instance: Instance, plan: JointPlan, agents: set[str]) -> JointPlan:
    """The same plans, with one wait first for ``agents`` (the last action dropped to keep the horizon)."""
    rows = {
        aid: (["wait"] + list(row[:-1]) if aid in agents else list(row))
        for aid, row in zip(plan.agent_ids, plan.actions)
    }
    return parse_joint_plan(rows, instance)


def plan_sequence(instance: Instance, iterations: int) -> list[JointPlan]:
    plans = [independent_plans(instance)]
    for _ in range(iterations - 1):
        conflicts = simulate(instance, plans[-1]).conflicts
        plans.append(delayed(instance, plans[-1], {a for c in conflicts for a in c.agents}))
    return plans


def timed(fn):
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def peak_mb(fn) -> float:
    tracemalloc.start()
    fn()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak / 1e6


def bench_movingai(map_name: str, n: int, iterations: int, old, previous_limit: float) -> dict:
    instance = load_shipped_movingai(map_name, n)
    plans = plan_sequence(instance, iterations)
    horizon = instance.horizon
    run_old = n * (n - 1) / 2 * horizon <= previous_limit
    rows, warm_start = [], None
    for k, plan in enumerate(plans, start=1):
        cold, t_cold = timed(partial(analyze, plan, instance))
        warm, t_warm = timed(partial(analyze, plan, instance, warm_start=warm_start))
        row = dict(
            iteration=k,
            changed_agents=0 if k == 1 else int(sum(a != b for a, b in zip(plan.actions, plans[k - 2].actions))),
            cold_s=t_cold,
            warm_s=t_warm,
            cold_rank=cold.cp_rank,
            warm_rank=warm.cp_rank,
            cold_exact=cold.cp_rank_exact,
            warm_exact=warm.cp_rank_exact,
            warm_started=warm.warm_started,
            exact_conflicts=len(cold.conflicts or []),
        )
        if run_old:
            previous, t_old = timed(partial(old, plan, instance))
            row.update(previous_s=t_old, previous_rank=previous.cp_rank)
        rows.append(row)
        warm_start = warm_start_from(warm)
        print(
            f"  {map_name} N={n} T={horizon} it {k}: cold {t_cold:.2f} s (R* {cold.cp_rank}"
            f"{'' if cold.cp_rank_exact else ', bound'}), warm {t_warm:.2f} s (R* {warm.cp_rank}"
            f"{'' if warm.cp_rank_exact else ', bound'})"
            + (f", previous {row['previous_s']:.2f} s (R* {row['previous_rank']})" if run_old else ""),
            flush=True,
        )
    last = plans[-1]
    memory = dict(
        cold_mb=peak_mb(lambda: analyze(last, instance)),
        warm_mb=peak_mb(lambda: analyze(last, instance, warm_start=warm_start)),
    )
    if run_old:
        memory["previous_mb"] = peak_mb(lambda: old(last, instance))
    later = rows[1:] or rows
    summary = dict(
        map=map_name,
        n=n,
        horizon=horizon,
        iterations=rows,
        memory=memory,
        previous_run=run_old,
        cold_s=float(np.mean([r["cold_s"] for r in rows])),
        warm_s=float(np.mean([r["warm_s"] for r in later])),
        warm_over_cold=float(np.mean([r["cold_s"] for r in later]) / np.mean([r["warm_s"] for r in later])),
        same_rank=all(r["cold_rank"] == r["warm_rank"] for r in rows),
        all_exact=all(r["cold_exact"] and r["warm_exact"] for r in rows),
    )
    if run_old:
        summary["previous_s"] = float(np.mean([r["previous_s"] for r in rows]))
        summary["previous_over_cold"] = summary["previous_s"] / summary["cold_s"]
        summary["previous_over_warm"] = float(np.mean([r["previous_s"] for r in later])) / summary["warm_s"]
        summary["same_rank_as_previous"] = all(r["previous_rank"] == r["cold_rank"] for r in rows)
    print(
        f"  -> warm x{summary['warm_over_cold']:.1f} faster than cold"
        + (f", x{summary['previous_over_warm']:.1f} faster than the previous implementation" if run_old else "")
        + f"; peak {memory['warm_mb']:.0f} MB warm, {memory['cold_mb']:.0f} MB cold"
        + (f", {memory['previous_mb']:.0f} MB previous" if run_old else ""),
        flush=True,
    )
    return summary


# ---------------------------------------------------------------- R* on loop sequences of the presets


def bench_presets(seeds: int) -> dict:
    cases = []
    for name in PRESET_SPECS:
        for seed in range(seeds):
            instance = preset(name, seed)
            result = asyncio.run(solve(instance, SolveConfig(max_iterations=6, repair="none", noise=0.3, seed=seed)))
            previous = None
            for record in result.iterations:
                x = soft_tensor(action_indices(parse_joint_plan(record.plans, instance)))
                cold = cp_rank_search(x, random_state=seed)
                if previous is not None:
                    warm = cp_rank_search(x, random_state=seed, warm_start=previous.warm_start())
                    other_seed = cp_rank_search(x, random_state=seed + 100).rank
                    ref = None
                    if warm.rank != cold.rank:
                        ref = reference_rank(x, x.shape[0], 0.1, seed, below=min(warm.rank, cold.rank) - 1)
                    cases.append(
                        dict(
                            preset=name,
                            seed=seed,
                            iteration=record.index,
                            cold=cold.rank,
                            warm=warm.rank,
                            other_seed=other_seed,
                            reference=ref,
                            cold_sweeps=cold.sweeps,
                            warm_sweeps=warm.sweeps,
                        )
                    )
                previous = cold
    differ = [c for c in cases if c["reference"] is not None]
    out = dict(
        cases=cases,
        n=len(cases),
        same=sum(c["cold"] == c["warm"] for c in cases),
        other_seed_same=sum(c["cold"] == c["other_seed"] for c in cases),
        differ=len(differ),
        reference_confirms_warm=sum(c["reference"] == c["warm"] for c in differ),
        reference_confirms_cold=sum(c["reference"] == c["cold"] for c in differ),
        reference_below_both=sum(c["reference"] < min(c["warm"], c["cold"]) for c in differ),
        sweeps_warm_over_cold=sum(c["warm_sweeps"] for c in cases) / max(1, sum(c["cold_sweeps"] for c in cases)),
    )
    print(
        f"  presets: warm = cold in {out['same']}/{out['n']} (cold with another seed = cold in "
        f"{out['other_seed_same']}/{out['n']}); where they differ the reference sides with warm "
        f"{out['reference_confirms_warm']}, cold {out['reference_confirms_cold']}, below both "
        f"{out['reference_below_both']}; warm uses {out['sweeps_warm_over_cold']:.2f}x the sweeps",
        flush=True,
    )
    return out


# ---------------------------------------------------------------- report


def summary_lines(result: dict) -> list[str]:
    lines = []
    for row in result["movingai"]:
        text = (
            f"{row['map']}, N={row['n']}, T={row['horizon']}: cold {row['cold_s']:.2f} s, warm "
            f"{row['warm_s']:.2f} s per iteration (warm x{row['warm_over_cold']:.1f})"
        )
        if row["previous_run"]:
            text += (
                f"; previous implementation {row['previous_s']:.2f} s (x{row['previous_over_warm']:.1f} "
                f"against warm, x{row['previous_over_cold']:.1f} against cold), same R*: "
                f"{row['same_rank_as_previous']}"
            )
        else:
            text += "; previous implementation not run (its dense N x N x T scores are over the limit)"
        text += (
            f"; peak memory {row['memory']['warm_mb']:.0f} MB warm, {row['memory']['cold_mb']:.0f} MB cold"
            + (f", {row['memory']['previous_mb']:.0f} MB previous" if "previous_mb" in row["memory"] else "")
            + f"; R* warm = cold: {row['same_rank']}; R* exact (no budget stop): {row['all_exact']}."
        )
        lines.append(text)
    p = result["presets"]
    lines.append(
        f"Presets, loop iterations after the first ({p['n']}): warm R* = cold R* in {p['same']}; cold with "
        f"another seed = cold in {p['other_seed_same']} (ALS alone varies as much). Where warm and cold "
        f"differ ({p['differ']}), the converged reference gives warm's R* in {p['reference_confirms_warm']}, "
        f"cold's in {p['reference_confirms_cold']}, below both in {p['reference_below_both']}. Warm uses "
        f"{p['sweeps_warm_over_cold']:.2f}x the ALS sweeps of cold."
    )
    lines.append(
        f"Load average {result['load_average_1min_before']} before, {result['load_average_1min_after']} "
        f"after, {result['cpus']} cpus; total {result['total_s']:.0f} s."
    )
    return lines


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="N = 100 and 200, 2 preset seeds")
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument(
        "--previous-limit",
        type=float,
        default=5e6,
        help="run the previous implementation while N(N-1)/2 x T is at most this",
    )
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    started, load_before = time.perf_counter(), os.getloadavg()
    print(f"load average {load_before[0]:.2f} on {os.cpu_count()} cpus", flush=True)
    old = previous_analyze()
    movingai = [
        bench_movingai(m, n, args.iterations, old, args.previous_limit)
        for m, sizes in SIZES.items()
        for n in sizes
        if not (args.quick and n > 200)
    ]
    presets = bench_presets(2 if args.quick else 4)
    result = dict(
        quick=args.quick,
        previous=PREVIOUS,
        movingai=movingai,
        presets=presets,
        load_average_1min_before=round(load_before[0], 2),
        load_average_1min_after=round(os.getloadavg()[0], 2),
        cpus=os.cpu_count(),
        total_s=time.perf_counter() - started,
    )
    lines = summary_lines(result)
    print("\nsummary\n" + "\n".join(f"  {line}" for line in lines))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    args.out.with_suffix(".md").write_text(
        "# Analysis at scale (written by `python bench/analysis_scale.py`)\n\n" + "".join(f"- {x}\n" for x in lines)
    )
    print(f"wrote {args.out} and its .md summary")
    return result


if __name__ == "__main__":
    main()
