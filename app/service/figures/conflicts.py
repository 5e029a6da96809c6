"""Where and when agents conflict: the conflict heat map over a run, and the residual conflict scores."""

from __future__ import annotations

import numpy as np

from app.core.models import Analysis
from app.service.figures.base import (
    _COLLISION,
    _HEAT,
    Figure,
    FigureError,
    FigureInputs,
    _figure,
    _layout,
    _listed,
    _rounded,
    _timesteps,
    agent_color,
    needs_cp,
)
from app.service.figures.grid import _cell_px, _map_axes, _map_size, _obstacles_trace


def conflict_heatmap_figure(inputs: FigureInputs) -> Figure:
    """How many exact conflicts happened on each cell, over every stored iteration of the run (a single plan:
    its own conflicts). A conflict counts once, on its cell (a swap on the first agent's cell at t). The
    conflicts of the plan shown are outlined; with a highlighted agent, only its conflicts count and its
    path in the plan shown is drawn."""
    analysis, instance = inputs.analysis, inputs.instance
    if instance is None or analysis.conflicts is None:
        raise FigureError("the conflict heat map needs the instance: paste the plan with its instance")
    selected = inputs.agent_index()
    aid = inputs.agent
    width, height = instance.grid.width, instance.grid.height
    history = inputs.history or [(inputs.selected or 1, list(analysis.conflicts))]
    counts = np.zeros((height, width), dtype=np.int64)
    swaps = np.zeros((height, width), dtype=np.int64)
    seen: dict[tuple[int, int], set[int]] = {}
    for number, conflicts in history:
        for c in conflicts:
            if aid is not None and aid not in c.agents:
                continue
            x, y = c.cell
            counts[y, x] += 1
            swaps[y, x] += c.kind == "swap"
            seen.setdefault((x, y), set()).add(number)
    hover = [
        [_cell_hover(x, y, counts[y, x], swaps[y, x], seen.get((x, y))) for x in range(width)] for y in range(height)
    ]
    z = [[v or None for v in row] for row in counts.tolist()]  # no conflict: no colour
    total = int(counts.sum())
    numbers = [number for number, _ in history]
    span = f"iteration {numbers[0]}" if len(numbers) == 1 else f"iterations {numbers[0]}–{numbers[-1]}"
    data = [
        _obstacles_trace(instance.grid.obstacles, width, height),
        {
            "type": "heatmap",
            "z": z,
            "x0": 0,
            "dx": 1,
            "y0": 0,
            "dy": 1,
            "name": "conflicts per cell",
            "colorscale": "YlOrRd",
            "reversescale": True,
            "zmin": 1,
            "zmax": max(int(counts.max()), 2),
            "text": hover,
            "hovertemplate": "%{text}<extra></extra>",
            "hoverongaps": False,
            "xgap": 1,
            "ygap": 1,
            "colorbar": {"title": {"text": "conflicts"}, "len": 0.8},
        },
    ]
    shown = [c for c in analysis.conflicts if aid is None or aid in c.agents]
    data.append(
        {
            "type": "scatter",
            "mode": "markers",
            "name": f"conflicts of the plan shown ({len(shown)})",
            "x": [c.cell[0] for c in shown],
            "y": [c.cell[1] for c in shown],
            "text": [f"{c.kind} {c.agents[0]}–{c.agents[1]} t={c.t}" for c in shown],
            "hoverinfo": "text",
            "marker": {
                "symbol": "square-open",
                "size": _cell_px(width, height) * 0.9,
                "color": "#1f1f1f",
                "line": {"width": 2},
            },
        }
    )
    if selected is not None and analysis.positions is not None:
        path = np.asarray(analysis.positions[selected])
        data.append(
            {
                "type": "scatter",
                "mode": "lines",
                "name": f"{aid}'s path",
                "x": path[:, 0].tolist(),
                "y": path[:, 1].tolist(),
                "customdata": [aid] * len(path),
                "hoverinfo": "skip",
                "line": {"color": agent_color(selected), "width": 3, "dash": "dot"},
            }
        )
    who = f" involving {aid}" if aid else ""
    margin = {"l": 50, "r": 120, "t": 70, "b": 50}
    layout = _layout(
        f"Where conflicts happened{who}: {total} exact conflict{'' if total == 1 else 's'} over {span}",
        0,
        **_map_axes(width, height),
        margin=margin,
        dragmode="pan",
        legend={"orientation": "h", "x": 0, "y": 1.0, "yanchor": "bottom"},
    )
    layout.update(_map_size(width, height, margin))
    return _figure(data, layout)


def _cell_hover(x: int, y: int, count: int, swaps: int, numbers: set[int] | None) -> str:
    if not count:
        return ""
    kinds = f"{count - swaps} vertex, {swaps} swap"
    iterations = _listed([str(n) for n in sorted(numbers)])
    return f"({x}, {y}): {count} conflict{'' if count == 1 else 's'} ({kinds})<br>iterations {iterations}"


MAX_PAIRS = 60


def _top_pairs(rho: np.ndarray, limit: int, selected: int | None) -> list[tuple[int, int]]:
    """The pairs i < j with the highest peak CS = rho_i rho_j over time (only the highlighted agent's pairs
    when one is), in agent order; ties go to the earlier pair."""
    n = len(rho)
    if selected is not None:
        second = np.array([j for j in range(n) if j != selected])
        first = np.full_like(second, selected)
        values = (rho[second] * rho[selected]).max(axis=1)
    else:
        first, second, values = _peak_candidates(rho, limit)
    lo, hi = np.minimum(first, second), np.maximum(first, second)
    best = np.lexsort((hi, lo, -values))[:limit]
    return sorted(zip(lo[best].tolist(), hi[best].tolist(), strict=True))


def _peak_candidates(rho: np.ndarray, limit: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairs ``(i, j)`` with their peak CS over time, among which are the ``limit`` highest: at every timestep,
    the pairs of its ``limit + 1`` highest agents (a pair of the overall top ``limit`` is among the top ``limit``
    of its peak's timestep, whose agents are all among that timestep's ``limit + 1`` highest). Memory grows with
    ``limit^2 T``, not with ``N^2``."""
    n = len(rho)
    m = min(n, limit + 1)
    top = np.argsort(-rho, axis=0, kind="stable")[:m]  # (m, T): each timestep's highest agents, ties by index
    a, b = np.triu_indices(m, k=1)
    i, j = top[a], top[b]  # (pairs, T)
    values = np.take_along_axis(rho, i, axis=0) * np.take_along_axis(rho, j, axis=0)
    keys = (np.minimum(i, j) * n + np.maximum(i, j)).ravel()
    order = np.argsort(keys, kind="stable")
    keys, values = keys[order], values.ravel()[order]
    starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])
    unique = keys[starts]
    return unique // n, unique % n, np.maximum.reduceat(values, starts)


def conflict_scores_figure(inputs: FigureInputs) -> Figure:
    """CS(i, j, t) = rho(i,t) rho(j,t) per agent pair over time; cells over tau marked, exact conflicts circled.

    With many agents only the ``MAX_PAIRS`` pairs with the highest peak score are shown (with a highlighted
    agent: its pairs).
    """
    analysis = inputs.analysis
    needs_cp(analysis)
    ids = analysis.agent_ids
    tau = analysis.params.tau
    rho = np.asarray(analysis.rho, dtype=float)
    n, horizon = rho.shape
    if n < 2:
        raise FigureError("conflict scores need at least two agents")
    selected = inputs.agent_index()
    pairs = _top_pairs(rho, MAX_PAIRS, selected)
    scores = np.array([rho[i] * rho[j] for i, j in pairs])  # (pairs, T)
    labels = [f"{ids[i]}–{ids[j]}" for i, j in pairs]
    ts = _timesteps(horizon)
    zmax = max(float(scores.max()), tau * 1.5, 1e-9)
    data = [
        {
            "type": "heatmap",
            "z": _rounded(scores, 5),
            "x": ts,
            "y": labels,
            "zmin": 0,
            "zmax": zmax,
            "colorscale": _HEAT,
            "xgap": 1,
            "ygap": 1,
            "name": "CS",
            "colorbar": {
                "title": {"text": "CS"},
                "tickvals": [0, tau, zmax],
                "ticktext": ["0", f"τ = {tau:g}", f"{zmax:.2f}"],
            },
            "hovertemplate": "%{y} · t=%{x}<br>CS = %{z:.4f}<extra></extra>",
        }
    ]
    over = np.argwhere(scores > tau)
    data.append(
        {
            "type": "scatter",
            "x": [ts[t] for _, t in over],
            "y": [labels[p] for p, _ in over],
            "mode": "markers",
            "name": f"CS > τ ({len(over)})",
            "marker": {"symbol": "x", "size": 9, "color": "#ff9f1c", "line": {"width": 1}},
        }
    )
    exact = _exact_marks(analysis, ids, labels)
    data.append(
        {
            "type": "scatter",
            "x": [e[0] for e in exact],
            "y": [e[1] for e in exact],
            "mode": "markers",
            "name": f"exact conflicts ({len(exact)})",
            "marker": {"symbol": "circle-open", "size": 13, "color": _COLLISION, "line": {"width": 2}},
        }
    )
    which = f": pairs of {ids[selected]}" if selected is not None else ""
    layout = _layout(
        f"Conflict scores CS(i,j,t) = ρ(i,t)·ρ(j,t), τ = {tau:g}{which}",
        max(240, 80 + 24 * len(labels)) + 60,
        legend={"orientation": "h", "y": -0.2},
        xaxis={"title": {"text": "timestep t"}, "range": [0.5, horizon + 0.5]},
        yaxis={"autorange": "reversed", "type": "category"},
    )
    return _figure(data, layout)


def _exact_marks(analysis: Analysis, ids: list[str], labels: list[str]) -> list[tuple[int, str]]:
    """Exact conflicts on the CS axes, at the timestep of the action that makes them."""
    shown = set(labels)
    order = {aid: i for i, aid in enumerate(ids)}
    marks = []
    for c in analysis.conflicts or []:
        a, b = sorted(c.agents, key=order.get)
        label = f"{a}–{b}"
        t = c.action_timestep
        if label in shown and t >= 1:
            marks.append((t, label))
    return marks
