"""Speed and agreement of the tensor analysis, measured against baselines in the same run.

1. Rank search on the paper's five presets x seeds (independent shortest-path plans): our search against the
   paper's procedure with tensorly: ``parafac`` for R = N, N+1, ... with n_iter_max=200, the same epsilon and
   seed, with tensorly's default start (init="svd", the baseline) and with init="random" (a second, weaker
   variant). ALS is a local method: a 200-iteration run can stop above epsilon at a rank where a longer run
   gets below it, so every R* here is an upper bound. Where our R* and the baseline's differ, a converged
   reference decides: tensorly from the SVD start plus 5 seeded random starts, 2000 iterations each, the best
   run per rank. Timings are the best of ``--repeats`` runs for every method alike.
2. Scaling on 32x32 grids, T=100, N = 10, 25, 50, 100: time and R*; the baseline runs within a time budget per
   N and reports the ranks it reached when the budget runs out.
3. Exact conflicts for N=1000, T=1000: the simulator's conflict finding against a naive pairwise loop on the
   same positions (a Python loop over the pairs i < j, each pair compared over all t with numpy), and the
   whole simulation (transition + conflicts) against the same loop.
4. Peak memory of the occupancy contraction for N=256, T=1024 on a 256x256 grid (tracemalloc).

Writes docs/results/bench_analysis.json with the load average seen. ``--quick`` runs a smaller version.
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
import warnings
from functools import partial
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import tensorly as tl
from tensorly.decomposition import parafac

from app.core.domain import Agent, Grid, Instance, JointPlan, parse_joint_plan
from app.core.grid import Task, grid_index
from app.core.instances import PRESET_SPECS, preset
from app.core.mapf.astar import plan_path, shortest_length
from app.core.simulate import action_indices, find_conflicts, simulate
from app.core.tensor.encoding import soft_tensor
from app.core.tensor.occupancy import occupancy_vertex_conflicts
from app.core.tensor.rank_search import cp_rank_search

warnings.filterwarnings("ignore", message="Trying to compute SVD with n_eigenvecs", category=UserWarning)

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


def relative_error(tensor: np.ndarray, cp) -> float:
    return float(np.linalg.norm(tensor - tl.cp_to_tensor(cp)) / np.linalg.norm(tensor))


def tensorly_reaches(tensor: np.ndarray, rank: int, epsilon: float, starts, n_iter: int, tol: float) -> bool:
    """Whether one of the tensorly ALS runs from ``starts`` ((init, seed) pairs) gets within epsilon."""
    for init, seed in starts:
        cp = parafac(tensor, rank, n_iter_max=n_iter, init=init, random_state=seed, tol=tol)
        if relative_error(tensor, cp) <= epsilon:
            return True
    return False


def baseline_rank(tensor: np.ndarray, n: int, epsilon: float, seed: int, init: str, budget: float = np.inf):
    """The paper's linear search with tensorly, one 200-iteration run per rank.

    Returns (R*, seconds, last rank tried); R* is None when the time budget ran out first.
    """
    start = time.perf_counter()
    rank = n
    while True:
        if tensorly_reaches(tensor, rank, epsilon, [(init, seed)], n_iter=200, tol=1e-8):
            return rank, time.perf_counter() - start, rank
        if time.perf_counter() - start > budget:
            return None, time.perf_counter() - start, rank
        rank += 1


REFERENCE_STARTS = 6  # the SVD start and 5 seeded random ones
REFERENCE_ITERATIONS = 2000


def reference_rank(tensor: np.ndarray, n: int, epsilon: float, seed: int, below: int) -> int:
    """R* of the converged reference: the best of 6 tensorly runs of 2000 iterations per rank.

    Searched from ``below`` (at least N): down while a rank succeeds, else up until one does.
    """
    starts = [("svd", seed)] + [("random", seed + 1000 * k) for k in range(1, REFERENCE_STARTS)]

    def ok(rank):
        return tensorly_reaches(tensor, rank, epsilon, starts, n_iter=REFERENCE_ITERATIONS, tol=1e-12)

    rank = max(n, below)
    if ok(rank):
        while rank > n and ok(rank - 1):
            rank -= 1
        return rank
    rank += 1
    while not ok(rank):
        rank += 1
    return rank


def best_time(fn, repeats: int):
    """(result of the last call, best wall time over ``repeats`` calls)."""
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return out, best


def bench_presets(seeds: int, epsilon: float, repeats: int, reference_all: bool) -> dict:
    rows = []
    cp_rank_search(soft_tensor(np.array([[0, 1, 2]])), epsilon=epsilon)  # warm-up: first-call costs
    for name in PRESET_SPECS:
        for seed in range(seeds):
            inst = preset(name, seed)
            x = soft_tensor(action_indices(independent_plans(inst)))
            n = len(inst.agents)
            res, t_ours = best_time(partial(cp_rank_search, x, epsilon=epsilon, random_state=seed), repeats)
            (r_svd, *_), t_svd = best_time(partial(baseline_rank, x, n, epsilon, seed, "svd"), repeats)
            (r_rand, *_), t_rand = best_time(partial(baseline_rank, x, n, epsilon, seed, "random"), repeats)
            r_ref = None
            if reference_all or res.rank != r_svd:
                r_ref = reference_rank(x, n, epsilon, seed, below=min(res.rank, r_svd) - 1)
            rows.append(
                dict(
                    preset=name,
                    seed=seed,
                    n=n,
                    ours=res.rank,
                    ours_error=res.relative_error,
                    baseline=r_svd,
                    baseline_random_init=r_rand,
                    reference=r_ref,
                    ours_s=t_ours,
                    baseline_s=t_svd,
                    baseline_random_init_s=t_rand,
                    ratio=t_svd / t_ours,
                    ratio_random_init=t_rand / t_ours,
                    als_runs=res.n_als_runs,
                )
            )
            ref_txt = f", converged reference {r_ref}" if r_ref is not None else ""
            print(
                f"  {name:9s} seed {seed}: R* ours {res.rank:3d} (err {res.relative_error:.3f}), tensorly svd "
                f"{r_svd:3d}, random init {r_rand:3d}{ref_txt}; {t_ours * 1e3:6.1f} ms vs {t_svd * 1e3:7.1f} ms "
                f"x{t_svd / t_ours:5.1f} (random init {t_rand * 1e3:7.1f} ms x{t_rand / t_ours:5.1f})",
                flush=True,
            )
    return summarize_presets(rows)


def summarize_presets(rows: list[dict]) -> dict:
    ours = np.array([r["ours"] for r in rows])
    base = np.array([r["baseline"] for r in rows])
    rand = np.array([r["baseline_random_init"] for r in rows])
    differ = [r for r in rows if r["reference"] is not None and r["ours"] != r["baseline"]]
    # where ours and the baseline differ, the converged reference says which one is the smaller true R*
    best_known = np.array([r["reference"] if r["reference"] is not None else r["ours"] for r in rows])
    per_preset = {
        name: dict(
            paper=PAPER_RSTAR[name],
            ours=statistics.mean(r["ours"] for r in rows if r["preset"] == name),
            baseline=statistics.mean(r["baseline"] for r in rows if r["preset"] == name),
            baseline_random_init=statistics.mean(r["baseline_random_init"] for r in rows if r["preset"] == name),
        )
        for name in PRESET_SPECS
        if any(r["preset"] == name for r in rows)
    }
    return dict(
        cases=rows,
        per_preset_mean_rank=per_preset,
        median_speed_ratio=statistics.median(r["ratio"] for r in rows),
        median_speed_ratio_random_init=statistics.median(r["ratio_random_init"] for r in rows),
        median_ours_ms=1e3 * statistics.median(r["ours_s"] for r in rows),
        median_baseline_ms=1e3 * statistics.median(r["baseline_s"] for r in rows),
        same_rank=float(np.mean(ours == base)),
        within_one=float(np.mean(np.abs(ours - base) <= 1)),
        ours_lower=float(np.mean(ours < base)),
        ours_higher=float(np.mean(ours > base)),
        same_rank_random_init=float(np.mean(ours == rand)),
        within_one_random_init=float(np.mean(np.abs(ours - rand) <= 1)),
        disagreements=len(differ),
        reference_confirms_ours=sum(r["reference"] == r["ours"] for r in differ),
        reference_confirms_baseline=sum(r["reference"] == r["baseline"] for r in differ),
        reference_below_both=sum(r["reference"] < min(r["ours"], r["baseline"]) for r in differ),
        ours_equals_best_known=float(np.mean(ours == best_known)),
        baseline_equals_best_known=float(np.mean(base == best_known)),
    )


def bench_scaling(sizes: list[int], epsilon: float, budget: float) -> list[dict]:
    rows = []
    for n in sizes:
        inst = open_grid_instance(n, 32, 100, 0)
        x = soft_tensor(action_indices(independent_plans(inst)))
        start = time.perf_counter()
        res = cp_rank_search(x, epsilon=epsilon, random_state=0)
        t_ours = time.perf_counter() - start
        r_base, t_base, reached = baseline_rank(x, n, epsilon, 0, "svd", budget=budget)
        row = dict(
            n=n,
            horizon=100,
            grid="32x32",
            rank=res.rank,
            rank_over_n=res.rank / n,
            separable_bound=res.separable_bound,
            ours_s=t_ours,
            als_runs=res.n_als_runs,
            baseline_rank=r_base,
            baseline_s=t_base,
            baseline_budget_s=budget,
            baseline_last_rank_tried=reached,
            ratio=(t_base / t_ours) if r_base is not None else None,
            ratio_at_least=None if r_base is not None else t_base / t_ours,
        )
        rows.append(row)
        if r_base is not None:
            base_txt = f"tensorly R* {r_base} in {t_base:.1f} s, x{t_base / t_ours:.1f}"
        else:
            base_txt = (
                f"tensorly did not finish within the {budget:.0f} s budget: ranks {n}..{reached} tried, "
                f"none within epsilon ({t_base:.0f} s; ratio at least x{t_base / t_ours:.0f})"
            )
        print(
            f"  N={n:4d}: R* {res.rank} ({res.rank / n:.2f} N, separable bound {res.separable_bound}) in "
            f"{t_ours:.2f} s; {base_txt}",
            flush=True,
        )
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
            cross = (
                np.all(positions[i, :-1] == positions[j, 1:], axis=1)
                & np.all(positions[j, :-1] == positions[i, 1:], axis=1)
                & np.any(positions[i, :-1] != positions[i, 1:], axis=1)
            )
            out.update((i, j, int(t), "swap") for t in np.flatnonzero(cross))
    return out


def bench_conflicts(n: int, horizon: int, side: int, repeats: int) -> dict:
    inst, rows = random_walk_instance(n, side, horizon, 0)
    plan = parse_joint_plan({a.id: r for a, r in zip(inst.agents, rows)}, inst)
    sims, sim_times = zip(*(timed(simulate, inst, plan) for _ in range(repeats)))
    positions = sims[0].positions
    found, find_times = zip(*(timed(find_conflicts, positions, inst.agent_ids) for _ in range(repeats)))
    naive, t_naive = timed(naive_conflicts, positions)  # the same positions: conflict finding against itself
    t_sim, t_find = statistics.median(sim_times), statistics.median(find_times)
    index = {aid: k for k, aid in enumerate(plan.agent_ids)}
    ours = {(index[c.agents[0]], index[c.agents[1]], c.t, c.kind) for c in found[0]}
    same = ours == naive and list(found[0]) == list(sims[0].conflicts)
    row = dict(
        n=n,
        horizon=horizon,
        grid=f"{side}x{side}",
        naive_loop="Python loop over pairs i < j, numpy over t",
        find_conflicts_s=t_find,
        simulate_s=t_sim,
        naive_pairwise_s=t_naive,
        ratio=t_naive / t_find,
        ratio_whole_simulate=t_naive / t_sim,
        conflicts=len(ours),
        same=same,
    )
    print(
        f"  N={n}, T={horizon}, {side}x{side}: naive pairwise loop (Python over pairs, numpy over t) "
        f"{t_naive:.2f} s; find_conflicts {t_find:.3f} s, x{t_naive / t_find:.0f}; whole simulate (parse, "
        f"transition, conflicts, success, costs) {t_sim:.3f} s, x{t_naive / t_sim:.0f}; {len(ours)} conflicts, "
        f"identical: {same}",
        flush=True,
    )
    return row


def timed(fn, *args):
    start = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - start


def bench_occupancy(n: int, horizon: int, side: int) -> dict:
    inst, rows = random_walk_instance(n, side, horizon, 1)
    sim = simulate(inst, parse_joint_plan({a.id: r for a, r in zip(inst.agents, rows)}, inst))
    positions = sim.positions
    tracemalloc.start()
    start = time.perf_counter()
    found = occupancy_vertex_conflicts(positions, side, side)
    elapsed = time.perf_counter() - start
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    dense_mb = n * (horizon + 1) * side * side / 1e6  # what a dense boolean O would take
    row = dict(
        n=n,
        horizon=horizon,
        grid=f"{side}x{side}",
        peak_mb=peak / 1e6,
        seconds=elapsed,
        vertex_conflicts=len(found),
        simulator_vertex_conflicts=sim.vertex_conflicts,
        dense_occupancy_mb=dense_mb,
    )
    print(
        f"  N={n}, T={horizon}, {side}x{side}: peak {peak / 1e6:.1f} MB (a dense boolean O: {dense_mb:,.0f} MB), "
        f"{elapsed:.2f} s, {len(found)} vertex conflicts (simulator {sim.vertex_conflicts})",
        flush=True,
    )
    return row


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer seeds and sizes")
    ap.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="timings are the best (rank search) or median (conflicts) of this many runs",
    )
    ap.add_argument("--budget", type=float, default=120.0, help="seconds the baseline gets per scaling size")
    ap.add_argument(
        "--reference-all",
        action="store_true",
        help="run the converged reference on every preset case, not only where ours and the baseline differ",
    )
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    eps = 0.1
    started = time.perf_counter()
    load_before = os.getloadavg()
    print(f"load average {load_before[0]:.2f} on {os.cpu_count()} cpus", flush=True)
    print("Rank search on the presets (ours vs the paper's linear search with tensorly):", flush=True)
    presets = bench_presets(2 if args.quick else 5, eps, 1 if args.quick else args.repeats, args.reference_all)
    print("Scaling, 32x32, T=100:", flush=True)
    scaling = bench_scaling([10, 25] if args.quick else [10, 25, 50, 100], eps, 15.0 if args.quick else args.budget)
    print("Exact conflicts:", flush=True)
    conflicts = bench_conflicts(
        300 if args.quick else 1000, 300 if args.quick else 1000, 64 if args.quick else 100, args.repeats
    )
    print("Occupancy memory:", flush=True)
    occupancy = bench_occupancy(256, 1024, 256)
    result = dict(
        quick=args.quick,
        epsilon=eps,
        reference_all=args.reference_all,
        load_average_1min_before=round(load_before[0], 2),
        load_average_1min_after=round(os.getloadavg()[0], 2),
        cpus=os.cpu_count(),
        baseline="tensorly parafac, init='svd' (its default), n_iter_max=200, R = N, N+1, ...",
        reference=f"tensorly parafac, best of the SVD start and {REFERENCE_STARTS - 1} seeded random "
        f"starts, {REFERENCE_ITERATIONS} iterations each, run where ours and the baseline differ",
        presets=presets,
        scaling=scaling,
        conflicts=conflicts,
        occupancy=occupancy,
        total_s=time.perf_counter() - started,
    )
    lines = summary_lines(result)
    print("\nsummary\n" + "\n".join(f"  {line}" for line in lines))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    text = "# Analysis benchmark (written by `python bench/analysis.py`)\n\n" + "".join(f"- {line}\n" for line in lines)
    args.out.with_suffix(".md").write_text(text)
    print(f"wrote {args.out} and its .md summary")
    return result


def summary_lines(result: dict) -> list[str]:
    p, c = result["presets"], result["conflicts"]
    scope = "every case" if result["reference_all"] else "the cases where ours and the baseline differ"
    lines = [
        f"Presets x seeds ({len(p['cases'])} cases): median speed ratio x{p['median_speed_ratio']:.1f} against the "
        f"baseline (tensorly init='svd', 200 iterations, linear search from N; {p['median_ours_ms']:.1f} ms vs "
        f"{p['median_baseline_ms']:.0f} ms), x{p['median_speed_ratio_random_init']:.1f} against the init='random' "
        f"variant.",
        f"Same R* as the baseline in {p['same_rank']:.0%}, within 1 in {p['within_one']:.0%} (ours lower "
        f"{p['ours_lower']:.0%}, higher {p['ours_higher']:.0%}); same as the init='random' variant in "
        f"{p['same_rank_random_init']:.0%}, within 1 in {p['within_one_random_init']:.0%}.",
        f"Every R* here is an upper bound (ALS is a local method). The converged reference (tensorly, the SVD start "
        f"and {REFERENCE_STARTS - 1} random starts, {REFERENCE_ITERATIONS} iterations each) ran on {scope}: "
        f"{p['disagreements']} disagreements; the reference reaches epsilon at ours in "
        f"{p['reference_confirms_ours']}, at the baseline's in {p['reference_confirms_baseline']}, below both in "
        f"{p['reference_below_both']}.",
    ]
    if result["reference_all"]:
        lines.append(
            f"R* equal to the converged reference's: ours {p['ours_equals_best_known']:.0%}, baseline "
            f"{p['baseline_equals_best_known']:.0%}."
        )
    lines.append(
        "Mean R* per preset (paper / ours / baseline / init='random'): "
        + ", ".join(
            f"{k} {v['paper']} / {v['ours']:.1f} / {v['baseline']:.1f} / {v['baseline_random_init']:.1f}"
            for k, v in p["per_preset_mean_rank"].items()
        )
        + "."
    )
    for row in result["scaling"]:
        ratio = (
            f"baseline R* {row['baseline_rank']} in {row['baseline_s']:.1f} s, x{row['ratio']:.0f}"
            if row["ratio"] is not None
            else f"baseline did not finish within {row['baseline_budget_s']:.0f} s (ranks {row['n']}.."
            f"{row['baseline_last_rank_tried']} tried; x{row['ratio_at_least']:.0f} or more)"
        )
        lines.append(f"Scaling 32x32, T=100, N={row['n']}: R* {row['rank']} in {row['ours_s']:.2f} s; {ratio}.")
    lines.append(
        f"Exact conflicts N={c['n']}, T={c['horizon']}: find_conflicts {c['find_conflicts_s']:.3f} s, "
        f"x{c['ratio']:.0f} against the naive pairwise loop ({c['naive_loop']}, {c['naive_pairwise_s']:.1f} s) "
        f"on the same positions; the whole simulate {c['simulate_s']:.3f} s, x{c['ratio_whole_simulate']:.0f}; "
        f"identical conflicts: {c['same']}."
    )
    lines.append(f"Occupancy N=256, T=1024, 256x256: peak {result['occupancy']['peak_mb']:.1f} MB.")
    lines.append(
        f"Load average {result['load_average_1min_before']} before, {result['load_average_1min_after']} "
        f"after, {result['cpus']} cpus; total {result['total_s']:.0f} s."
    )
    return lines


if __name__ == "__main__":
    main()
