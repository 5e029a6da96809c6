"""Plotly figures of a run, built from stored data only (the paper's Figures 1 to 3, for any run).

Every builder is a pure function of one :class:`~app.core.models.Analysis` (an iteration's, the final plans',
or a pasted plan's), the :class:`~app.core.domain.Instance` for the grid, the repair report for the grid's
badge and, for the convergence figure, the iteration summaries. Builders return a
``plotly.graph_objects.Figure`` whose data are plain lists (no binary arrays), so ``figure_json`` gives JSON
that any Plotly.js can draw and any test can read.

Timesteps: positions run over ``t = 0..T`` (``pos(0)`` is the start); the tensor's timestep ``t = 1..T`` is the
action taking an agent from ``pos(t-1)`` to ``pos(t)`` (tensor index ``t-1``).
"""

from __future__ import annotations

import colorsys
import json
from typing import Any, Callable

import numpy as np
import plotly.graph_objects as go
import plotly.io.json
from plotly.subplots import make_subplots

from app.core.domain import ACTION_INDEX, ACTIONS, Agent, Instance
from app.core.models import Analysis, RepairReport, TuckerSummary
from app.core.tensor import soft_tensor

from .models import IterationSummary

# The paper's robot colours first (red, blue, green, ...), then evenly spread hues.
_PALETTE = ("#d62728", "#1f77b4", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf", "#8c564b", "#e377c2",
            "#bcbd22", "#7f7f7f")
_ACTION_COLORS = ("#4c78a8", "#72b7b2", "#54a24b", "#b5d99c", "#f58518", "#e45756", "#e8e8e8")
_ACTION_SHORT = {"move-N": "N", "move-S": "S", "move-E": "E", "move-W": "W", "pick-up": "P",
                 "put-down": "D", "wait": "·"}
_COLLISION = "#d00000"
_HEAT = "YlGnBu"
_FONT = {"family": "system-ui, -apple-system, Segoe UI, Roboto, sans-serif", "size": 12}


class FigureError(ValueError):
    """A figure cannot be built from the given data; ``message`` says why."""


def agent_color(index: int) -> str:
    """The colour of the agent at position ``index`` of the instance: the same in every panel."""
    if index < len(_PALETTE):
        return _PALETTE[index]
    hue = (index * 0.618033988749895) % 1.0  # golden-ratio steps keep neighbours apart
    r, g, b = colorsys.hls_to_rgb(hue, 0.45, 0.65)
    return f"#{int(r * 255):02x}{int(g * 255):02x}{int(b * 255):02x}"


def agent_colors(agent_ids: list[str]) -> dict[str, str]:
    return {aid: agent_color(i) for i, aid in enumerate(agent_ids)}


def _colored(aid: str, color: str) -> str:
    return f'<span style="color:{color}"><b>{aid}</b></span>'


def _base_layout(fig: go.Figure, title: str, height: int) -> go.Figure:
    fig.update_layout(template="plotly_white", title={"text": title, "x": 0.01, "xanchor": "left"},
                      height=height, margin={"l": 60, "r": 30, "t": 60, "b": 50}, font=_FONT)
    return fig


def _actions(analysis: Analysis) -> np.ndarray:
    return np.array([[ACTION_INDEX[a] for a in row] for row in analysis.actions], dtype=np.int64)


def _timesteps(horizon: int) -> list[int]:
    return list(range(1, horizon + 1))


# ---------------------------------------------------------------- grid (paper Figure 3)


def grid_figure(analysis: Analysis, instance: Instance | None, repair: RepairReport | None = None) -> go.Figure:
    """Obstacles, pickups, goals, every path in its agent's colour, collisions where and when they happen.

    A slider and a play button move through t = 0..T: the agents' markers and the collisions at that
    timestep are animation frames named ``"0" .. "T"``. Trace order: obstacles, then per agent its path,
    start, pickups and goal, then all collisions (faint), then the animated positions and collisions at t.
    """
    if instance is None or not analysis.positions:
        raise FigureError("the grid needs the instance: paste the plan with its instance to see paths and collisions")
    ids = analysis.agent_ids
    colors = agent_colors(ids)
    agents = {a.id: a for a in instance.agents}
    width, height = instance.grid.width, instance.grid.height
    positions = np.asarray(analysis.positions, dtype=float)  # (N, T+1, 2)
    steps = positions.shape[1]
    offsets = _path_offsets(len(ids))

    fig = go.Figure()
    fig.add_trace(_obstacles_trace(instance.grid.obstacles, width, height))
    for i, aid in enumerate(ids):
        fig.add_traces(_agent_traces(aid, colors[aid], positions[i], agents[aid], offsets[i]))
    collisions = _collisions(analysis, positions, ids)
    fig.add_trace(go.Scatter(
        x=[c["x"] for c in collisions], y=[c["y"] for c in collisions], mode="markers", name="collisions (all t)",
        marker={"symbol": "square-open", "size": 20, "color": _COLLISION, "line": {"width": 1.5}},
        opacity=0.45, text=[c["label"] for c in collisions], hoverinfo="text"))
    first = len(fig.data)
    fig.add_traces(_frame_traces(ids, colors, positions, collisions, 0))
    animated = list(range(first, len(fig.data)))

    fig.frames = [go.Frame(name=str(t), data=_frame_traces(ids, colors, positions, collisions, t),
                           traces=animated) for t in range(steps)]
    _base_layout(fig, f"Grid: paths and collisions<br><sup>{_vertex_check(analysis)}</sup>", 560)
    fig.update_layout(
        xaxis={"range": [-0.5, width - 0.5], "dtick": 1 if width <= 20 else None, "showgrid": False,
               "zeroline": False, "constrain": "domain", "title": "x",
               "minor": {"tick0": 0.5, "dtick": 1, "showgrid": width <= 64, "gridcolor": "#d0d0d0"}},
        yaxis={"range": [-0.5, height - 0.5], "dtick": 1 if height <= 20 else None, "showgrid": False,
               "zeroline": False, "scaleanchor": "x", "scaleratio": 1, "constrain": "domain", "title": "y",
               "minor": {"tick0": 0.5, "dtick": 1, "showgrid": height <= 64, "gridcolor": "#d0d0d0"}},
        legend={"orientation": "v", "x": 1.02, "y": 1, "font": {"size": 11}},
        margin={"l": 50, "r": 20, "t": 90, "b": 110},
        annotations=[_badge(analysis, repair)],
        sliders=[_time_slider(steps)],
        updatemenus=[_play_buttons()],
    )
    return fig


def _vertex_check(analysis: Analysis) -> str:
    """The vertex conflicts counted twice: by the simulator and by the occupancy contraction."""
    return (f"vertex conflicts: {analysis.vertex_conflicts} by the simulator, {analysis.occupancy_vertex_conflicts} "
            "by the occupancy contraction Σ<sub>c</sub> O(i,t,c)·O(j,t,c)")


def _path_offsets(n: int) -> list[float]:
    """Small per-agent shifts so overlapping paths stay visible side by side."""
    if n == 1:
        return [0.0]
    return [round(float(v), 3) for v in np.linspace(-0.18, 0.18, n)]


def _obstacles_trace(obstacles: list, width: int, height: int) -> go.Heatmap:
    z = [[None] * width for _ in range(height)]
    for x, y in obstacles:
        z[y][x] = 1
    return go.Heatmap(z=z, x=list(range(width)), y=list(range(height)), colorscale=[[0, "#4a4a4a"], [1, "#4a4a4a"]],
                      showscale=False, hoverinfo="skip", name="obstacles", xgap=1, ygap=1)


def _agent_traces(aid: str, color: str, path: np.ndarray, agent: Agent, offset: float) -> list:
    group = {"legendgroup": aid, "showlegend": False}
    traces = [go.Scatter(x=(path[:, 0] + offset).round(3).tolist(), y=(path[:, 1] + offset).round(3).tolist(), mode="lines",
                         name=aid, legendgroup=aid, line={"color": color, "width": 2.5}, opacity=0.75,
                         hovertemplate=f"{aid}<br>t=%{{customdata}}<extra></extra>",
                         customdata=list(range(len(path))))]
    start = agent.start
    traces.append(go.Scatter(x=[start[0]], y=[start[1]], mode="markers", name=f"{aid} start",
                             marker={"symbol": "circle-open", "size": 14, "color": color, "line": {"width": 2.5}},
                             hovertemplate=f"{aid} start<extra></extra>", **group))
    pickups = agent.pickups
    if pickups:
        traces.append(go.Scatter(x=[p[0] for p in pickups], y=[p[1] for p in pickups], mode="markers",
                                 name=f"{aid} pickups", hovertemplate=f"{aid} pickup<extra></extra>",
                                 marker={"symbol": "diamond", "size": 13, "color": color,
                                         "line": {"color": "white", "width": 1}}, **group))
    gx, gy = agent.goal
    traces.append(go.Scatter(x=[gx], y=[gy], mode="markers+text", name=f"{aid} goal", text=[f"G{aid}"],
                                 textposition="top center", textfont={"color": color, "size": 10},
                                 hovertemplate=f"{aid} goal<extra></extra>",
                                 marker={"symbol": "x-thin", "size": 16, "color": color, "line": {"width": 3,
                                                                                                 "color": color}},
                                 **group))
    return traces


def _collisions(analysis: Analysis, positions: np.ndarray, ids: list[str]) -> list[dict[str, Any]]:
    """Where each exact conflict is drawn: a vertex at its cell at t; a swap between the cells, at t and t+1."""
    index = {aid: i for i, aid in enumerate(ids)}
    out = []
    for c in analysis.conflicts or []:
        a, b = c.agents
        t = c.t
        if c.kind == "swap":
            i = index[a]
            x, y = ((positions[i, t] + positions[i, min(t + 1, positions.shape[1] - 1)]) / 2).tolist()
            times = (t, t + 1)
        else:
            x, y = c.cell
            times = (t,)
        out.append({"x": x, "y": y, "times": times, "kind": c.kind,
                    "label": f"{c.kind} {a}–{b} at ({c.cell[0]},{c.cell[1]}) t={t}"})
    return out


def _frame_traces(ids, colors, positions, collisions, t) -> list[go.Scatter]:
    now = [c for c in collisions if t in c["times"]]
    agents_now = go.Scatter(
        x=positions[:, t, 0].tolist(), y=positions[:, t, 1].tolist(), mode="markers+text", name=f"agents at t",
        text=ids, textposition="middle center", textfont={"color": "white", "size": 9},
        marker={"size": 24, "color": [colors[a] for a in ids], "line": {"color": "white", "width": 1.5}},
        hovertemplate="%{text}<extra>t=" + str(t) + "</extra>")
    collisions_now = go.Scatter(
        x=[c["x"] for c in now], y=[c["y"] for c in now], mode="markers", name="collision at t",
        text=[c["label"] for c in now], hoverinfo="text",
        marker={"symbol": "square-open", "size": 34, "color": _COLLISION, "line": {"width": 4}})
    return [agents_now, collisions_now]


def _badge(analysis: Analysis, repair: RepairReport | None) -> dict[str, Any]:
    n = len(analysis.conflicts or [])
    vertex, swap = analysis.vertex_conflicts or 0, analysis.swap_conflicts or 0
    if n == 0:
        text, color = "CONVERGED · 0 conflicts", "#1a7f37"
    else:
        text, color = f"NOT CONVERGED · {n} conflict(s): {vertex} vertex, {swap} swap", "#c62828"
    if repair and repair.changed_agents:
        text += (f"  |  repair ({repair.method}) changed {', '.join(repair.changed_agents)}: "
                 f"cost {repair.sum_of_costs_before} → {repair.sum_of_costs_after}")
    return {"text": f"<b>{text}</b>", "xref": "paper", "yref": "paper", "x": 0, "y": 1.02, "xanchor": "left",
            "yanchor": "bottom", "showarrow": False, "bgcolor": color, "font": {"color": "white", "size": 13},
            "borderpad": 5}


def _time_slider(steps: int) -> dict[str, Any]:
    every = max(1, steps // 30)  # label at most ~30 ticks
    return {
        "active": 0, "x": 0.2, "len": 0.8, "y": -0.06, "yanchor": "top", "pad": {"t": 30},
        "currentvalue": {"prefix": "t = ", "font": {"size": 13}},
        "steps": [{"method": "animate", "label": str(t) if t % every == 0 else "",
                   "args": [[str(t)], {"mode": "immediate", "frame": {"duration": 0, "redraw": False},
                                       "transition": {"duration": 0}}]} for t in range(steps)],
    }


def _play_buttons() -> dict[str, Any]:
    play = {"label": "▶ Play", "method": "animate",
            "args": [None, {"frame": {"duration": 350, "redraw": False}, "fromcurrent": True,
                            "transition": {"duration": 0}, "mode": "immediate"}]}
    pause = {"label": "❚❚ Pause", "method": "animate",
             "args": [[None], {"frame": {"duration": 0, "redraw": False}, "mode": "immediate"}]}
    return {"type": "buttons", "direction": "left", "x": 0.0, "y": -0.06, "xanchor": "left", "yanchor": "top",
            "pad": {"t": 35, "r": 10}, "showactive": False, "buttons": [play, pause]}


# ---------------------------------------------------------------- convergence


def convergence_figure(iterations: list[IterationSummary], selected: int | None = None) -> go.Figure:
    """Exact conflicts, residual detections and CC per iteration."""
    if not iterations:
        raise FigureError("no iterations recorded yet: a single joint plan has no convergence")
    xs = [r.index for r in iterations]
    fig = make_subplots(specs=[[{"secondary_y": True}]])
    fig.add_trace(go.Scatter(x=xs, y=[r.n_conflicts for r in iterations], name="exact conflicts",
                             mode="lines+markers", line={"color": _COLLISION, "width": 3}))
    fig.add_trace(go.Scatter(x=xs, y=[r.n_residual for r in iterations],
                             name="residual detections (CS > τ)", mode="lines+markers",
                             line={"color": "#ff9f1c", "dash": "dot", "width": 2}))
    fig.add_trace(go.Scatter(x=xs, y=[r.cc for r in iterations], name="CC",
                             mode="lines+markers", line={"color": "#1f4e79", "width": 2}), secondary_y=True)
    if selected is not None:
        fig.add_vline(x=selected, line={"color": "#999", "dash": "dash"})
    _base_layout(fig, "Convergence per iteration", 340)
    fig.update_xaxes(title="iteration", dtick=1)
    fig.update_yaxes(title="count", rangemode="tozero", secondary_y=False)
    fig.update_yaxes(title="CC = (R* − N) / N", secondary_y=True, showgrid=False)
    fig.update_layout(legend={"orientation": "h", "y": -0.25})
    return fig


# ---------------------------------------------------------------- joint plan matrix (Figure 1b)


def plan_matrix_figure(analysis: Analysis) -> go.Figure:
    """The joint plan Π as an agents x timesteps grid of action names."""
    ids = analysis.agent_ids
    colors = agent_colors(ids)
    actions = _actions(analysis)
    k = len(ACTIONS)
    scale = []
    for idx, color in enumerate(_ACTION_COLORS):
        scale += [[idx / k, color], [(idx + 1) / k, color]]
    fig = go.Figure(go.Heatmap(
        z=actions.tolist(), x=_timesteps(actions.shape[1]), y=list(range(len(ids))), zmin=-0.5, zmax=k - 0.5,
        colorscale=scale, xgap=1, ygap=1,
        text=[[_ACTION_SHORT[ACTIONS[a]] for a in row] for row in actions.tolist()],
        texttemplate="%{text}" if actions.size <= 2500 else None,
        customdata=[[ACTIONS[a] for a in row] for row in actions.tolist()],
        hovertemplate="agent %{y} · t=%{x}<br>%{customdata}<extra></extra>",
        colorbar={"tickvals": list(range(k)), "ticktext": list(ACTIONS), "title": "action"}))
    _base_layout(fig, "Joint plan matrix Π (agents × timesteps)", max(220, 60 + 28 * len(ids)) + 60)
    fig.update_xaxes(title="timestep t", dtick=1 if actions.shape[1] <= 40 else None)
    fig.update_yaxes(tickvals=list(range(len(ids))), ticktext=[_colored(a, colors[a]) for a in ids],
                     autorange="reversed")
    return fig


# ---------------------------------------------------------------- tensor slices (Figure 2)

MAX_SLICES = 12


def tensor_slices_figure(analysis: Analysis) -> go.Figure:
    """Soft-tensor heatmaps T[i, :, :] per agent (actions x timesteps), the first ``MAX_SLICES`` agents."""
    ids = analysis.agent_ids
    colors = agent_colors(ids)
    gamma = analysis.params.gamma
    tensor = soft_tensor(_actions(analysis), gamma)
    shown = ids[:MAX_SLICES]
    cols = min(len(shown), 3)
    rows = -(-len(shown) // cols)
    fig = make_subplots(rows=rows, cols=cols, subplot_titles=[_colored(f"T[{a}, :, :]", colors[a]) for a in shown],
                        horizontal_spacing=0.06, vertical_spacing=min(0.12, 0.5 / rows))
    for i, aid in enumerate(shown):
        fig.add_trace(go.Heatmap(
            z=tensor[i].T.round(4).tolist(), x=_timesteps(tensor.shape[1]), y=list(ACTIONS), zmin=0, zmax=1,
            colorscale="Blues", showscale=i == 0, colorbar={"title": "T(i,t,k)", "len": 0.6} if i == 0 else None,
            name=aid, hovertemplate=f"{aid} · t=%{{x}} · %{{y}}: %{{z:.3f}}<extra></extra>", xgap=1, ygap=1),
            row=i // cols + 1, col=i % cols + 1)
    title = f"Soft tensor slices (γ = {gamma:g})"
    if len(ids) > len(shown):
        title += f": first {len(shown)} of {len(ids)} agents"
    _base_layout(fig, title, 60 + 250 * rows)
    fig.update_yaxes(autorange="reversed", tickfont={"size": 10})
    fig.update_xaxes(title_text="timestep", row=rows)
    return fig


MAX_SLABS = 24


def tensor_3d_figure(analysis: Analysis) -> go.Figure:
    """The whole tensor as stacked slabs: one surface per agent at height i, coloured by T(i, t, k).

    With many agents only the first ``MAX_SLABS`` are stacked."""
    all_ids = analysis.agent_ids
    ids = all_ids[:MAX_SLABS]
    colors = agent_colors(all_ids)
    gamma = analysis.params.gamma
    tensor = soft_tensor(_actions(analysis), gamma)[: len(ids)]
    n, horizon, k = tensor.shape
    ts = _timesteps(horizon)
    fig = go.Figure()
    for i, aid in enumerate(ids):
        fig.add_trace(go.Surface(
            x=ts, y=list(range(k)), z=[[i] * horizon for _ in range(k)], surfacecolor=tensor[i].T.round(4).tolist(),
            cmin=0, cmax=1, colorscale="Blues", showscale=i == 0, colorbar={"title": "T(i,t,k)", "len": 0.6},
            name=aid, opacity=0.9, hovertemplate=f"{aid} · t=%{{x}} · k=%{{y}}<extra></extra>"))
        corners_x = [1, horizon, horizon, 1, 1]
        corners_y = [0, 0, k - 1, k - 1, 0]
        fig.add_trace(go.Scatter3d(x=corners_x, y=corners_y, z=[i] * 5, mode="lines", name=aid,
                                   line={"color": colors[aid], "width": 6}, hoverinfo="skip"))
    title = "Joint plan tensor T (agents × timesteps × actions)"
    if len(all_ids) > len(ids):
        title += f": first {len(ids)} of {len(all_ids)} agents"
    _base_layout(fig, title, 520)
    fig.update_layout(showlegend=False, scene={
        "xaxis": {"title": "timestep"},
        "yaxis": {"title": "action", "tickvals": list(range(k)), "ticktext": list(ACTIONS)},
        "zaxis": {"title": "agent", "tickvals": list(range(n)), "ticktext": ids},
        "aspectmode": "manual", "aspectratio": {"x": 2, "y": 1, "z": 0.8},
        "camera": {"eye": {"x": 1.9, "y": -2.0, "z": 1.2}}})
    return fig


# ---------------------------------------------------------------- residual and conflict scores (Figure 1f)


def residual_figure(analysis: Analysis) -> go.Figure:
    """rho(i, t) = ||E(i, t, :)||, agents x timesteps."""
    ids = analysis.agent_ids
    colors = agent_colors(ids)
    rho = np.asarray(analysis.rho, dtype=float)
    fig = go.Figure(go.Heatmap(z=rho.round(5).tolist(), x=_timesteps(rho.shape[1]), y=list(range(len(ids))),
                               colorscale=_HEAT, colorbar={"title": "ρ(i,t)"}, xgap=1, ygap=1,
                               hovertemplate="agent %{y} · t=%{x}<br>ρ = %{z:.4f}<extra></extra>"))
    _base_layout(fig, "Residual ρ(i,t) = ‖E(i,t,:)‖ (agents × timesteps)", max(220, 60 + 28 * len(ids)) + 60)
    fig.update_xaxes(title="timestep t")
    fig.update_yaxes(tickvals=list(range(len(ids))), ticktext=[_colored(a, colors[a]) for a in ids],
                     autorange="reversed")
    return fig


MAX_PAIRS = 60


def conflict_scores_figure(analysis: Analysis) -> go.Figure:
    """CS(i, j, t) = rho(i,t) rho(j,t) per agent pair over time; cells over tau marked, exact conflicts circled.

    With many agents only the ``MAX_PAIRS`` pairs with the highest peak score are shown.
    """
    ids = analysis.agent_ids
    tau = analysis.params.tau
    rho = np.asarray(analysis.rho, dtype=float)
    n, horizon = rho.shape
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    if not pairs:
        raise FigureError("conflict scores need at least two agents")
    scores = np.array([rho[i] * rho[j] for i, j in pairs])  # (pairs, T)
    if len(pairs) > MAX_PAIRS:
        keep = np.sort(np.argsort(-scores.max(axis=1), kind="stable")[:MAX_PAIRS])
        pairs, scores = [pairs[p] for p in keep], scores[keep]
    labels = [f"{ids[i]}–{ids[j]}" for i, j in pairs]
    ts = _timesteps(horizon)
    zmax = max(float(scores.max()), tau * 1.5, 1e-9)
    fig = go.Figure(go.Heatmap(
        z=scores.round(5).tolist(), x=ts, y=labels, zmin=0, zmax=zmax, colorscale=_HEAT, xgap=1, ygap=1,
        colorbar={"title": "CS", "tickvals": [0, tau, zmax], "ticktext": ["0", f"τ = {tau:g}", f"{zmax:.2f}"]},
        hovertemplate="%{y} · t=%{x}<br>CS = %{z:.4f}<extra></extra>", name="CS"))
    over = np.argwhere(scores > tau)
    fig.add_trace(go.Scatter(x=[ts[t] for _, t in over], y=[labels[p] for p, _ in over], mode="markers",
                             name=f"CS > τ ({len(over)})",
                             marker={"symbol": "x", "size": 9, "color": "#ff9f1c", "line": {"width": 1}}))
    exact = _exact_marks(analysis, ids, labels)
    fig.add_trace(go.Scatter(x=[e[0] for e in exact], y=[e[1] for e in exact], mode="markers",
                             name=f"exact conflicts ({len(exact)})",
                             marker={"symbol": "circle-open", "size": 13, "color": _COLLISION, "line": {"width": 2}}))
    _base_layout(fig, f"Conflict scores CS(i,j,t) = ρ(i,t)·ρ(j,t), τ = {tau:g}", max(240, 80 + 24 * len(labels)) + 60)
    fig.update_xaxes(title="timestep t", range=[0.5, horizon + 0.5])
    fig.update_yaxes(autorange="reversed", type="category")
    fig.update_layout(legend={"orientation": "h", "y": -0.2})
    return fig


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


# ---------------------------------------------------------------- CP rank curve


def rank_curve_figure(analysis: Analysis) -> go.Figure:
    """Relative CP error against the rank R, epsilon marked, R* highlighted."""
    curve = analysis.rank_curve
    if not curve:
        raise FigureError("this iteration has no CP rank curve")
    eps = analysis.params.epsilon
    rank = analysis.cp_rank
    n = analysis.n_agents
    ranks = [p.rank for p in curve]
    errors = [p.error for p in curve]
    fig = go.Figure(go.Scatter(x=ranks, y=errors, mode="lines+markers", name="relative error",
                               line={"color": "#1f4e79", "width": 2}, marker={"size": 8}))
    if rank in ranks:
        fig.add_trace(go.Scatter(x=[rank], y=[errors[ranks.index(rank)]], mode="markers+text", name=f"R* = {rank}",
                                 text=[f"R* = {rank}"], textposition="bottom right",
                                 marker={"symbol": "star", "size": 18, "color": "#ff9f1c",
                                         "line": {"color": "#333", "width": 1}}))
    fig.add_hline(y=eps, line={"color": _COLLISION, "dash": "dash"}, annotation_text=f"ε = {eps:g}",
                  annotation_position="top right")
    fig.add_vline(x=n, line={"color": "#999", "dash": "dot"}, annotation_text=f"N = {n}",
                  annotation_position="top left")
    title = f"CP rank curve: R* = {rank}, CC = {analysis.cc:.3g}"
    _base_layout(fig, title, 340)
    fig.update_xaxes(title="CP rank R", dtick=1 if max(ranks) - min(ranks) <= 30 else None)
    fig.update_yaxes(title="‖T − T_R‖ / ‖T‖", rangemode="tozero")
    fig.update_layout(showlegend=False)
    return fig


# ---------------------------------------------------------------- Tucker


def tucker_factors_figure(analysis: Analysis) -> go.Figure:
    """U (agents x roles), V (timesteps x phases), W (actions x types)."""
    tucker: TuckerSummary = analysis.tucker
    ids = analysis.agent_ids
    colors = agent_colors(ids)
    u, v, w = (np.asarray(factor, dtype=float) for factor in (tucker.U, tucker.V, tucker.W))
    fig = make_subplots(rows=1, cols=3, column_widths=[0.28, 0.44, 0.28], horizontal_spacing=0.1,
                        subplot_titles=["U: agents × roles", "V: timesteps × phases", "W: actions × types"])
    bound = float(max(np.abs(u).max(), np.abs(v).max(), np.abs(w).max(), 1e-9))
    common = {"colorscale": "RdBu", "zmid": 0, "zmin": -bound, "zmax": bound, "xgap": 1, "ygap": 1}
    fig.add_trace(go.Heatmap(z=u.round(4).tolist(), x=[f"role {p + 1}" for p in range(u.shape[1])],
                             y=list(range(len(ids))), colorbar={"title": "loading", "len": 0.8}, name="U",
                             hovertemplate="agent %{y} · %{x}: %{z:.3f}<extra>U</extra>", **common), row=1, col=1)
    fig.add_trace(go.Heatmap(z=v.round(4).tolist(), x=[f"phase {q + 1}" for q in range(v.shape[1])],
                             y=_timesteps(v.shape[0]), showscale=False, name="V",
                             hovertemplate="t=%{y} · %{x}: %{z:.3f}<extra>V</extra>", **common), row=1, col=2)
    fig.add_trace(go.Heatmap(z=w.round(4).tolist(), x=[f"type {s + 1}" for s in range(w.shape[1])],
                             y=list(ACTIONS), showscale=False, name="W",
                             hovertemplate="%{y} · %{x}: %{z:.3f}<extra>W</extra>", **common), row=1, col=3)
    _base_layout(fig, "Tucker factors", max(380, 60 + 14 * v.shape[0]))
    fig.update_yaxes(autorange="reversed")
    fig.update_yaxes(tickvals=list(range(len(ids))), ticktext=[_colored(a, colors[a]) for a in ids], row=1, col=1)
    return fig


def tucker_core_figure(analysis: Analysis) -> go.Figure:
    """The Tucker core G (roles x phases x types), one slice G[:, :, s] per action type."""
    core = np.asarray(analysis.tucker.core, dtype=float)
    types = {t.type: t.actions for t in analysis.tucker.action_types}
    titles = [f"type {s + 1}: {', '.join(types.get(s, [])) or '—'}" for s in range(core.shape[2])]
    fig = make_subplots(rows=1, cols=core.shape[2], subplot_titles=titles, horizontal_spacing=0.08)
    bound = float(max(np.abs(core).max(), 1e-9))
    for s in range(core.shape[2]):
        fig.add_trace(go.Heatmap(
            z=core[:, :, s].round(4).tolist(), x=[f"phase {q + 1}" for q in range(core.shape[1])],
            y=[f"role {p + 1}" for p in range(core.shape[0])], colorscale="RdBu", zmid=0, zmin=-bound, zmax=bound,
            showscale=s == 0, colorbar={"title": "G"}, xgap=1, ygap=1, name=f"G[:,:,{s}]",
            texttemplate="%{z:.2f}", hovertemplate="%{y} · %{x}: %{z:.3f}<extra></extra>"), row=1, col=s + 1)
    _base_layout(fig, "Tucker core slices G[:, :, s]", 320)
    fig.update_yaxes(autorange="reversed")
    fig.update_annotations(font_size=11)
    return fig


# ---------------------------------------------------------------- registry


Builder = Callable[..., go.Figure]


def _of_analysis(builder: Callable[[Analysis], go.Figure]) -> Builder:
    return lambda analysis, instance, iterations, selected, repair: builder(analysis)


FIGURES: dict[str, Builder] = {
    "grid": lambda analysis, instance, iterations, selected, repair: grid_figure(analysis, instance, repair),
    "convergence": lambda analysis, instance, iterations, selected, repair: convergence_figure(iterations, selected),
    "plan_matrix": _of_analysis(plan_matrix_figure),
    "tensor_slices": _of_analysis(tensor_slices_figure),
    "tensor_3d": _of_analysis(tensor_3d_figure),
    "residual": _of_analysis(residual_figure),
    "conflict_scores": _of_analysis(conflict_scores_figure),
    "rank_curve": _of_analysis(rank_curve_figure),
    "tucker_factors": _of_analysis(tucker_factors_figure),
    "tucker_core": _of_analysis(tucker_core_figure),
}
FIGURE_NAMES: tuple[str, ...] = tuple(FIGURES)


def build_figure(name: str, analysis: Analysis, instance: Instance | None = None,
                 iterations: list[IterationSummary] | None = None, repair: RepairReport | None = None,
                 selected: int | None = None) -> go.Figure:
    """The figure ``name`` (one of ``FIGURE_NAMES``) of one analysed joint plan.

    ``iterations`` (the run's summaries) and ``selected`` (the iteration shown) are for the convergence
    figure; ``repair`` labels the grid of final plans that repair changed. Raises ``KeyError`` for an
    unknown name and ``FigureError`` when the data cannot make that figure.
    """
    if name not in FIGURES:
        raise KeyError(name)
    return FIGURES[name](analysis, instance, iterations or [], selected, repair)


def figure_json(fig: go.Figure) -> dict[str, Any]:
    """Plain JSON (``data``, ``layout``, ``frames``) for Plotly.js."""
    return json.loads(fig.to_json())


def encode_json(document: Any) -> bytes:
    """JSON of figures and the data around them, encoded as Plotly encodes its figures."""
    return plotly.io.json.to_json_plotly(document).encode()


def all_figures(analysis: Analysis, instance: Instance | None = None) -> dict[str, dict[str, Any]]:
    """Every figure of a joint plan analysed on its own (all but ``convergence``, which needs a run), by
    name, as JSON; a figure that cannot be built maps to ``{"error": why}``."""
    out: dict[str, dict[str, Any]] = {}
    for name in FIGURE_NAMES:
        if name == "convergence":
            continue
        try:
            out[name] = figure_json(build_figure(name, analysis, instance))
        except FigureError as exc:
            out[name] = {"error": str(exc)}
    return out
