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

from .core.analysis import precision_recall, roc_auc
from .core.instances import preset
from .core.models import SolveConfig, SolveResult
from .core.refine import solve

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


def run_paper_experiments(*, planner: str = "builtin", seeds: int = 5, noise: float | None = None,
                          out_dir: Path = Path("docs/results"), log=print) -> dict[str, Any]:
    noise = DEFAULT_NOISE if noise is None else noise
    runs = []
    started = time.perf_counter()
    for name in CONFIGURATIONS:
        for seed in range(seeds):
            instance = preset(name, seed)
            for method in METHODS:
                config = SolveConfig(planner=planner, method=method, repair="none", seed=seed,
                                     noise=noise if planner == "builtin" else 0.0)
                result = asyncio.run(solve(instance, config))
                runs.append(_run_summary(name, seed, method, result))
                log(f"{name:<9} seed {seed} {method:<12} conflicts {runs[-1]['final_conflicts']:>3} "
                    f"(first {runs[-1]['initial_conflicts']:>3}) iterations {runs[-1]['iterations']}")
    table = _table(runs)
    detector = _detector_study(runs)
    report = {
        "planner": planner,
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
            rows.append({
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
            })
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


def _table_markdown(report: dict) -> str:
    noise = f", noise {report['noise']}" if report["noise"] is not None else ""
    lines = [
        "# Table 1 reproduced",
        "",
        f"Written by `tensor-coord bench paper --seeds {report['seeds']}` (planner `{report['planner']}`{noise}; "
        f"{report['seconds']} s). Means over seeds; conflicts are exact (vertex + swap) conflicts of the best "
        "joint plan before any repair; conflict reduction is against B1's plans on the same instances.",
        "",
        "| Problem | N | Method | CP rank | Conflicts | Vertex only | CC | Conflict-free | Task success | "
        "Joint success | Iterations | Conflict reduction |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in report["table"]:
        lines.append(
            f"| {row['configuration']} | {row['n_agents']} | {METHOD_LABELS[row['method']]} | {_fmt(row['cp_rank'], 1)} | "
            f"{_fmt(row['conflicts'], 1)} | {_fmt(row['vertex_conflicts'], 1)} | {_fmt(row['cc'])} | "
            f"{_fmt(row['conflict_free_rate'], percent=True)} | {_fmt(row['task_success_rate'], percent=True)} | "
            f"{_fmt(row['joint_success_rate'], percent=True)} | {_fmt(row['iterations'], 1)} | "
            f"{_fmt(row['conflict_reduction_rate'], percent=True)} |")
    lines += ["", "The paper's Table 1 (Tensor-Coord with GPT-5, its own conflict count and success):", "",
              "| Problem | N | CP rank | Conflicts | CC | Success |", "|---|---|---|---|---|---|"]
    for name, row in report["paper_table1"].items():
        lines.append(f"| {name} | {row['n']} | {row['cp_rank']} | {row['conflicts']} | {row['cc']:.2f} | "
                     f"{row['success'] * 100:.0f}% |")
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
        lines.append(f"| {name} | {row['pairs_x_steps']} | {row['vertex_collisions']} | {row['all_conflicts']} | "
                     f"{row['flagged']} | {_fmt(row['precision'])} | {_fmt(row['recall'])} | "
                     f"{_fmt(row['roc_auc_vertex'])} | {_fmt(row['roc_auc_all'])} |")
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
        fig.add_trace(go.Bar(x=names, y=[r["conflict_free_rate"] for r in rows], showlegend=False, **style),
                      row=1, col=2)
    fig.update_yaxes(tickformat=".0%", row=1, col=2)
    fig.update_layout(barmode="group", title="Tensor-Coord against the baselines (Figure 4 analogue)",
                      template="plotly_white")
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
