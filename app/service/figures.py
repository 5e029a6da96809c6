"""Plotly figures of a run, built from stored data only (the paper's Figures 1 to 3, for any run).

Every builder is a pure function of one :class:`FigureInputs`: an :class:`~app.core.models.Analysis` (an
iteration's, the final plans', or a pasted plan's), the :class:`~app.core.domain.Instance` for the grid, the
repair report for the grid's badge, the iteration summaries for the convergence figure, every stored
iteration's exact conflicts for the conflict heat map, and optionally one agent to highlight.

Builders return plain Plotly JSON (``data``, ``layout``, ``frames``: dicts and lists of plain numbers and
strings) that any Plotly.js can draw and any test can read. They do not go through ``plotly.graph_objects``:
its validation of every attribute took seconds for a 200-agent grid, plain JSON takes milliseconds.

Scale: the grid is sized to the map (a cell is 12 to 90 pixels); the paths of all agents are a few traces (one
per colour of the palette, agents separated by gaps), starts, pickups and goals one trace each, so a 200-agent
grid stays a few dozen traces. Agents-by-timesteps figures shrink their rows and label every few agents.

Timesteps: positions run over ``t = 0..T`` (``pos(0)`` is the start); the tensor's timestep ``t = 1..T`` is the
action taking an agent from ``pos(t-1)`` to ``pos(t)`` (tensor index ``t-1``).
"""

from __future__ import annotations

import colorsys
import itertools
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import orjson

from app.core.domain import ACTION_INDEX, ACTIONS, Instance
from app.core.models import Analysis, Conflict, RepairReport
from app.core.tensor.encoding import soft_tensor
from app.service.models import IterationSummary

Figure = dict[str, Any]

# The paper's robot colours first (red, blue, green, ...), then evenly spread hues; agents beyond the palette
# reuse its colours (their paths share a trace), and search or a click tells them apart.
_PALETTE = (
    "#d62728",
    "#1f77b4",
    "#2ca02c",
    "#9467bd",
    "#ff7f0e",
    "#17becf",
    "#8c564b",
    "#e377c2",
    "#bcbd22",
    "#7f7f7f",
)
PALETTE_SIZE = 40
_ACTION_COLORS = ("#4c78a8", "#72b7b2", "#54a24b", "#b5d99c", "#f58518", "#e45756", "#e8e8e8")
_ACTION_SHORT = {
    "move-N": "N",
    "move-S": "S",
    "move-E": "E",
    "move-W": "W",
    "pick-up": "P",
    "put-down": "D",
    "wait": "·",
}
_COLLISION = "#d00000"
_OBSTACLE = "#4a4a4a"
_FREE = "#f4f5f7"
_HEAT = "YlGnBu"
_FONT = {"family": "system-ui, -apple-system, Segoe UI, Roboto, sans-serif", "size": 12}
_DIMMED = 0.12  # opacity of the other agents while one is highlighted


class FigureError(ValueError):
    """A figure cannot be built from the given data; ``message`` says why."""


@dataclass(frozen=True)
class FigureInputs:
    """What the figures are built from. ``history`` holds ``(iteration number, its exact conflicts)`` for every
    stored iteration of a run (the heat map's counts; empty: the analysed plan's own conflicts); ``agent`` is
    the id of the agent to highlight."""

    analysis: Analysis | None = None
    instance: Instance | None = None
    iterations: list[IterationSummary] = field(default_factory=list)
    selected: int | None = None
    repair: RepairReport | None = None
    agent: str | None = None
    history: list[tuple[int, list[Conflict]]] = field(default_factory=list)

    def agent_index(self) -> int | None:
        """The position of the highlighted agent in the analysis, None when no agent is highlighted."""
        if self.agent is None:
            return None
        ids = self.analysis.agent_ids
        if self.agent not in ids:
            raise FigureError(f"no agent '{self.agent}' in this plan; its agents are {_listed(ids)}")
        return ids.index(self.agent)


def _palette_color(index: int) -> str:
    if index < len(_PALETTE):
        return _PALETTE[index]
    hue = (index * 0.618033988749895) % 1.0  # golden-ratio steps keep neighbours apart
    r, g, b = colorsys.hls_to_rgb(hue, 0.45, 0.65)
    return f"#{int(r * 255):02x}{int(g * 255):02x}{int(b * 255):02x}"


_COLORS = tuple(_palette_color(i) for i in range(PALETTE_SIZE))


def agent_color(index: int) -> str:
    """The colour of the agent at position ``index`` of the instance: the same in every panel."""
    return _COLORS[index % PALETTE_SIZE]


def agent_colors(agent_ids: list[str]) -> dict[str, str]:
    return {aid: agent_color(i) for i, aid in enumerate(agent_ids)}


def _listed(ids: list[str], limit: int = 8) -> str:
    return ", ".join(ids) if len(ids) <= limit else f"{', '.join(ids[:limit])}, ... ({len(ids)} in all)"


def _colored(aid: str, color: str) -> str:
    return f'<span style="color:{color}"><b>{aid}</b></span>'


def _layout(title: str, height: int, **extra: Any) -> dict[str, Any]:
    return {
        "title": {"text": title, "x": 0.01, "xanchor": "left"},
        "height": height,
        "font": _FONT,
        "margin": {"l": 60, "r": 30, "t": 60, "b": 50},
        "hoverlabel": {"namelength": -1},
        **extra,
    }


def _figure(data: list[dict], layout: dict, frames: list[dict] | None = None) -> Figure:
    figure = {"data": data, "layout": layout}
    if frames is not None:
        figure["frames"] = frames
    return figure


def _rounded(values: Any, digits: int) -> list:
    return np.round(np.asarray(values, dtype=float), digits).tolist()


def _actions(analysis: Analysis) -> np.ndarray:
    return np.array([[ACTION_INDEX[a] for a in row] for row in analysis.actions], dtype=np.int64)


def _timesteps(horizon: int) -> list[int]:
    return list(range(1, horizon + 1))


def _domains(count: int, spacing: float, widths: list[float] | None = None) -> list[list[float]]:
    """Side-by-side axis domains in paper coordinates, ``spacing`` apart, sized by ``widths`` (equal by default)."""
    widths = widths or [1.0] * count
    usable = 1.0 - spacing * (count - 1)
    scale = usable / sum(widths)
    out, start = [], 0.0
    for w in widths:
        out.append([round(start, 4), round(min(1.0, start + w * scale), 4)])
        start += w * scale + spacing
    return out


def _subplot_title(text: str, x_domain: list[float], y_top: float) -> dict[str, Any]:
    return {
        "text": text,
        "x": (x_domain[0] + x_domain[1]) / 2,
        "y": y_top,
        "xref": "paper",
        "yref": "paper",
        "xanchor": "center",
        "yanchor": "bottom",
        "showarrow": False,
        "font": {"size": 12},
    }


# ---------------------------------------------------------------- agents along an axis


def _row_px(n: int) -> int:
    """Pixels per agent row of an agents-by-something heatmap: 28 for a few agents, 6 for hundreds."""
    return int(np.clip(1200 / max(n, 1), 6, 28))


def _agent_axis(ids: list[str], colors: dict[str, str], selected: int | None) -> dict[str, Any]:
    """A category axis of agents (first at the top), labelled every few agents when rows are thin; the
    highlighted agent is always labelled."""
    step = max(1, math.ceil(14 / _row_px(len(ids))))
    shown = [i for i in range(len(ids)) if i % step == 0 or i == selected]
    return {
        "type": "category",
        "autorange": "reversed",
        "tickvals": [ids[i] for i in shown],
        "ticktext": [_colored(ids[i], colors[ids[i]]) for i in shown],
        "tickfont": {"size": 11 if step == 1 else 9},
    }


def _row_highlight(n: int, selected: int, color: str, xref: str = "x domain", yref: str = "y") -> list[dict]:
    """Shapes that veil every agent row but ``selected`` and outline that one."""
    veil = {
        "type": "rect",
        "xref": xref,
        "yref": yref,
        "x0": 0,
        "x1": 1,
        "fillcolor": "white",
        "opacity": 0.7,
        "line": {"width": 0},
        "layer": "above",
    }
    shapes = []
    if selected > 0:
        shapes.append({**veil, "y0": -0.5, "y1": selected - 0.5})
    if selected < n - 1:
        shapes.append({**veil, "y0": selected + 0.5, "y1": n - 0.5})
    shapes.append(
        {
            "type": "rect",
            "xref": xref,
            "yref": yref,
            "x0": 0,
            "x1": 1,
            "y0": selected - 0.5,
            "y1": selected + 0.5,
            "line": {"color": color, "width": 2},
            "layer": "above",
        }
    )
    return shapes


def _agents_shown(n: int, limit: int, selected: int | None) -> list[int]:
    """The first ``limit`` agents, the highlighted one among them."""
    shown = list(range(min(n, limit)))
    if selected is not None and selected not in shown:
        shown = sorted(shown[: limit - 1] + [selected])
    return shown


# ---------------------------------------------------------------- grid (paper Figure 3)


def _cell_px(width: int, height: int) -> int:
    """Pixels per grid cell: the map about 900 pixels across, cells 12 to 90 pixels (wide maps scroll)."""
    return int(np.clip(900 / max(width, height), 12, 90))


def _map_axes(width: int, height: int) -> dict[str, Any]:
    def axis(size: int, title: str, **extra: Any) -> dict[str, Any]:
        return {
            "range": [-0.5, size - 0.5],
            "dtick": 1 if size <= 20 else None,
            "showgrid": False,
            "zeroline": False,
            "constrain": "domain",
            "title": {"text": title},
            **extra,
        }

    return {"xaxis": axis(width, "x"), "yaxis": axis(height, "y", scaleanchor="x", scaleratio=1)}


MIN_WIDTH = 720  # room for the time slider under a small map


def _map_size(width: int, height: int, margin: dict[str, int]) -> dict[str, int]:
    cell = _cell_px(width, height)
    return {
        "width": max(width * cell + margin["l"] + margin["r"], MIN_WIDTH),
        "height": height * cell + margin["t"] + margin["b"],
    }


def grid_figure(inputs: FigureInputs) -> Figure:
    """Obstacles, pickups, goals, every path in its agent's colour, collisions where and when they happen.

    A slider and a play button move through t = 0..T: the agents' markers and the collisions at that
    timestep are animation frames named ``"0" .. "T"`` (frames carry positions only; styling stays on the
    traces). Trace order: obstacles, paths (one trace per palette colour), starts, pickups, goals, all
    collisions (faint), the highlighted agent's traces when one is, then the animated agents and collisions
    at t (the last two). Every point of an agent carries its id as ``customdata``.
    """
    analysis, instance = inputs.analysis, inputs.instance
    if instance is None or not analysis.positions:
        raise FigureError("the grid needs the instance: paste the plan with its instance to see paths and collisions")
    ids = analysis.agent_ids
    selected = inputs.agent_index()
    width, height = instance.grid.width, instance.grid.height
    cell = _cell_px(width, height)
    positions = _positions(analysis)  # (N, T+1, 2)
    dim = selected is not None

    data = [_obstacles_trace(instance.grid.obstacles, width, height)]
    data += _path_traces(ids, positions, cell, dim)
    data += _endpoint_traces(instance, ids, cell, dim)
    collisions = _collisions(analysis, ids)
    data.append(
        {
            "type": "scatter",
            "x": [c["x"] for c in collisions],
            "y": [c["y"] for c in collisions],
            "mode": "markers",
            "name": f"collisions, all t ({len(collisions)})",
            "opacity": 0.45,
            "marker": {
                "symbol": "square-open",
                "size": min(cell * 0.8, 24),
                "color": _COLLISION,
                "line": {"width": 1.5},
            },
            "text": [c["label"] for c in collisions],
            "hoverinfo": "text",
        }
    )
    if selected is not None:
        data += _highlight_traces(instance, ids[selected], positions[selected], cell, collisions)
    first = len(data)
    data += _now_traces(ids, positions, collisions, cell, selected)
    by_time = _by_time(collisions, positions.shape[1])
    xs, ys = positions[:, :, 0].T.tolist(), positions[:, :, 1].T.tolist()  # by timestep
    frames = [
        {"name": str(t), "traces": [first, first + 1], "data": _frame_data(xs[t], ys[t], by_time[t])}
        for t in range(positions.shape[1])
    ]

    legend_room = 190
    margin = {"l": 50, "r": 20 + legend_room, "t": 90, "b": 110}
    subtitle = _vertex_check(analysis)
    if selected is not None:
        mine = sum(ids[selected] in c.agents for c in analysis.conflicts or [])
        subtitle += f"; highlighted {ids[selected]}: {mine} conflict{'' if mine == 1 else 's'} in this plan"
    layout = _layout(
        f"Grid: paths and collisions<br><sup>{subtitle}</sup>",
        0,
        **_map_axes(width, height),
        legend={"orientation": "v", "x": 1.02, "y": 1, "font": {"size": 11}},
        margin=margin,
        annotations=[_badge(analysis, inputs.repair)],
        sliders=[_time_slider(positions.shape[1])],
        updatemenus=[_play_buttons()],
        hovermode="closest",
        dragmode="pan",
    )
    layout.update(_map_size(width, height, margin))
    return _figure(data, layout, frames)


def _vertex_check(analysis: Analysis) -> str:
    """The vertex conflicts counted twice: by the simulator and by the occupancy contraction."""
    return (
        f"vertex conflicts: {analysis.vertex_conflicts} by the simulator, {analysis.occupancy_vertex_conflicts} "
        "by the occupancy contraction Σ<sub>c</sub> O(i,t,c)·O(j,t,c)"
    )


def _path_offsets(n: int) -> np.ndarray:
    """Small per-agent shifts so overlapping paths stay visible side by side."""
    if n == 1:
        return np.zeros(1)
    return np.linspace(-0.18, 0.18, n).round(3)


def _obstacles_trace(obstacles: list, width: int, height: int) -> dict[str, Any]:
    """The map as one heatmap layer: free cells light (their gaps draw the cell grid), obstacles dark; one
    trace whatever the number of cells."""
    z = [[0] * width for _ in range(height)]
    for x, y in obstacles:
        z[y][x] = 1
    return {
        "type": "heatmap",
        "z": z,
        "x0": 0,
        "dx": 1,
        "y0": 0,
        "dy": 1,
        "name": "obstacles",
        "zmin": 0,
        "zmax": 1,
        "colorscale": [[0, _FREE], [0.5, _FREE], [0.5, _OBSTACLE], [1, _OBSTACLE]],
        "showscale": False,
        "hoverinfo": "skip",
        "xgap": 1,
        "ygap": 1,
    }


def _stays(positions: np.ndarray) -> list[tuple[list[int], list[int]]]:
    """Per agent, the first and last t of each stretch it stays on one cell: the points of its drawn path."""
    moved = np.ones(positions.shape[:2], dtype=bool)
    moved[:, 1:] = np.any(positions[:, 1:] != positions[:, :-1], axis=2)
    last = positions.shape[1] - 1
    out = []
    for row in moved:
        starts = np.flatnonzero(row)
        out.append((starts.tolist(), [*(starts[1:] - 1).tolist(), last]))
    return out


def _when(starts: list[int], ends: list[int]) -> list[str]:
    return [f"t={a}" if a == b else f"t={a}–{b}" for a, b in zip(starts, ends)]


def _path_traces(ids: list[str], positions: np.ndarray, cell: int, dim: bool) -> list[dict[str, Any]]:
    """One line trace per palette colour holding the paths of every agent in that colour (gaps between
    agents); each point is a stay on one cell, hovered as ``agent · t=a–b``."""
    offsets = _path_offsets(len(ids))
    stays = _stays(positions)
    groups: dict[int, list[int]] = {}
    for i in range(len(ids)):
        groups.setdefault(i % PALETTE_SIZE, []).append(i)
    traces = []
    for color_index, members in groups.items():
        xs, ys, who, when = [], [], [], []
        for i in members:
            starts, ends = stays[i]
            points = positions[i, starts] + offsets[i]
            xs += points[:, 0].round(3).tolist() + [None]
            ys += points[:, 1].round(3).tolist() + [None]
            who += [ids[i]] * len(starts) + [None]
            when += _when(starts, ends) + [None]
        alone = len(members) == 1
        traces.append(
            {
                "type": "scatter",
                "mode": "lines",
                "x": xs[:-1],
                "y": ys[:-1],
                "customdata": who[:-1],
                "text": when[:-1],
                "name": ids[members[0]] if alone else f"paths in colour {color_index + 1} ({len(members)} agents)",
                "legendgroup": ids[members[0]] if alone else f"colour-{color_index}",
                "showlegend": alone,
                "line": {"color": agent_color(color_index), "width": float(np.clip(cell / 9, 1.5, 3))},
                "opacity": _DIMMED if dim else 0.75,
                "connectgaps": False,
                "hovertemplate": "<b>%{customdata}</b> %{text}<extra></extra>",
            }
        )
    return traces


def _endpoint_traces(instance: Instance, ids: list[str], cell: int, dim: bool) -> list[dict[str, Any]]:
    """Starts, pickups and goals of every agent: one trace each, in the agents' colours."""
    agents = {a.id: a for a in instance.agents}
    colors = [agent_color(i) for i in range(len(ids))]
    opacity = 0.25 if dim else 0.9
    label_goals = len(ids) <= 12 and cell >= 24
    pickups = [(aid, colors[i], p) for i, aid in enumerate(ids) for p in agents[aid].pickups]
    starts = {
        "type": "scatter",
        "mode": "markers",
        "name": "starts",
        "opacity": opacity,
        "x": [agents[a].start[0] for a in ids],
        "y": [agents[a].start[1] for a in ids],
        "customdata": ids,
        "marker": {"symbol": "circle-open", "size": min(cell * 0.55, 26), "color": colors, "line": {"width": 2}},
        "hovertemplate": "<b>%{customdata}</b> start<extra></extra>",
    }
    goals = {
        "type": "scatter",
        "mode": "markers+text" if label_goals else "markers",
        "name": "goals",
        "opacity": opacity,
        "x": [agents[a].goal[0] for a in ids],
        "y": [agents[a].goal[1] for a in ids],
        "customdata": ids,
        "text": [f"G{a}" for a in ids] if label_goals else None,
        "textposition": "top center",
        "textfont": {"color": colors, "size": 10},
        "marker": {
            "symbol": "x-thin",
            "size": min(cell * 0.6, 26),
            "color": colors,
            "line": {"width": 3, "color": colors},
        },
        "hovertemplate": "<b>%{customdata}</b> goal<extra></extra>",
    }
    traces = [starts]
    if pickups:
        traces.append(
            {
                "type": "scatter",
                "mode": "markers",
                "name": "pickups",
                "opacity": opacity,
                "x": [p[2][0] for p in pickups],
                "y": [p[2][1] for p in pickups],
                "customdata": [p[0] for p in pickups],
                "marker": {
                    "symbol": "diamond",
                    "size": min(cell * 0.5, 22),
                    "color": [p[1] for p in pickups],
                    "line": {"color": "white", "width": 1},
                },
                "hovertemplate": "<b>%{customdata}</b> pickup<extra></extra>",
            }
        )
    traces.append(goals)
    return traces


def _highlight_traces(
    instance: Instance, aid: str, path: np.ndarray, cell: int, collisions: list[dict[str, Any]]
) -> list[dict[str, Any]]:
    """The highlighted agent drawn over everything: its whole path, its start, pickups, goal and collisions."""
    agent = next(a for a in instance.agents if a.id == aid)
    color = agent_color([a.id for a in instance.agents].index(aid))
    starts, ends = _stays(path[None])[0]
    xs, ys = path[starts, 0].tolist(), path[starts, 1].tolist()
    when = _when(starts, ends)
    marks_x = [agent.start[0], *[p[0] for p in agent.pickups], agent.goal[0]]
    marks_y = [agent.start[1], *[p[1] for p in agent.pickups], agent.goal[1]]
    labels = ["start", *[f"pickup {k + 1}" for k in range(len(agent.pickups))], "goal"]
    mine = [c for c in collisions if aid in c["agents"]]
    width = float(np.clip(cell / 5, 3, 6))
    return [
        {
            "type": "scatter",
            "mode": "lines",
            "x": xs,
            "y": ys,
            "name": f"{aid} (outline)",
            "showlegend": False,
            "legendgroup": "highlight",
            "line": {"color": "white", "width": width + 4},
            "hoverinfo": "skip",
        },
        {
            "type": "scatter",
            "mode": "lines+markers",
            "x": xs,
            "y": ys,
            "name": f"{aid} path",
            "text": when,
            "customdata": [aid] * len(xs),
            "line": {"color": color, "width": width},
            "marker": {"size": width + 2, "color": color},
            "legendgroup": "highlight",
            "hovertemplate": "<b>%{customdata}</b> %{text}<extra></extra>",
        },
        {
            "type": "scatter",
            "mode": "markers+text",
            "x": marks_x,
            "y": marks_y,
            "text": labels,
            "name": f"{aid} start, pickups, goal",
            "customdata": [aid] * len(labels),
            "textposition": "top center",
            "textfont": {"color": color, "size": 12},
            "marker": {
                "symbol": ["circle-open", *["diamond"] * len(agent.pickups), "x-thin"],
                "size": min(cell * 0.8, 30),
                "color": color,
                "line": {"width": 3, "color": color},
            },
            "legendgroup": "highlight",
            "hovertemplate": "<b>%{customdata}</b> %{text}<extra></extra>",
        },
        {
            "type": "scatter",
            "mode": "markers",
            "x": [c["x"] for c in mine],
            "y": [c["y"] for c in mine],
            "name": f"{aid} collisions ({len(mine)})",
            "text": [c["label"] for c in mine],
            "hoverinfo": "text",
            "marker": {"symbol": "square-open", "size": min(cell, 30), "color": _COLLISION, "line": {"width": 3}},
        },
    ]


def _collisions(analysis: Analysis, ids: list[str]) -> list[dict[str, Any]]:
    """Where each exact conflict is drawn: a vertex at its cell at t; a swap between the cells, at t and t+1."""
    index = {aid: i for i, aid in enumerate(ids)}
    positions = analysis.positions
    last = len(positions[0]) - 1
    out = []
    for c in analysis.conflicts or []:
        a, b = c.agents
        t = c.t
        if c.kind == "swap":
            path = positions[index[a]]
            (x0, y0), (x1, y1) = path[t], path[min(t + 1, last)]
            x, y = (x0 + x1) / 2, (y0 + y1) / 2
            times = (t, t + 1)
        else:
            x, y = c.cell
            times = (t,)
        out.append(
            {
                "x": x,
                "y": y,
                "times": times,
                "kind": c.kind,
                "agents": (a, b),
                "label": f"{c.kind} {a}–{b} at ({c.cell[0]},{c.cell[1]}) t={t}",
            }
        )
    return out


def _positions(analysis: Analysis) -> np.ndarray:
    """The positions as an (N, T+1, 2) array (read flat: far faster than from nested lists)."""
    n, steps = len(analysis.positions), len(analysis.positions[0])
    flat = itertools.chain.from_iterable(itertools.chain.from_iterable(analysis.positions))
    return np.fromiter(flat, dtype=np.int64, count=n * steps * 2).reshape(n, steps, 2)


def _now_traces(
    ids: list[str], positions: np.ndarray, collisions: list[dict[str, Any]], cell: int, selected: int | None
) -> list[dict[str, Any]]:
    """The two animated traces at t = 0: every agent's marker, and the collisions at t."""
    n = len(ids)
    size = float(np.clip(cell * 0.75, 6, 26))
    marker: dict[str, Any] = {
        "size": size,
        "color": [agent_color(i) for i in range(n)],
        "line": {"color": "white", "width": 1.5 if cell >= 20 else 0.5},
    }
    if selected is not None:
        marker["opacity"] = [1.0 if i == selected else 0.3 for i in range(n)]
        marker["size"] = [size * 1.6 if i == selected else size for i in range(n)]
        marker["line"] = {
            "color": ["black" if i == selected else "white" for i in range(n)],
            "width": [3 if i == selected else 0.5 for i in range(n)],
        }
    labelled = n <= PALETTE_SIZE and cell >= 24
    frame = _frame_data(
        positions[:, 0, 0].tolist(), positions[:, 0, 1].tolist(), [c for c in collisions if 0 in c["times"]]
    )
    agents_now = {
        "type": "scatter",
        **frame[0],
        "mode": "markers+text" if labelled else "markers",
        "name": "agents at t",
        "customdata": ids,
        "text": ids if labelled else None,
        "textposition": "middle center",
        "textfont": {"color": "white", "size": 9},
        "marker": marker,
        "hovertemplate": "<b>%{customdata}</b> at (%{x}, %{y})<extra></extra>",
    }
    collisions_now = {
        "type": "scatter",
        **frame[1],
        "mode": "markers",
        "name": "collision at t",
        "hoverinfo": "text",
        "marker": {"symbol": "square-open", "size": min(cell * 1.3, 38), "color": _COLLISION, "line": {"width": 4}},
    }
    return [agents_now, collisions_now]


def _by_time(collisions: list[dict[str, Any]], steps: int) -> list[list[dict[str, Any]]]:
    out: list[list[dict[str, Any]]] = [[] for _ in range(steps)]
    for c in collisions:
        for t in c["times"]:
            if t < steps:
                out[t].append(c)
    return out


def _frame_data(xs: list[int], ys: list[int], now: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """What a frame changes: the agents' positions at its t and the collisions ``now`` (those at t)."""
    return [
        {"x": xs, "y": ys},
        {"x": [c["x"] for c in now], "y": [c["y"] for c in now], "text": [c["label"] for c in now]},
    ]


def _badge(analysis: Analysis, repair: RepairReport | None) -> dict[str, Any]:
    """What the plan shown is: conflict-free by the loop (CONVERGED), conflict-free after repair (REPAIRED), or
    not conflict-free; and, conflict-free, how many tasks it leaves undone (amber then, not green)."""
    n = len(analysis.conflicts or [])
    vertex, swap = analysis.vertex_conflicts or 0, analysis.swap_conflicts or 0
    repaired = bool(repair and repair.changed_agents)
    agents_done = analysis.success.agents if analysis.success else {}
    undone = sum(not done for done in agents_done.values())
    if n:
        text, color = f"NOT CONFLICT-FREE · {n} conflict(s): {vertex} vertex, {swap} swap", "#c62828"
    else:
        text, color = ("REPAIRED" if repaired else "CONVERGED") + " · 0 conflicts", "#1a7f37"
        if undone:
            text, color = text + f" · {undone} of {len(agents_done)} tasks not done", "#9a6700"
    if repaired:
        changed = repair.changed_agents
        who = ", ".join(changed) if len(changed) <= 6 else f"{len(changed)} agents"
        costs = f"{repair.sum_of_costs_before} → {repair.sum_of_costs_after}"
        text += f"  |  repair ({repair.method}) changed {who}: cost {costs}"
    return {
        "text": f"<b>{text}</b>",
        "xref": "paper",
        "yref": "paper",
        "x": 0,
        "y": 1.02,
        "xanchor": "left",
        "yanchor": "bottom",
        "showarrow": False,
        "bgcolor": color,
        "font": {"color": "white", "size": 13},
        "borderpad": 5,
    }


def _time_slider(steps: int) -> dict[str, Any]:
    every = max(1, steps // 30)  # label at most ~30 ticks
    return {
        "active": 0,
        "x": 0.2,
        "len": 0.8,
        "y": 0,
        "yanchor": "top",
        "pad": {"t": 45},
        "currentvalue": {"prefix": "t = ", "font": {"size": 13}},
        "steps": [
            {
                "method": "animate",
                "label": str(t) if t % every == 0 else "",
                "args": [
                    [str(t)],
                    {"mode": "immediate", "frame": {"duration": 0, "redraw": False}, "transition": {"duration": 0}},
                ],
            }
            for t in range(steps)
        ],
    }


def _play_buttons() -> dict[str, Any]:
    play = {
        "label": "▶ Play",
        "method": "animate",
        "args": [
            None,
            {
                "frame": {"duration": 350, "redraw": False},
                "fromcurrent": True,
                "transition": {"duration": 0},
                "mode": "immediate",
            },
        ],
    }
    pause = {
        "label": "❚❚ Pause",
        "method": "animate",
        "args": [[None], {"frame": {"duration": 0, "redraw": False}, "mode": "immediate"}],
    }
    return {
        "type": "buttons",
        "direction": "left",
        "x": 0.0,
        "y": 0,
        "xanchor": "left",
        "yanchor": "top",
        "pad": {"t": 50, "r": 10},
        "showactive": False,
        "buttons": [play, pause],
    }


# ---------------------------------------------------------------- conflict heat map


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
    if selected is not None and analysis.positions:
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


# ---------------------------------------------------------------- convergence


def convergence_figure(inputs: FigureInputs) -> Figure:
    """Exact conflicts, residual detections and CC per iteration."""
    iterations = inputs.iterations
    if not iterations:
        raise FigureError("no iterations recorded yet: a single joint plan has no convergence")
    xs = [r.index for r in iterations]
    data = [
        {
            "type": "scatter",
            "x": xs,
            "y": [r.n_conflicts for r in iterations],
            "name": "exact conflicts",
            "mode": "lines+markers",
            "line": {"color": _COLLISION, "width": 3},
        },
        {
            "type": "scatter",
            "x": xs,
            "y": [r.n_residual for r in iterations],
            "name": "residual detections (CS > τ)",
            "mode": "lines+markers",
            "line": {"color": "#ff9f1c", "dash": "dot", "width": 2},
        },
        {
            "type": "scatter",
            "x": xs,
            "y": [r.cc for r in iterations],
            "name": "CC",
            "yaxis": "y2",
            "mode": "lines+markers",
            "line": {"color": "#1f4e79", "width": 2},
        },
    ]
    shapes = []
    if inputs.selected is not None:
        shapes.append(
            {
                "type": "line",
                "xref": "x",
                "yref": "paper",
                "x0": inputs.selected,
                "x1": inputs.selected,
                "y0": 0,
                "y1": 1,
                "line": {"color": "#999", "dash": "dash"},
            }
        )
    layout = _layout(
        "Convergence per iteration",
        340,
        shapes=shapes,
        legend={"orientation": "h", "y": -0.25},
        xaxis={"title": {"text": "iteration"}, "dtick": 1},
        yaxis={"title": {"text": "count"}, "rangemode": "tozero"},
        yaxis2={"title": {"text": "CC = (R* − N) / N"}, "overlaying": "y", "side": "right", "showgrid": False},
    )
    return _figure(data, layout)


# ---------------------------------------------------------------- joint plan matrix (Figure 1b)


def plan_matrix_figure(inputs: FigureInputs) -> Figure:
    """The joint plan Π as an agents x timesteps grid of actions, one colour per action, named in the legend."""
    analysis = inputs.analysis
    ids = analysis.agent_ids
    colors = agent_colors(ids)
    selected = inputs.agent_index()
    actions = _actions(analysis)
    k = len(ACTIONS)
    scale = []
    for idx, color in enumerate(_ACTION_COLORS):
        scale += [[idx / k, color], [(idx + 1) / k, color]]
    small = actions.size <= 2500
    heat = {
        "type": "heatmap",
        "z": actions.tolist(),
        "x": _timesteps(actions.shape[1]),
        "y": ids,
        "zmin": -0.5,
        "zmax": k - 0.5,
        "colorscale": scale,
        "showscale": False,
        "xgap": 1,
        "ygap": 1 if small else 0,
        "customdata": [[ACTIONS[a] for a in row] for row in actions.tolist()],
        "name": "actions",
        "hovertemplate": "<b>%{y}</b> · t=%{x}<br>%{customdata}<extra></extra>",
    }
    if small:
        heat["text"] = [[_ACTION_SHORT[ACTIONS[a]] for a in row] for row in actions.tolist()]
        heat["texttemplate"] = "%{text}"
    legend = [
        {
            "type": "scatter",
            "x": [None],
            "y": [None],
            "mode": "markers",
            "name": f"{_ACTION_SHORT[a]} {a}",
            "legendgroup": a,
            "showlegend": True,
            "hoverinfo": "skip",
            "marker": {
                "symbol": "square",
                "size": 14,
                "color": _ACTION_COLORS[i],
                "line": {"color": "#999", "width": 1},
            },
        }
        for i, a in enumerate(ACTIONS)
    ]
    layout = _layout(
        "Joint plan matrix Π (agents × timesteps)",
        130 + _row_px(len(ids)) * len(ids),
        margin={"l": 70, "r": 30, "t": 100, "b": 50},
        legend={
            "orientation": "h",
            "x": 0,
            "y": 1.0,
            "yanchor": "bottom",
            "title": {"text": "action"},
            "itemclick": False,
            "itemdoubleclick": False,
        },
        xaxis={"title": {"text": "timestep t"}, "dtick": 1 if actions.shape[1] <= 40 else None, "showgrid": False},
        yaxis=_agent_axis(ids, colors, selected),
    )
    if selected is not None:
        layout["shapes"] = _row_highlight(len(ids), selected, colors[ids[selected]])
    return _figure([heat, *legend], layout)


# ---------------------------------------------------------------- tensor slices (Figure 2)

MAX_SLICES = 12


def tensor_slices_figure(inputs: FigureInputs) -> Figure:
    """Soft-tensor heatmaps T[i, :, :] per agent (actions x timesteps): the first ``MAX_SLICES`` agents, the
    highlighted one among them."""
    analysis = inputs.analysis
    ids = analysis.agent_ids
    colors = agent_colors(ids)
    gamma = analysis.params.gamma
    selected = inputs.agent_index()
    shown = _agents_shown(len(ids), MAX_SLICES, selected)
    tensor = soft_tensor(_actions(analysis)[shown], gamma)
    cols = min(len(shown), 3)
    rows = -(-len(shown) // cols)
    vspace = min(0.12, 0.5 / rows)
    xdoms = _domains(cols, 0.06)
    ydoms = _domains(rows, vspace)[::-1]  # row 1 at the top
    data, annotations, layout = [], [], {}
    for k, i in enumerate(shown):
        aid = ids[i]
        row, col = divmod(k, cols)
        suffix = "" if k == 0 else str(k + 1)
        layout[f"xaxis{suffix}"] = {
            "domain": xdoms[col],
            "anchor": f"y{suffix}",
            **({"title": {"text": "timestep"}} if row == rows - 1 else {}),
        }
        layout[f"yaxis{suffix}"] = {
            "domain": ydoms[row],
            "anchor": f"x{suffix}",
            "autorange": "reversed",
            "tickfont": {"size": 10},
        }
        data.append(
            {
                "type": "heatmap",
                "z": _rounded(tensor[k].T, 4),
                "x": _timesteps(tensor.shape[1]),
                "y": list(ACTIONS),
                "zmin": 0,
                "zmax": 1,
                "colorscale": "Blues",
                "showscale": k == 0,
                "colorbar": {"title": {"text": "T(i,t,k)"}, "len": 0.6} if k == 0 else None,
                "name": aid,
                "xaxis": f"x{suffix}",
                "yaxis": f"y{suffix}",
                "xgap": 1,
                "ygap": 1,
                "hovertemplate": f"{aid} · t=%{{x}} · %{{y}}: %{{z:.3f}}<extra></extra>",
            }
        )
        title = _colored(f"T[{aid}, :, :]", colors[aid])
        annotations.append(_subplot_title(f"▶ {title} ◀" if i == selected else title, xdoms[col], ydoms[row][1]))
    title = f"Soft tensor slices (γ = {gamma:g})"
    if len(ids) > len(shown):
        title += f": {len(shown)} of {len(ids)} agents"
    return _figure(data, _layout(title, 60 + 250 * rows, annotations=annotations, **layout))


MAX_SLABS = 12


def tensor_3d_figure(inputs: FigureInputs) -> Figure:
    """The whole tensor as stacked slabs: agent i's slab at height i, coloured by T(i, t, k), outlined in the
    agent's colour.

    With many agents only ``MAX_SLABS`` are stacked (the first ones, the highlighted one among them). The slabs
    share one surface and the outlines one line trace (the highlighted agent's slab and outline get their own):
    in software WebGL each 3D trace costs about half a second to draw, so one trace per agent took seconds."""
    analysis = inputs.analysis
    all_ids = analysis.agent_ids
    selected = inputs.agent_index()
    shown = _agents_shown(len(all_ids), MAX_SLABS, selected)
    gamma = analysis.params.gamma
    tensor = soft_tensor(_actions(analysis)[shown], gamma)
    _, horizon, k = tensor.shape
    others = [level for level, i in enumerate(shown) if i != selected]
    mine = [level for level, i in enumerate(shown) if i == selected]
    data = []
    for levels, opacity in ((others, 0.35 if mine else 0.9), (mine, 0.9)):
        if levels:
            data.append(
                _slabs_surface(tensor, levels, [all_ids[shown[level]] for level in levels], opacity, showscale=not data)
            )
    for levels, width in ((others, 6), (mine, 12)):
        if levels:
            data.append(_slab_outlines(levels, [agent_color(shown[level]) for level in levels], horizon, k, width))
    title = "Joint plan tensor T (agents × timesteps × actions)"
    if len(all_ids) > len(shown):
        title += f": {len(shown)} of {len(all_ids)} agents"
    layout = _layout(
        title,
        520,
        showlegend=False,
        scene={
            "xaxis": {"title": {"text": "timestep"}},
            "yaxis": {"title": {"text": "action"}, "tickvals": list(range(k)), "ticktext": list(ACTIONS)},
            "zaxis": {
                "title": {"text": "agent"},
                "tickvals": list(range(len(shown))),
                "ticktext": [all_ids[i] for i in shown],
            },
            "aspectmode": "manual",
            "aspectratio": {"x": 2, "y": 1, "z": 0.8},
            "camera": {"eye": {"x": 1.9, "y": -2.0, "z": 1.2}},
        },
    )
    return _figure(data, layout)


def _slabs_surface(
    tensor: np.ndarray, levels: list[int], ids: list[str], opacity: float, showscale: bool
) -> dict[str, Any]:
    """One parametric surface holding the slabs at ``levels`` (tensor index = height): per slab, one row of
    vertices per action (x = t, y = action, z = the level), a row of nulls between slabs so they do not join."""
    _, horizon, k = tensor.shape
    ts = _timesteps(horizon)
    gap = [None] * horizon
    x, y, z, color, text = [], [], [], [], []
    for n, (level, aid) in enumerate(zip(levels, ids)):
        if n:
            for rows in (x, y, z, color, text):
                rows.append(gap)
        x += [ts] * k
        y += [[a] * horizon for a in range(k)]
        z += [[level] * horizon] * k
        color += _rounded(tensor[level].T, 4)
        text += [[aid] * horizon] * k
    return {
        "type": "surface",
        "x": x,
        "y": y,
        "z": z,
        "surfacecolor": color,
        "text": text,
        "cmin": 0,
        "cmax": 1,
        "colorscale": "Blues",
        "showscale": showscale,
        "colorbar": {"title": {"text": "T(i,t,k)"}, "len": 0.6},
        "opacity": opacity,
        "name": ids[0] if len(ids) == 1 else "agents",
        "hovertemplate": "%{text} · t=%{x} · k=%{y}<extra></extra>",
    }


def _slab_outlines(levels: list[int], colors: list[str], horizon: int, k: int, width: float) -> dict[str, Any]:
    """The rectangles around the slabs at ``levels``, in one line trace (nulls between them), each in its colour."""
    x, y, z, color = [], [], [], []
    for level, c in zip(levels, colors):
        x += [1, horizon, horizon, 1, 1, None]
        y += [0, 0, k - 1, k - 1, 0, None]
        z += [level] * 5 + [None]
        color += [c] * 6
    return {
        "type": "scatter3d",
        "mode": "lines",
        "x": x[:-1],
        "y": y[:-1],
        "z": z[:-1],
        "hoverinfo": "skip",
        "name": "outlines",
        "line": {"color": color[:-1], "width": width},
        "connectgaps": False,
    }


# ---------------------------------------------------------------- residual and conflict scores (Figure 1f)


def _needs_cp(analysis) -> None:
    """Refuse a figure of the CP decomposition for an analysis that has none (its message says why)."""
    if analysis.cp_search == "skipped":
        raise FigureError(f"no CP decomposition for these plans: {analysis.cp_rank_message}")


def residual_figure(inputs: FigureInputs) -> Figure:
    """rho(i, t) = ||E(i, t, :)||, agents x timesteps."""
    analysis = inputs.analysis
    _needs_cp(analysis)
    ids = analysis.agent_ids
    colors = agent_colors(ids)
    selected = inputs.agent_index()
    rho = np.asarray(analysis.rho, dtype=float)
    heat = {
        "type": "heatmap",
        "z": _rounded(rho, 5),
        "x": _timesteps(rho.shape[1]),
        "y": ids,
        "colorscale": _HEAT,
        "colorbar": {"title": {"text": "ρ(i,t)"}},
        "xgap": 1,
        "ygap": 1 if len(ids) <= 60 else 0,
        "hovertemplate": "<b>%{y}</b> · t=%{x}<br>ρ = %{z:.4f}<extra></extra>",
    }
    layout = _layout(
        "Residual ρ(i,t) = ‖E(i,t,:)‖ (agents × timesteps)",
        120 + _row_px(len(ids)) * len(ids),
        margin={"l": 70, "r": 30, "t": 60, "b": 50},
        xaxis={"title": {"text": "timestep t"}},
        yaxis=_agent_axis(ids, colors, selected),
    )
    if selected is not None:
        layout["shapes"] = _row_highlight(len(ids), selected, colors[ids[selected]])
    return _figure([heat], layout)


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
        peak = np.zeros((n, n))
        for column in rho.T:  # one outer product per timestep: memory N x N
            np.maximum(peak, np.multiply.outer(column, column), out=peak)
        first, second = np.nonzero(np.arange(n)[:, None] < np.arange(n)[None, :])
        values = peak[first, second]
    lo, hi = np.minimum(first, second), np.maximum(first, second)
    best = np.lexsort((hi, lo, -values))[:limit]
    return sorted(zip(lo[best].tolist(), hi[best].tolist()))


def conflict_scores_figure(inputs: FigureInputs) -> Figure:
    """CS(i, j, t) = rho(i,t) rho(j,t) per agent pair over time; cells over tau marked, exact conflicts circled.

    With many agents only the ``MAX_PAIRS`` pairs with the highest peak score are shown (with a highlighted
    agent: its pairs).
    """
    analysis = inputs.analysis
    _needs_cp(analysis)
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


# ---------------------------------------------------------------- CP rank curve


def rank_curve_figure(inputs: FigureInputs) -> Figure:
    """Relative CP error against the rank R, epsilon marked, R* highlighted."""
    analysis = inputs.analysis
    _needs_cp(analysis)
    curve = analysis.rank_curve
    if not curve:
        raise FigureError("this iteration has no CP rank curve")
    eps = analysis.params.epsilon
    rank = analysis.cp_rank
    n = analysis.n_agents
    ranks = [p.rank for p in curve]
    errors = [p.error for p in curve]
    data = [
        {
            "type": "scatter",
            "x": ranks,
            "y": errors,
            "mode": "lines+markers",
            "name": "relative error",
            "line": {"color": "#1f4e79", "width": 2},
            "marker": {"size": 8},
        }
    ]
    if rank in ranks:
        data.append(
            {
                "type": "scatter",
                "x": [rank],
                "y": [errors[ranks.index(rank)]],
                "mode": "markers+text",
                "name": f"R* = {rank}",
                "text": [f"R* = {rank}"],
                "textposition": "bottom right",
                "marker": {"symbol": "star", "size": 18, "color": "#ff9f1c", "line": {"color": "#333", "width": 1}},
            }
        )
    shapes = [
        {
            "type": "line",
            "xref": "paper",
            "yref": "y",
            "x0": 0,
            "x1": 1,
            "y0": eps,
            "y1": eps,
            "line": {"color": _COLLISION, "dash": "dash"},
        },
        {
            "type": "line",
            "xref": "x",
            "yref": "paper",
            "x0": n,
            "x1": n,
            "y0": 0,
            "y1": 1,
            "line": {"color": "#999", "dash": "dot"},
        },
    ]
    annotations = [
        {
            "text": f"ε = {eps:g}",
            "xref": "paper",
            "yref": "y",
            "x": 1,
            "y": eps,
            "xanchor": "right",
            "yanchor": "bottom",
            "showarrow": False,
        },
        {
            "text": f"N = {n}",
            "xref": "x",
            "yref": "paper",
            "x": n,
            "y": 1,
            "xanchor": "right",
            "yanchor": "top",
            "showarrow": False,
        },
    ]
    layout = _layout(
        f"CP rank curve: R* = {rank}, CC = {analysis.cc:.3g}",
        340,
        shapes=shapes,
        annotations=annotations,
        showlegend=False,
        xaxis={"title": {"text": "CP rank R"}, "dtick": 1 if max(ranks) - min(ranks) <= 30 else None},
        yaxis={"title": {"text": "‖T − T_R‖ / ‖T‖"}, "rangemode": "tozero"},
    )
    return _figure(data, layout)


# ---------------------------------------------------------------- Tucker


def tucker_factors_figure(inputs: FigureInputs) -> Figure:
    """U (agents x roles), V (timesteps x phases), W (actions x types)."""
    analysis = inputs.analysis
    tucker = analysis.tucker
    ids = analysis.agent_ids
    colors = agent_colors(ids)
    selected = inputs.agent_index()
    u, v, w = (np.asarray(factor, dtype=float) for factor in (tucker.U, tucker.V, tucker.W))
    doms = _domains(3, 0.1, [0.28, 0.44, 0.28])
    bound = float(max(np.abs(u).max(), np.abs(v).max(), np.abs(w).max(), 1e-9))
    common = {"type": "heatmap", "colorscale": "RdBu", "zmid": 0, "zmin": -bound, "zmax": bound, "xgap": 1, "ygap": 1}
    data = [
        {
            **common,
            "z": _rounded(u, 4),
            "x": [f"role {p + 1}" for p in range(u.shape[1])],
            "y": ids,
            "colorbar": {"title": {"text": "loading"}, "len": 0.8},
            "name": "U",
            "ygap": 1 if len(ids) <= 60 else 0,
            "hovertemplate": "<b>%{y}</b> · %{x}: %{z:.3f}<extra>U</extra>",
        },
        {
            **common,
            "z": _rounded(v, 4),
            "x": [f"phase {q + 1}" for q in range(v.shape[1])],
            "y": _timesteps(v.shape[0]),
            "showscale": False,
            "name": "V",
            "xaxis": "x2",
            "yaxis": "y2",
            "hovertemplate": "t=%{y} · %{x}: %{z:.3f}<extra>V</extra>",
        },
        {
            **common,
            "z": _rounded(w, 4),
            "x": [f"type {s + 1}" for s in range(w.shape[1])],
            "y": list(ACTIONS),
            "showscale": False,
            "name": "W",
            "xaxis": "x3",
            "yaxis": "y3",
            "hovertemplate": "%{y} · %{x}: %{z:.3f}<extra>W</extra>",
        },
    ]
    height = max(380, 60 + 14 * v.shape[0], 120 + _row_px(len(ids)) * len(ids))
    titles = ["U: agents × roles", "V: timesteps × phases", "W: actions × types"]
    layout = _layout(
        "Tucker factors",
        height,
        annotations=[_subplot_title(t, d, 1.0) for t, d in zip(titles, doms)],
        xaxis={"domain": doms[0], "anchor": "y"},
        yaxis={**_agent_axis(ids, colors, selected), "anchor": "x"},
        xaxis2={"domain": doms[1], "anchor": "y2"},
        yaxis2={"autorange": "reversed", "anchor": "x2"},
        xaxis3={"domain": doms[2], "anchor": "y3"},
        yaxis3={"autorange": "reversed", "anchor": "x3"},
    )
    if selected is not None:
        layout["shapes"] = _row_highlight(len(ids), selected, colors[ids[selected]])
    return _figure(data, layout)


def tucker_core_figure(inputs: FigureInputs) -> Figure:
    """The Tucker core G (roles x phases x types), one slice G[:, :, s] per action type."""
    analysis = inputs.analysis
    core = np.asarray(analysis.tucker.core, dtype=float)
    types = {t.type: t.actions for t in analysis.tucker.action_types}
    slices = core.shape[2]
    doms = _domains(slices, 0.08)
    bound = float(max(np.abs(core).max(), 1e-9))
    data, layout = [], {}
    for s in range(slices):
        suffix = "" if s == 0 else str(s + 1)
        layout[f"xaxis{suffix}"] = {"domain": doms[s], "anchor": f"y{suffix}"}
        layout[f"yaxis{suffix}"] = {"autorange": "reversed", "anchor": f"x{suffix}"}
        data.append(
            {
                "type": "heatmap",
                "z": _rounded(core[:, :, s], 4),
                "x": [f"phase {q + 1}" for q in range(core.shape[1])],
                "y": [f"role {p + 1}" for p in range(core.shape[0])],
                "colorscale": "RdBu",
                "zmid": 0,
                "zmin": -bound,
                "zmax": bound,
                "showscale": s == 0,
                "colorbar": {"title": {"text": "G"}},
                "xgap": 1,
                "ygap": 1,
                "name": f"G[:,:,{s}]",
                "xaxis": f"x{suffix}",
                "yaxis": f"y{suffix}",
                "texttemplate": "%{z:.2f}",
                "hovertemplate": "%{y} · %{x}: %{z:.3f}<extra></extra>",
            }
        )
    titles = [f"type {s + 1}: {', '.join(types.get(s, [])) or '—'}" for s in range(slices)]
    annotations = [{**_subplot_title(t, d, 1.0), "font": {"size": 11}} for t, d in zip(titles, doms)]
    return _figure(data, _layout("Tucker core slices G[:, :, s]", 320, annotations=annotations, **layout))


# ---------------------------------------------------------------- registry


Builder = Callable[[FigureInputs], Figure]

FIGURES: dict[str, Builder] = {
    "grid": grid_figure,
    "conflict_heatmap": conflict_heatmap_figure,
    "convergence": convergence_figure,
    "plan_matrix": plan_matrix_figure,
    "tensor_slices": tensor_slices_figure,
    "tensor_3d": tensor_3d_figure,
    "residual": residual_figure,
    "conflict_scores": conflict_scores_figure,
    "rank_curve": rank_curve_figure,
    "tucker_factors": tucker_factors_figure,
    "tucker_core": tucker_core_figure,
}
FIGURE_NAMES: tuple[str, ...] = tuple(FIGURES)
WITHOUT_ANALYSIS = frozenset({"convergence"})  # built from the run's iteration summaries alone
NEEDS_HISTORY = frozenset({"conflict_heatmap"})  # reads every stored iteration's exact conflicts
AGENT_FIGURES = frozenset(
    {
        "grid",
        "conflict_heatmap",
        "plan_matrix",
        "tensor_slices",
        "tensor_3d",
        "residual",
        "conflict_scores",
        "tucker_factors",
    }
)  # those that highlight an agent


def build_figure(name: str, inputs: FigureInputs) -> Figure:
    """The figure ``name`` (one of ``FIGURE_NAMES``) built from ``inputs``.

    Raises ``KeyError`` for an unknown name and ``FigureError`` when the data cannot make that figure (or the
    highlighted agent is not in the plan).
    """
    if name not in FIGURES:
        raise KeyError(name)
    return FIGURES[name](inputs)


def encode_json(document: Any) -> bytes:
    """JSON of figures and the data around them (NaN becomes null, numpy arrays become lists)."""
    return orjson.dumps(document, option=orjson.OPT_SERIALIZE_NUMPY)


def figure_json(figure: Figure) -> dict[str, Any]:
    """The figure as Plotly.js receives it (through JSON)."""
    return json.loads(encode_json(figure))


def all_figures(analysis: Analysis, instance: Instance | None = None) -> dict[str, Figure]:
    """Every figure of a joint plan analysed on its own (all but ``convergence``, which needs a run), by
    name; a figure that cannot be built maps to ``{"error": why}``."""
    inputs = FigureInputs(analysis=analysis, instance=instance)
    out: dict[str, Figure] = {}
    for name in FIGURE_NAMES:
        if name in WITHOUT_ANALYSIS:
            continue
        try:
            out[name] = build_figure(name, inputs)
        except FigureError as exc:
            out[name] = {"error": str(exc)}
    return out
