"""Speed and agreement of the tensor analysis, measured against baselines in the same run.

1. Rank search on the paper's five presets x seeds (independent shortest-path plans): our search against the
   paper's procedure with tensorly (``parafac`` for R = N, N+1, ... with init="random", n_iter_max=200, the
   same epsilon and seed). Prints the median speed ratio and how often the two R* agree. ALS is a local
   method and tensorly's R* moves with its seed, so the same baseline with another seed is run too: its
   agreement with itself is the noise floor of any comparison.
2. Scaling on 32x32 grids, T=100, N = 10, 25, 50, 100: time and R*; the baseline only within a time budget.
3. Exact conflicts for N=1000, T=1000: the simulator against a naive pairwise loop (same conflicts).
4. Peak memory of the occupancy contraction for N=256, T=1024 on a 256x256 grid (tracemalloc).

Writes docs/results/bench_analysis.json. ``--quick`` runs a smaller version in well under a minute.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # small dense algebra: threads only add noise on a 2-core machine

import argparse
import json
import random
import statistics
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import tensorly as tl  # noqa: E402
from tensorly.decomposition import parafac  # noqa: E402

from app.core.domain import Agent, Grid, Instance, JointPlan, parse_joint_plan  # noqa: E402
from app.core.instances import PRESET_SPECS, preset  # noqa: E402
from app.core.search import Task, grid_index, plan_path, shortest_length  # noqa: E402
from app.core.simulate import simulate  # noqa: E402
from app.core.tensor import cp_rank_search, occupancy_vertex_conflicts, soft_tensor  # noqa: E402

PAPER_RSTAR = {"easy": 8.8, "medium": 12.8, "hard": 16.2, "very-hard": 17.4, "complex": 11.8}
OUT = ROOT / "docs" / "results" / "bench_analysis.json"


# ---------------------------------------------------------------- plans


def independent_plans(instance: Instance) -> JointPlan:
    """Each agent's cheapest plan alone (space-time A* with no other agent)."""
    index = grid_index(instance.grid)
    rows = {}
    for agent in instance.agents:
        path = plan_path(index, Task.of(index, agent), instance.horizon)
        rows[agent.id] = path.actions if path is not None else ["wait"] * instance.horizon
    return parse_joint_plan(rows, instance)


def open_grid_instance(n: int, side: int, horizon: int, seed: int) -> Instance:
    """n agents with one pickup each on an empty side x side grid, every task doable alone within T."""
    rng = random.Random(f"scaling:{n}:{side}:{horizon}:{seed}")
    grid = Grid(width=side, height=side)
    index = grid_index(grid)
    cells = [(x, y) for x in range(side) for y in range(side)]
    starts = rng.sample(cells, n)
    agents = []
    for i, start in enumerate(starts):
        while True:
            pickup, goal = rng.sample(cells, 2)
            agent = Agent(id=f"r{i}", start=start, pickups=(pickup,), goal=goal)
            if shortest_length(index, Task.of(index, agent)) <= horizon:
                agents.append(agent)
                break
    return Instance(name=f"open-{side}-n{n}", grid=grid, horizon=horizon, agents=tuple(agents))


# ---------------------------------------------------------------- rank search


def baseline_rank(tensor: np.ndarray, n: int, epsilon: float, seed: int, budget: float = np.inf):
    """The paper's linear search with tensorly: (R*, seconds), R* None when the budget ran out."""
    start = time.perf_counter()
    norm = np.linalg.norm(tensor)
    rank = n
    while True:
        cp = parafac(tensor, rank, n_iter_max=200, init="random", random_state=seed)
        if np.linalg.norm(tensor - tl.cp_to_tensor(cp)) / norm <= epsilon:
            return rank, time.perf_counter() - start
        rank += 1
        if time.perf_counter() - start > budget:
            return None, time.perf_counter() - start


def ours_rank(tensor: np.ndarray, epsilon: float, seed: int):
    start = time.perf_counter()
    res = cp_rank_search(tensor, epsilon=epsilon, random_state=seed)
    return res, time.perf_counter() - start


def bench_presets(seeds: int, epsilon: float) -> dict:
    rows = []
    for name in PRESET_SPECS:
        for seed in range(seeds):
            inst = preset(name, seed)
            x = soft_tensor(independent_plans(inst).action_indices())
            n = len(inst.agents)
            res, t_ours = ours_rank(x, epsilon, seed)
            r_base, t_base = baseline_rank(x, n, epsilon, seed)
            r_base2, _ = baseline_rank(x, n, epsilon, seed + 1000)
            rows.append(dict(preset=name, seed=seed, n=n, ours=res.rank, ours_error=res.relative_error,
                             baseline=r_base, baseline_other_seed=r_base2, ours_s=t_ours, baseline_s=t_base,
                             ratio=t_base / t_ours, als_runs=res.n_als_runs))
            print(f"  {name:9s} seed {seed}: R* ours {res.rank:3d} (err {res.relative_error:.3f}) "
                  f"tensorly {r_base:3d} / other seed {r_base2:3d}   {t_ours * 1e3:7.1f} ms vs "
                  f"{t_base * 1e3:7.1f} ms  x{t_base / t_ours:5.1f}", flush=True)
    ours = np.array([r["ours"] for r in rows])
    base = np.array([r["baseline"] for r in rows])
    base2 = np.array([r["baseline_other_seed"] for r in rows])
    per_preset = {
        name: dict(
            paper=PAPER_RSTAR[name],
            ours=statistics.mean(r["ours"] for r in rows if r["preset"] == name),
            baseline=statistics.mean(r["baseline"] for r in rows if r["preset"] == name),
        )
        for name in PRESET_SPECS
    }
    return dict(
        cases=rows,
        per_preset_mean_rank=per_preset,
        median_speed_ratio=statistics.median(r["ratio"] for r in rows),
        same_rank=float(np.mean(ours == base)),
        within_one=float(np.mean(np.abs(ours - base) <= 1)),
        ours_lower=float(np.mean(ours < base)),
        ours_higher=float(np.mean(ours > base)),
        baseline_self_same=float(np.mean(base == base2)),
        baseline_self_within_one=float(np.mean(np.abs(base - base2) <= 1)),
        ours_vs_best_baseline_same=float(np.mean(ours == np.minimum(base, base2))),
        ours_vs_best_baseline_within_one=float(np.mean(np.abs(ours - np.minimum(base, base2)) <= 1)),
    )


def bench_scaling(sizes: list[int], epsilon: float, budget: float) -> list[dict]:
    rows = []
    for n in sizes:
        inst = open_grid_instance(n, 32, 100, 0)
        x = soft_tensor(independent_plans(inst).action_indices())
        res, t_ours = ours_rank(x, epsilon, 0)
        if n <= 25:
            r_base, t_base = baseline_rank(x, n, epsilon, 0, budget=budget)
        else:
            r_base, t_base = None, None  # the linear scan needs R* - N + 1 parafac runs: far beyond the budget
        row = dict(n=n, horizon=100, grid="32x32", rank=res.rank, rank_over_n=res.rank / n,
                   separable_bound=res.separable_bound, ours_s=t_ours, als_runs=res.n_als_runs,
                   baseline_rank=r_base, baseline_s=t_base,
                   ratio=(t_base / t_ours) if r_base is not None else None)
        rows.append(row)
        base_txt = (f"tensorly R* {r_base} in {t_base:.1f} s, x{t_base / t_ours:.1f}" if r_base is not None
                    else ("tensorly skipped" if t_base is None else f"tensorly over the {budget:.0f} s budget"))
        print(f"  N={n:4d}: R* {res.rank} ({res.rank / n:.2f} N, separable bound {res.separable_bound}) in "
              f"{t_ours:.2f} s; {base_txt}", flush=True)
    return rows


# ---------------------------------------------------------------- exact conflicts and occupancy


def random_walk_instance(n: int, side: int, horizon: int, seed: int) -> tuple[Instance, list[list[str]]]:
    rng = np.random.default_rng(seed)
    cells = rng.choice(side * side, size=n, replace=False)
    agents = tuple(Agent(id=f"r{i}", start=(int(c % side), int(c // side)), goal=(0, 0)) for i, c in enumerate(cells))
    inst = Instance(name="walk", grid=Grid(width=side, height=side), horizon=horizon, agents=agents)
    moves = ("move-N", "move-S", "move-E", "move-W", "wait")
    actions = rng.integers(0, len(moves), size=(n, horizon))
    return inst, [[moves[a] for a in row] for row in actions]


def naive_conflicts(positions: np.ndarray) -> set[tuple[int, int, int, str]]:
    """Every pair of agents compared over all times: O(N^2 T)."""
    n = positions.shape[0]
    out = set()
    for i in range(n):
        for j in range(i + 1, n):
            same = np.all(positions[i] == positions[j], axis=1)
            out.update((i, j, int(t), "vertex") for t in np.flatnonzero(same))
            cross = (np.all(positions[i, :-1] == positions[j, 1:], axis=1)
                     & np.all(positions[j, :-1] == positions[i, 1:], axis=1)
                     & np.any(positions[i, :-1] != positions[i, 1:], axis=1))
            out.update((i, j, int(t), "swap") for t in np.flatnonzero(cross))
    return out


def bench_conflicts(n: int, horizon: int, side: int) -> dict:
    inst, rows = random_walk_instance(n, side, horizon, 0)
    plan = parse_joint_plan({a.id: r for a, r in zip(inst.agents, rows)}, inst)
    start = time.perf_counter()
    sim = simulate(inst, plan)
    t_sim = time.perf_counter() - start
    start = time.perf_counter()
    naive = naive_conflicts(sim.positions_array())
    t_naive = time.perf_counter() - start  # the positions come from the simulator: only conflict finding is timed
    index = {aid: k for k, aid in enumerate(plan.agent_ids)}
    ours = {(index[c.agents[0]], index[c.agents[1]], c.t, c.kind) for c in sim.conflicts}
    row = dict(n=n, horizon=horizon, grid=f"{side}x{side}", simulate_s=t_sim, naive_pairwise_s=t_naive,
               ratio=t_naive / t_sim, conflicts=len(ours), same=ours == naive)
    print(f"  N={n}, T={horizon}, {side}x{side}: simulate (transition + conflicts) {t_sim:.2f} s, naive pairwise "
          f"conflict loop {t_naive:.2f} s, x{t_naive / t_sim:.1f}; {len(ours)} conflicts, identical: {ours == naive}",
          flush=True)
    return row


def bench_occupancy(n: int, horizon: int, side: int) -> dict:
    inst, rows = random_walk_instance(n, side, horizon, 1)
    sim = simulate(inst, parse_joint_plan({a.id: r for a, r in zip(inst.agents, rows)}, inst))
    positions = sim.positions_array()
    tracemalloc.start()
    start = time.perf_counter()
    found = occupancy_vertex_conflicts(positions, side, side)
    elapsed = time.perf_counter() - start
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    dense_mb = n * (horizon + 1) * side * side / 1e6  # what a dense boolean O would take
    row = dict(n=n, horizon=horizon, grid=f"{side}x{side}", peak_mb=peak / 1e6, seconds=elapsed,
               vertex_conflicts=len(found), simulator_vertex_conflicts=sim.vertex_conflicts,
               dense_occupancy_mb=dense_mb)
    print(f"  N={n}, T={horizon}, {side}x{side}: peak {peak / 1e6:.1f} MB (a dense boolean O: {dense_mb:,.0f} MB), "
          f"{elapsed:.2f} s, {len(found)} vertex conflicts (simulator {sim.vertex_conflicts})", flush=True)
    return row


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer seeds and sizes (well under a minute)")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    eps = 0.1
    started = time.perf_counter()
    print("Rank search on the presets (ours vs tensorly linear search):", flush=True)
    presets = bench_presets(2 if args.quick else 5, eps)
    print("Scaling, 32x32, T=100:", flush=True)
    scaling = bench_scaling([10, 25] if args.quick else [10, 25, 50, 100], eps, 15.0 if args.quick else 60.0)
    print("Exact conflicts:", flush=True)
    conflicts = bench_conflicts(300 if args.quick else 1000, 300 if args.quick else 1000, 64 if args.quick else 100)
    print("Occupancy memory:", flush=True)
    occupancy = bench_occupancy(256, 1024, 256)
    result = dict(quick=args.quick, epsilon=eps, presets=presets, scaling=scaling, conflicts=conflicts,
                  occupancy=occupancy, total_s=time.perf_counter() - started)
    print()
    print("summary")
    print(f"  presets: median speed ratio x{presets['median_speed_ratio']:.1f}; same R* as tensorly "
          f"{presets['same_rank']:.0%}, within 1 {presets['within_one']:.0%} (ours lower {presets['ours_lower']:.0%}, "
          f"higher {presets['ours_higher']:.0%}); tensorly vs itself with another seed: same "
          f"{presets['baseline_self_same']:.0%}, within 1 {presets['baseline_self_within_one']:.0%}; ours vs the "
          f"better of the two tensorly seeds: same {presets['ours_vs_best_baseline_same']:.0%}, within 1 "
          f"{presets['ours_vs_best_baseline_within_one']:.0%}")
    print("  mean R* per preset (paper / ours / tensorly): " + ", ".join(
        f"{k} {v['paper']} / {v['ours']:.1f} / {v['baseline']:.1f}" for k, v in presets["per_preset_mean_rank"].items()))
    print(f"  conflicts: x{conflicts['ratio']:.1f} vs naive pairwise, identical {conflicts['same']}")
    print(f"  occupancy peak {occupancy['peak_mb']:.1f} MB")
    print(f"  total {result['total_s']:.0f} s")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out.relative_to(ROOT) if args.out.is_relative_to(ROOT) else args.out}")
    return result


if __name__ == "__main__":
    main()
