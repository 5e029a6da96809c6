"""The paper's experiments reproduced: Table 1, a Figure 4 analogue and the residual detector study.

``tensor-coord bench paper`` runs the five configurations x seeds x methods and writes ``docs/results/``:
``table1.md`` (our numbers beside the paper's), ``figure4.html`` (plots), ``detector.md`` (the residual
detector's precision, recall and ROC AUC against the exact conflicts) and ``paper_results.json`` (everything).

Methods run with ``repair: none`` so that the numbers are the planners' own; CBS repair is measured apart.
"""

from __future__ import annotations

import asyncio
import json
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np

from app.core.instances import preset
from app.core.loop.refine import solve
from app.core.models import SolveConfig, SolveResult
from app.core.tensor.analysis import precision_recall, roc_auc

METHODS = ("tensor_coord", "independent", "round_robin", "joint")
METHOD_LABELS = {
    "tensor_coord": "Tensor-Coord",
    "independent": "B1 independent",
    "round_robin": "B2 round-robin",
    "joint": "B3 joint",
}
METHOD_COLORS = {"tensor_coord": "#d62728", "independent": "#7f7f7f", "round_robin": "#1f77b4", "joint": "#2ca02c"}
CONFIGURATIONS = ("easy", "medium", "hard", "very-hard", "complex")
# The built-in planner obeys every constraint; this much noise (a seeded chance per call to ignore the
# constraints and break ties at random) stands in for an imperfect LLM.
DEFAULT_NOISE = 0.3

# The paper's Table 1 (Tensor-Coord rows), for comparison only.
PAPER_TABLE1 = {
    "easy": {"n": 2, "cp_rank": 8.8, "conflicts": 0.0, "cc": 3.40, "success": 1.00},
    "medium": {"n": 3, "cp_rank": 12.8, "conflicts": 0.6, "cc": 3.27, "success": 0.80},
    "hard": {"n": 4, "cp_rank": 16.2, "conflicts": 2.4, "cc": 3.05, "success": 0.60},
    "very-hard": {"n": 5, "cp_rank": 17.4, "conflicts": 10.4, "cc": 2.48, "success": 0.20},
    "complex": {"n": 3, "cp_rank": 11.8, "conflicts": 2.2, "cc": 2.93, "success": 0.60},
}


def run_paper_experiments(
    *,
    planner: str = "builtin",
    seeds: int = 5,
    noise: float | None = None,
    out_dir: Path = Path("docs/results"),
    log=print,
    profile: str | None = None,
) -> dict[str, Any]:
    """The paper's table and Figure 4 over ``seeds`` seeds, written under ``out_dir``. With an LLM ``profile``
    (:mod:`app.llm.profiles`), the planner is that profile's and the files go to ``out_dir/profile-NAME``."""
    from app.llm.planner import solve_with_planner
    from app.llm.profiles import check_solve_profile

    if profile is not None:
        planner = check_solve_profile(planner, profile)
        out_dir = out_dir / f"profile-{profile}"
    noise = DEFAULT_NOISE if noise is None else noise
    runs = []
    started = time.perf_counter()
    for name in CONFIGURATIONS:
        for seed in range(seeds):
            instance = preset(name, seed)
            for method in METHODS:
                config = SolveConfig(
                    planner=planner,
                    method=method,
                    repair="none",
                    seed=seed,
                    noise=noise if planner == "builtin" else 0.0,
                    llm={"profile": profile},
                )
                result = asyncio.run(solve_with_planner(instance, config))
                runs.append(_run_summary(name, seed, method, result))
                log(
                    f"{name:<9} seed {seed} {method:<12} conflicts {runs[-1]['final_conflicts']:>3} "
                    f"(first {runs[-1]['initial_conflicts']:>3}) iterations {runs[-1]['iterations']}"
                )
    table = _table(runs)
    detector = _detector_study(runs)
    report = {
        "planner": planner,
        "profile": profile,
        "noise": noise if planner == "builtin" else None,
        "seeds": seeds,
        "seconds": round(time.perf_counter() - started, 1),
        "table": table,
        "detector": detector,
        "paper_table1": PAPER_TABLE1,
        "runs": [{k: v for k, v in r.items() if k != "scores"} for r in runs],
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "paper_results.json").write_text(json.dumps(report, indent=1))
    (out_dir / "table1.md").write_text(_table_markdown(report))
    (out_dir / "detector.md").write_text(_detector_markdown(report))
    _write_figure4(report, out_dir / "figure4.html")
    log(f"wrote {out_dir}/table1.md, detector.md, figure4.html, paper_results.json")
    return report


# ---------------------------------------------------------------- one run


def _run_summary(name: str, seed: int, method: str, result: SolveResult) -> dict[str, Any]:
    first, best = result.iterations[0], result.iterations[result.best_iteration - 1]
    return {
        "configuration": name,
        "seed": seed,
        "method": method,
        "n_agents": len(first.plans),
        "iterations": len(result.iterations),
        "initial_conflicts": first.n_conflicts,
        "final_conflicts": best.n_conflicts,
        "final_vertex_conflicts": best.n_vertex,
        "conflict_free": best.n_conflicts == 0,
        "task_success": all(best.success.values()),
        "joint_success": best.n_conflicts == 0 and all(best.success.values()),
        "cp_rank": best.analysis.cp_rank,
        "cc": best.analysis.cc,
        "conflicts_per_iteration": [r.n_conflicts for r in result.iterations],
        "scores": [_pair_scores(r) for r in result.iterations],
    }


def _pair_scores(record) -> tuple[list[float], list[int], list[int]]:
    """CS(i,j,t) for every pair and step, with labels: exact vertex conflict, and any exact conflict.

    Column t - 1 of ``rho`` is the tensor's timestep t; a conflict labels its ``action_timestep``.
    """
    ids = list(record.plans)
    index = {a: k for k, a in enumerate(ids)}
    rho = np.asarray(record.analysis.rho, dtype=float)
    n, steps = rho.shape
    vertex = np.zeros((n, n, steps), dtype=bool)
    anything = np.zeros((n, n, steps), dtype=bool)
    for c in record.conflicts:
        i, j = sorted((index[c.agents[0]], index[c.agents[1]]))
        t = c.action_timestep - 1
        if 0 <= t < steps:
            anything[i, j, t] = True
            if c.kind == "vertex":
                vertex[i, j, t] = True
    iu, ju = np.triu_indices(n, k=1)
    cs = (rho[iu] * rho[ju]).ravel()
    return cs.tolist(), vertex[iu, ju].ravel().astype(int).tolist(), anything[iu, ju].ravel().astype(int).tolist()


# ---------------------------------------------------------------- aggregation


def _mean(values) -> float:
    values = list(values)
    return float(statistics.fmean(values)) if values else float("nan")


def _table(runs: list[dict]) -> list[dict[str, Any]]:
    rows = []
    for name in CONFIGURATIONS:
        independent = {r["seed"]: r for r in runs if r["configuration"] == name and r["method"] == "independent"}
        for method in METHODS:
            group = [r for r in runs if r["configuration"] == name and r["method"] == method]
            if not group:
                continue
            base = sum(independent[r["seed"]]["final_conflicts"] for r in group)
            left = sum(r["final_conflicts"] for r in group)
            rows.append(
                {
                    "configuration": name,
                    "method": method,
                    "n_agents": group[0]["n_agents"],
                    "runs": len(group),
                    "cp_rank": _mean(r["cp_rank"] for r in group),
                    "conflicts": _mean(r["final_conflicts"] for r in group),
                    "vertex_conflicts": _mean(r["final_vertex_conflicts"] for r in group),
                    "cc": _mean(r["cc"] for r in group),
                    "conflict_free_rate": _mean(r["conflict_free"] for r in group),
                    "task_success_rate": _mean(r["task_success"] for r in group),
                    "joint_success_rate": _mean(r["joint_success"] for r in group),
                    "iterations": _mean(r["iterations"] for r in group),
                    # conflict reduction against B1's plans for the same instances
                    "conflict_reduction_rate": (1 - left / base) if base else None,
                }
            )
    return rows


def _detector_study(runs: list[dict], tau: float = 0.15) -> dict[str, Any]:
    out = {"tau": tau, "by_configuration": {}}
    for name in (*CONFIGURATIONS, "all"):
        scores, vertex, anything = [], [], []
        for r in runs:
            if name in ("all", r["configuration"]):
                for s, v, a in r["scores"]:
                    scores += s
                    vertex += v
                    anything += a
        flagged = np.asarray(scores) > tau
        out["by_configuration"][name] = {
            "pairs_x_steps": len(scores),
            "vertex_collisions": int(sum(vertex)),
            "all_conflicts": int(sum(anything)),
            **_precision_recall(flagged, np.asarray(anything, dtype=bool)),
            "roc_auc_vertex": roc_auc(scores, vertex),
            "roc_auc_all": roc_auc(scores, anything),
        }
    return out


def _precision_recall(flagged: np.ndarray, truth: np.ndarray) -> dict[str, Any]:
    tp = int((flagged & truth).sum())
    precision, recall = precision_recall(tp, int(flagged.sum()), int(truth.sum()))
    return {"flagged": int(flagged.sum()), "true_positives": tp, "precision": precision, "recall": recall}


# ---------------------------------------------------------------- writing


def _fmt(value, digits=2, percent=False) -> str:
    if value is None or (isinstance(value, float) and np.isnan(value)):
        return "n/a"
    return f"{value * 100:.0f}%" if percent else f"{value:.{digits}f}"


def _profile_option(report: dict) -> str:
    return f" --profile {report['profile']}" if report.get("profile") else ""


def _table_markdown(report: dict) -> str:
    noise = f", noise {report['noise']}" if report["noise"] is not None else ""
    lines = [
        "# Table 1 reproduced",
        "",
        f"Written by `tensor-coord bench paper --seeds {report['seeds']}{_profile_option(report)}` "
        f"(planner `{report['planner']}`{noise}; "
        f"{report['seconds']} s). Means over seeds; conflicts are exact (vertex + swap) conflicts of the best "
        "joint plan before any repair; conflict reduction is against B1's plans on the same instances.",
        "",
        "| Problem | N | Method | CP rank | Conflicts | Vertex only | CC | Conflict-free | Task success | "
        "Joint success | Iterations | Conflict reduction |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in report["table"]:
        lines.append(
            f"| {row['configuration']} | {row['n_agents']} | {METHOD_LABELS[row['method']]} | "
            f"{_fmt(row['cp_rank'], 1)} | "
            f"{_fmt(row['conflicts'], 1)} | {_fmt(row['vertex_conflicts'], 1)} | {_fmt(row['cc'])} | "
            f"{_fmt(row['conflict_free_rate'], percent=True)} | {_fmt(row['task_success_rate'], percent=True)} | "
            f"{_fmt(row['joint_success_rate'], percent=True)} | {_fmt(row['iterations'], 1)} | "
            f"{_fmt(row['conflict_reduction_rate'], percent=True)} |"
        )
    lines += [
        "",
        "The paper's Table 1 (Tensor-Coord with GPT-5, its own conflict count and success):",
        "",
        "| Problem | N | CP rank | Conflicts | CC | Success |",
        "|---|---|---|---|---|---|",
    ]
    for name, row in report["paper_table1"].items():
        lines.append(
            f"| {name} | {row['n']} | {row['cp_rank']} | {row['conflicts']} | {row['cc']:.2f} | "
            f"{row['success'] * 100:.0f}% |"
        )
    lines.append("")
    return "\n".join(lines)


def _detector_markdown(report: dict) -> str:
    det = report["detector"]
    lines = [
        "# The paper's residual detector against the exact conflicts",
        "",
        f"Every pair of agents at every step of every iteration of every run above; flagged when "
        f"CS(i,j,t) = rho(i,t) rho(j,t) > tau = {det['tau']}. Truth is the exact simulator. ROC AUC over all "
        "thresholds (0.5 is chance).",
        "",
        "| Configuration | pair-steps | vertex collisions | all conflicts | flagged | precision | recall | "
        "ROC AUC (vertex) | ROC AUC (all) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, row in det["by_configuration"].items():
        lines.append(
            f"| {name} | {row['pairs_x_steps']} | {row['vertex_collisions']} | {row['all_conflicts']} | "
            f"{row['flagged']} | {_fmt(row['precision'])} | {_fmt(row['recall'])} | "
            f"{_fmt(row['roc_auc_vertex'])} | {_fmt(row['roc_auc_all'])} |"
        )
    lines.append("")
    return "\n".join(lines)


def _write_figure4(report: dict, path: Path) -> None:
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    fig = make_subplots(rows=1, cols=2, subplot_titles=("Exact conflicts left (mean)", "Conflict-free runs"))
    for method in METHODS:
        rows = [r for r in report["table"] if r["method"] == method]
        names = [r["configuration"] for r in rows]
        style = dict(name=METHOD_LABELS[method], legendgroup=method, marker_color=METHOD_COLORS[method])
        fig.add_trace(go.Bar(x=names, y=[r["conflicts"] for r in rows], **style), row=1, col=1)
        fig.add_trace(
            go.Bar(x=names, y=[r["conflict_free_rate"] for r in rows], showlegend=False, **style), row=1, col=2
        )
    fig.update_yaxes(tickformat=".0%", row=1, col=2)
    fig.update_layout(
        barmode="group", title="Tensor-Coord against the baselines (Figure 4 analogue)", template="plotly_white"
    )
    fig.write_html(path, include_plotlyjs="cdn", full_html=True)  # docs only; the PNG beside it works offline
    _write_png(fig, path.with_suffix(".png"))


def _write_png(fig, path: Path) -> None:
    """A PNG beside the HTML when kaleido (the ``docs`` extra) and a Chromium are available."""
    import os

    if "BROWSER_PATH" not in os.environ and Path("/usr/bin/chromium").exists():
        os.environ["BROWSER_PATH"] = "/usr/bin/chromium"
    try:
        fig.write_image(path, width=1100, height=450, scale=1)
    except Exception as exc:  # kaleido missing or no browser: the HTML is enough
        print(f"no PNG written ({type(exc).__name__}: {exc})".splitlines()[0])


# ---------------------------------------------------------------- MovingAI at scale

MOVINGAI_MODES = ("loop", "loop_repair", "repair", "pymapf_lacam")
MOVINGAI_MODE_LABELS = {
    "loop": "loop only",
    "loop_repair": "loop + repair",
    "repair": "repair alone",
    "pymapf_lacam": "pymapf LaCAM (baseline)",
    "lacam3": "lacam3 (C++, anytime)",
}
MOVINGAI_MODE_COLORS = {
    "loop": "#1f77b4",
    "loop_repair": "#d62728",
    "repair": "#ff7f0e",
    "pymapf_lacam": "#7f7f7f",
    "lacam3": "#2ca02c",
}
# Agent counts per map: empty-8-8 has 64 cells and 32 scenario rows.
MOVINGAI_COUNTS = {"empty-8-8": (8, 16, 32)}
MOVINGAI_DEFAULT_COUNTS = (10, 50, 100, 200, 400)
MOVINGAI_LOOP_ITERATIONS = 10  # the loop's budget in the bench: issue 9 asks for convergence within 10
MOVINGAI_TIME_LIMIT = 30.0
PYMAPF_INSTALL = "pip install 'tensor-coord[bench]'  (or: pip install pymapf)"


def independent_plans(instance) -> dict[str, list[str]]:
    """Each agent's shortest plan alone (what the loop's first iteration gives without constraints); an agent
    that cannot finish alone waits."""
    from app.core.grid import Task, grid_index
    from app.core.mapf.astar import plan_path

    index = grid_index(instance.grid)
    out = {}
    for agent in instance.agents:
        path = plan_path(index, Task.of(index, agent), instance.horizon)
        out[agent.id] = path.actions if path else ["wait"] * instance.horizon
    return out


def pymapf_lacam(instance, time_limit: float) -> dict[str, Any]:
    """``pymapf``'s LaCAM (its default, non-anytime: the first solution) on the same instance (no pickups:
    pymapf has none), its paths checked by our simulator over their whole length.

    ``found``: a conflict-free joint plan that brings every agent to its goal, whatever its length;
    ``solved``: found and within the instance's horizon, the rule our repair is held to. ``sum_of_costs`` is
    measured whenever something was found, so its quality shows even when it is too long."""
    try:
        import pymapf
    except ImportError as exc:
        raise RuntimeError(f"the baseline needs pymapf: {PYMAPF_INSTALL}") from exc
    from app.core.simulate import simulate

    if any(a.pickups for a in instance.agents):
        raise ValueError("pymapf has no pickups: the baseline runs on instances without them")
    grid = instance.grid
    blocked = grid.blocked
    rows = [[1 if (x, y) in blocked else 0 for x in range(grid.width)] for y in range(grid.height)]
    problem = pymapf.MAPFProblem(
        pymapf.GridMap(rows),
        [pymapf.Agent(a.id, (a.start[1], a.start[0]), (a.goal[1], a.goal[0])) for a in instance.agents],
    )
    started = time.perf_counter()
    solution = pymapf.LaCAM(time_limit=time_limit).solve(problem)
    seconds = time.perf_counter() - started
    if solution is None:
        return {
            "seconds": seconds,
            "found": False,
            "solved": False,
            "sum_of_costs": None,
            "steps": None,
            "fits_horizon": False,
        }
    steps = max(len(p) - 1 for p in solution.paths.values())
    plans = {aid: _moves((r0, c0), path) for aid, path in solution.paths.items() for r0, c0 in [path[0]]}
    sim = simulate(instance.model_copy(update={"horizon": max(steps, instance.horizon)}), plans)
    found = sim.success and seconds <= time_limit
    fits = steps <= instance.horizon
    return {
        "seconds": seconds,
        "found": found,
        "solved": found and (fits or instance.horizon_soft),
        "sum_of_costs": sim.sum_of_costs if sim.success else None,
        "steps": steps,
        "fits_horizon": fits,
    }


def _moves(start, path) -> list[str]:
    names = {(1, 0): "move-N", (-1, 0): "move-S", (0, 1): "move-E", (0, -1): "move-W", (0, 0): "wait"}
    return [names[(b[0] - a[0], b[1] - a[1])] for a, b in zip(path, path[1:])]


def _repaired(instance, plans: dict[str, list[str]], spent: float, time_limit: float) -> dict[str, Any]:
    """The repair of ``plans`` (``spent`` seconds in already) with the rest of the time limit, as a bench row.

    The repair is anytime: it refines its first solution until its time is up, so its row counts the time to
    that first solution (solved: found within the limit), as for pymapf's LaCAM and in the MAPF papers, and
    the sum of costs of the plan it returned."""
    from app.core.mapf.repair import repair
    from app.core.simulate import simulate

    t0 = time.perf_counter()
    outcome = repair(instance, plans, time_limit=time_limit - spent)
    returned = spent + time.perf_counter() - t0
    fixed = simulate(instance, outcome.plans)
    first = outcome.first_solution_seconds  # None when the plans needed no repair
    seconds = (spent + first if first is not None else returned) if fixed.success else None
    return dict(
        solved=seconds is not None and seconds <= time_limit,
        seconds=round(seconds if seconds is not None else returned, 3),
        cost=fixed.sum_of_costs,
        returned_seconds=round(returned, 3),
        repair=outcome.report.method,
        changed=len(outcome.report.changed_agents),
    )


def _loop_in_child(instance_json: dict, time_limit: float) -> dict[str, Any]:
    """The loop alone (``repair: none``, built-in planner, noise 0) in a child process stopped at the time limit."""
    import multiprocessing

    context = multiprocessing.get_context("fork")
    receiver, sender = context.Pipe(duplex=False)
    child = context.Process(target=_loop_child_main, args=(instance_json, sender), daemon=True)
    started = time.perf_counter()
    child.start()
    sender.close()
    answer = None
    if receiver.poll(time_limit):
        try:
            answer = receiver.recv()
        except EOFError:
            answer = None
    seconds = time.perf_counter() - started
    if child.is_alive():
        child.terminate()
    child.join()
    if answer is None:
        return {"seconds": seconds, "finished": False}
    return {"seconds": seconds, "finished": True, **answer}


def _loop_child_main(instance_json: dict, sender) -> None:
    from app.core.domain import parse_instance

    instance = parse_instance(instance_json)
    result = asyncio.run(solve(instance, SolveConfig(repair="none", max_iterations=MOVINGAI_LOOP_ITERATIONS)))
    sender.send(
        {
            "plans": result.final_plans,
            "iterations": len(result.iterations),
            "converged": result.converged,
            "conflicts": [record.n_conflicts for record in result.iterations],
        }
    )
    sender.close()


def _recorders(runs: list[dict[str, Any]], failed: set[str], row: dict[str, Any]):
    """``record(mode, solved, seconds, cost, **extra)`` appends one run of ``row``'s instance to ``runs`` (a failed
    mode goes into ``failed``); ``skipped(mode)`` records a mode that failed at a smaller count as not run."""

    def record(mode: str, solved: bool, seconds: float | None, cost: int | None, **extra) -> None:
        runs.append(
            {
                **row,
                "mode": mode,
                "solved": bool(solved),
                "seconds": seconds,
                "sum_of_costs": cost,
                "soc_over_lb": round(cost / row["lower_bound"], 4) if solved and cost else None,
                **extra,
            }
        )
        if not solved:
            failed.add(mode)

    def skipped(mode: str) -> bool:
        if mode in failed:
            record(mode, False, None, None, note="not run: failed at a smaller count")
            return True
        return False

    return record, skipped


def lacam3_run(binary: Path, map_path: Path, scen_path: Path, instance, time_limit: float) -> dict[str, Any]:
    """Kei18's lacam3 (a built binary) on the scenario's first N agents with ``time_limit`` seconds (whole
    seconds, its unit; it is anytime and uses all of them), its result.txt checked by our simulator."""
    import subprocess
    import tempfile

    from app.core.domain import parse_joint_plan
    from app.core.simulate import simulate

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "result.txt"
        seconds = max(1, round(time_limit))
        command = [str(binary), "-m", str(map_path), "-i", str(scen_path), "-N", str(len(instance.agents))]
        command += ["-t", str(seconds), "-v", "0", "-o", str(out)]
        started = time.perf_counter()
        try:
            subprocess.run(command, capture_output=True, timeout=3 * seconds + 60, check=False)
        except subprocess.TimeoutExpired:
            pass
        elapsed = time.perf_counter() - started
        text = out.read_text() if out.exists() else ""
    header = dict(line.split("=", 1) for line in text.splitlines() if "=" in line and not line.startswith("solution"))
    if header.get("solved") != "1":
        return {"solved": False, "seconds": round(elapsed, 3), "sum_of_costs": None, "steps": None}
    # its solution may be longer than our derived horizon: judged at its own length
    longer = instance.model_copy(update={"horizon_soft": True})
    sim = simulate(longer, parse_joint_plan(text, longer))
    return {
        "solved": sim.success,
        "seconds": round(float(header.get("comp_time", elapsed * 1000)) / 1000, 3),
        "sum_of_costs": sim.sum_of_costs,
        "steps": sim.makespan,
    }


def run_movingai_bench(
    *,
    maps: tuple[str, ...] | None = None,
    pairs: tuple[tuple[Path, Path], ...] = (),
    counts: tuple[int, ...] | None = None,
    time_limit: float = MOVINGAI_TIME_LIMIT,
    out_dir: Path = Path("docs/results"),
    lacam3: Path | None = None,
    log=print,
) -> dict[str, Any]:
    """MovingAI maps x agent counts x {loop only, loop + repair, repair alone}, pymapf's LaCAM and, given the
    path of a ``lacam3`` binary, Kei18's lacam3 on the same instances, each with ``time_limit`` seconds; writes
    ``movingai.md``, ``movingai.html`` (and a PNG) and ``movingai.json`` under ``out_dir``.

    The maps are the shipped ones named in ``maps`` (all five without ``maps`` and ``pairs``) and any
    ``(map file, scenario file)`` of ``pairs``. Loop + repair repairs the loop-only run's final plans (exactly
    what a solve with repair does after its loop) with the time the loop left. Once a mode fails at some count
    on a map, the larger counts of that map are recorded as failures for it without running them (they only
    get harder).
    """
    from app.core.instances import MOVINGAI_DIR, MOVINGAI_MAPS, load_movingai
    from app.core.mapf.lacam import LacamProblem
    from app.core.simulate import simulate

    files = [(m, MOVINGAI_DIR / f"{m}.map", MOVINGAI_DIR / f"{m}-random-1.scen") for m in maps or ()]
    files += [(Path(scen).stem, Path(m), Path(scen)) for m, scen in pairs]
    if not files:
        files = [(m, MOVINGAI_DIR / f"{m}.map", MOVINGAI_DIR / f"{m}-random-1.scen") for m in MOVINGAI_MAPS]
    modes = MOVINGAI_MODES + (("lacam3",) if lacam3 else ())
    runs: list[dict[str, Any]] = []
    started = time.perf_counter()
    for map_name, map_path, scen_path in files:
        failed: set[str] = set()
        rows_in_scen = _scenario_rows(scen_path)
        for k in counts or MOVINGAI_COUNTS.get(map_name, MOVINGAI_DEFAULT_COUNTS):
            if k > rows_in_scen:
                log(f"{map_name}: {k} agents skipped, its scenario has {rows_in_scen} rows")
                continue
            instance = load_movingai(map_path, scen_path, k)
            lower = LacamProblem(instance).lower_bound()
            row = {"map": map_name, "agents": k, "horizon": instance.horizon, "lower_bound": lower}
            record, skipped = _recorders(runs, failed, row)
            if {"loop", "loop_repair"} <= failed:
                skipped("loop")
                skipped("loop_repair")
            else:  # the loop runs while one of its two modes still succeeds
                loop = _loop_in_child(instance.to_json(), time_limit)
                if not loop["finished"]:
                    record("loop", False, loop["seconds"], None, note="time limit")
                    record("loop_repair", False, loop["seconds"], None, note="time limit in the loop")
                else:
                    sim = simulate(instance, loop["plans"])
                    record(
                        "loop",
                        sim.success,
                        loop["seconds"],
                        sim.sum_of_costs,
                        iterations=loop["iterations"],
                        note=""
                        if sim.success
                        else "exact conflicts per iteration: " + " -> ".join(map(str, loop["conflicts"])),
                    )
                    left = time_limit - loop["seconds"]
                    if sim.success:
                        record("loop_repair", True, loop["seconds"], sim.sum_of_costs, repair="none")
                    elif left <= 0:
                        record("loop_repair", False, loop["seconds"], None, note="time limit in the loop")
                    else:
                        record("loop_repair", **_repaired(instance, loop["plans"], loop["seconds"], time_limit))
            if not skipped("repair"):
                t0 = time.perf_counter()
                plans = independent_plans(instance)
                record("repair", **_repaired(instance, plans, time.perf_counter() - t0, time_limit))
            if not skipped("pymapf_lacam"):
                base = pymapf_lacam(instance, time_limit)
                note = (
                    "no solution in time"
                    if base["steps"] is None
                    else ""
                    if base.get("fits_horizon")
                    else f"needs {base['steps']} steps, horizon {instance.horizon}"
                )
                record(
                    "pymapf_lacam",
                    base["solved"],
                    round(base["seconds"], 3),
                    base["sum_of_costs"],
                    steps=base["steps"],
                    note=note,
                )
            if lacam3 and not skipped("lacam3"):
                theirs = lacam3_run(lacam3, map_path, scen_path, instance, time_limit)
                note = "" if theirs["solved"] else "no solution in time"
                record(
                    "lacam3",
                    theirs["solved"],
                    theirs["seconds"],
                    theirs["sum_of_costs"],
                    steps=theirs["steps"],
                    note=note,
                )
            log(
                f"{map_name} k={k}: "
                + ", ".join(
                    f"{r['mode']} {'ok' if r['solved'] else 'FAIL'}"
                    + (f" {r['seconds']:.1f}s" if r["seconds"] is not None else "")
                    for r in runs
                    if r["map"] == map_name and r["agents"] == k
                )
            )
    report = {
        "time_limit": time_limit,
        "maps": [name for name, _, _ in files],
        "modes": list(modes),
        "runs": runs,
        "seconds": round(time.perf_counter() - started, 1),
        "platform": _platform(),
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "movingai.json").write_text(json.dumps(report, indent=2) + "\n")
    _write_movingai_figure(report, out_dir / "movingai.html")
    report["png"] = (out_dir / "movingai.png").exists()
    (out_dir / "movingai.md").write_text(_movingai_markdown(report))
    return report


def _scenario_rows(scen_path: Path) -> int:
    lines = Path(scen_path).read_text().splitlines()
    return sum(1 for line in lines[1:] if line.strip())


def _platform() -> dict[str, Any]:
    import os
    import platform

    return {"python": platform.python_version(), "machine": platform.machine(), "cpus": os.cpu_count()}


def _summary_by_count(report: dict, mode: str) -> list[dict[str, Any]]:
    counts = sorted({r["agents"] for r in report["runs"]})
    out = []
    for k in counts:
        rows = [r for r in report["runs"] if r["mode"] == mode and r["agents"] == k]
        if not rows:
            continue
        solved = [r for r in rows if r["solved"]]
        out.append(
            {
                "agents": k,
                "instances": len(rows),
                "success_rate": len(solved) / len(rows),
                "seconds": _mean([r["seconds"] for r in solved]) if solved else None,
                "soc_over_lb": _mean([r["soc_over_lb"] for r in solved]) if solved else None,
            }
        )
    return out


def _movingai_markdown(report: dict) -> str:
    limit = report["time_limit"]
    lines = [
        "# MovingAI at scale: the loop, the repair, pymapf's LaCAM"
        + (" and lacam3" if "lacam3" in report.get("modes", ()) else ""),
        "",
        f"Written by `tensor-coord bench movingai` ({report['seconds']} s on {report['platform']['cpus']} CPUs). "
        f"Scenarios: {', '.join(report['maps'])} (`random-1` for a shipped map), the first k agents, the derived "
        "horizon, soft (plans longer than it count, judged at their length); "
        f"{limit:g} s per instance and mode. Built-in planner at noise 0, the loop given "
        f"{MOVINGAI_LOOP_ITERATIONS} iterations, default settings otherwise. "
        "Solved: conflict-free with every agent at its goal (checked by the simulator, lacam3's result.txt "
        "too) and within the time limit. lacam3 is anytime: its time is its whole run, its sum of costs that of "
        "its last solution. "
        "Loop + repair repairs the loop's plans with the time the loop left; repair "
        "alone starts from the agents' independent shortest plans (the time includes planning those). The repair "
        "is anytime: its time is that of its first solution, as for pymapf's LaCAM, and its sum of costs that of "
        "the plan it returns after refining it for the rest of the time limit. "
        "Once a mode fails on a map, its larger counts there are counted as failures without running. "
        "SOC / LB: sum of costs over the sum of the agents' shortest path lengths, on solved instances.",
        "",
        "## Over the maps",
        "",
        "| mode | agents | instances | solved | mean time (s) | mean SOC / LB |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for mode in report.get("modes", MOVINGAI_MODES):
        for row in _summary_by_count(report, mode):
            lines.append(
                f"| {MOVINGAI_MODE_LABELS[mode]} | {row['agents']} | {row['instances']} | "
                f"{_fmt(row['success_rate'], percent=True)} | {_fmt(row['seconds'])} | "
                f"{_fmt(row['soc_over_lb'], 3)} |"
            )
    lines += [
        "",
        "## Every instance",
        "",
        "| map | agents | mode | solved | time (s) | SOC / LB | repair step | note |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in report["runs"]:
        lines.append(
            f"| {r['map']} | {r['agents']} | {MOVINGAI_MODE_LABELS[r['mode']]} | "
            f"{'yes' if r['solved'] else 'no'} | {_fmt(r['seconds'])} | {_fmt(r['soc_over_lb'], 3)} | "
            f"{r.get('repair', '')} | {r.get('note', '')} |"
        )
    lines += [
        "",
        "The plot: [movingai.html](movingai.html) (success rate and time against the number of agents, sum of "
        "costs over the lower bound)" + (", and as an image:" if report.get("png") else "."),
        "",
    ]
    if report.get("png"):
        lines += ["![success rate, time and SOC over LB against the number of agents](movingai.png)", ""]
    return "\n".join(lines)


def _write_movingai_figure(report: dict, path: Path) -> None:
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    fig = make_subplots(
        rows=1,
        cols=3,
        subplot_titles=("Solved (share of the maps)", "Mean time of the solved (s)", "Mean sum of costs / lower bound"),
    )
    for mode in report.get("modes", MOVINGAI_MODES):
        rows = _summary_by_count(report, mode)
        x = [r["agents"] for r in rows]
        style = dict(
            name=MOVINGAI_MODE_LABELS[mode],
            legendgroup=mode,
            mode="lines+markers",
            line=dict(color=MOVINGAI_MODE_COLORS[mode]),
        )
        fig.add_trace(go.Scatter(x=x, y=[r["success_rate"] for r in rows], **style), row=1, col=1)
        fig.add_trace(go.Scatter(x=x, y=[r["seconds"] for r in rows], showlegend=False, **style), row=1, col=2)
        fig.add_trace(go.Scatter(x=x, y=[r["soc_over_lb"] for r in rows], showlegend=False, **style), row=1, col=3)
    fig.update_yaxes(tickformat=".0%", range=[0, 1.05], row=1, col=1)
    fig.update_yaxes(type="log", row=1, col=2)
    fig.update_xaxes(title_text="agents")
    fig.update_layout(title=f"MovingAI maps, {report['time_limit']:g} s per instance", template="plotly_white")
    fig.write_html(path, include_plotlyjs="cdn", full_html=True)
    _write_png(fig, path.with_suffix(".png"))
