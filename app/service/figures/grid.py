"""The grid (the paper's Figure 3): the map, every path, the agents at each timestep and the collisions.

Scale: the grid is sized to the map (a cell is 12 to 90 pixels); the paths of all agents are a few traces (one
per colour of the palette, agents separated by gaps), starts, pickups and goals one trace each.
"""

from __future__ import annotations

import base64
import itertools
from typing import Any

import numpy as np

from app.core.domain import Instance
from app.core.models import Analysis, RepairReport
from app.service.figures.base import (
    _COLLISION,
    _DIMMED,
    _FREE,
    _OBSTACLE,
    PALETTE_SIZE,
    Figure,
    FigureError,
    FigureInputs,
    _figure,
    _layout,
    _memo,
    agent_color,
)

ALL_PATHS_MAX = 100  # up to this many agents every path is drawn; beyond, the crowd view (see crowd_grid_figure)
PICKED = 5  # the crowd view offers the paths of the 5 most delayed agents and of the agents in the first 5 conflicts
MIN_CELL_PX = 12  # a cell of a map whose paths are drawn
MIN_CROWD_CELL_PX = 3  # a cell of the crowd view: a 256 x 256 map fits about 900 pixels


def _cell_px(width: int, height: int, smallest: int = MIN_CELL_PX) -> int:
    """Pixels per grid cell: the map about 900 pixels across, cells ``smallest`` to 90 pixels (wide maps scroll)."""
    return int(np.clip(900 / max(width, height), smallest, 90))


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


def _map_size(width: int, height: int, margin: dict[str, int], smallest: int = MIN_CELL_PX) -> dict[str, int]:
    cell = _cell_px(width, height, smallest)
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
    if instance is None or analysis.positions is None or len(analysis.positions) == 0:
        raise FigureError("the grid needs the instance: paste the plan with its instance to see paths and collisions")
    if len(analysis.agent_ids) > ALL_PATHS_MAX:
        return crowd_grid_figure(inputs)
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
    return [f"t={a}" if a == b else f"t={a}–{b}" for a, b in zip(starts, ends, strict=True)]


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
    positions = _positions(analysis)
    last = positions.shape[1] - 1
    out = []
    for c in analysis.conflicts or []:
        a, b = c.agents
        t = c.t
        if c.kind == "swap":
            path = positions[index[a]]
            (x0, y0), (x1, y1) = path[t].tolist(), path[min(t + 1, last)].tolist()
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
    """The positions as an (N, T+1, 2) array."""
    return _memo(analysis, "positions", _read_positions)


def _read_positions(analysis: Analysis) -> np.ndarray:
    """Read flat: far faster than from nested lists."""
    if isinstance(analysis.positions, np.ndarray):  # a stored analysis read for a figure (see stored.py)
        return analysis.positions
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
        cost = f"{repair.sum_of_costs_before} → {repair.sum_of_costs_after}"
        text += f"  |  repair ({repair.method}) changed {who}: cost {cost}"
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


# ---------------------------------------------------------------- the crowd view (more than ALL_PATHS_MAX agents)


def crowd_grid_figure(inputs: FigureInputs) -> Figure:
    """The grid of a crowd: the agents at the selected timestep over the traffic of the whole run, and paths only
    for the agents picked.

    Traces, in order: obstacles, traffic (a heatmap of the moves into each cell over t = 1..T), every collision
    (faint), the paths of the ``PICKED`` most delayed agents and of the agents in the first ``PICKED`` conflicts
    (each one trace, shown from the legend), the highlighted agent's traces when one is, then the legend entries
    of the agents and the collisions at t (the last two, without points). A Plotly frame per timestep would
    repeat every position T times (tens of megabytes at 10,000 agents), and restyling 10,000 WebGL points took
    seconds a step, so the figure carries a ``timeline`` instead, from which the page draws the agents and the
    collisions at t on a canvas over the map: the agents' ids and cells at t = 0 (``start``), their moves, one
    byte per agent and timestep, timestep-major, ``(dx + 1) * 3 + (dy + 1)``, base64 (``moves``), every
    collision with its timesteps, the colours and the highlighted agent's index. The figure has no slider of
    its own: the page puts its time controls under the map.
    """
    analysis, instance = inputs.analysis, inputs.instance
    ids = analysis.agent_ids
    selected = inputs.agent_index()
    width, height = instance.grid.width, instance.grid.height
    cell = _cell_px(width, height, MIN_CROWD_CELL_PX)
    positions = _positions(analysis)
    collisions = _collisions(analysis, ids)
    data = [_obstacles_trace(instance.grid.obstacles, width, height), _traffic_trace(positions, width, height)]
    data.append(
        {
            "type": "scattergl",
            "mode": "markers",
            "x": [c["x"] for c in collisions],
            "y": [c["y"] for c in collisions],
            "name": f"collisions, all t ({len(collisions)})",
            "opacity": 0.5,
            "marker": {"symbol": "square-open", "size": max(cell, 6), "color": _COLLISION, "line": {"width": 1}},
            "text": [c["label"] for c in collisions],
            "hoverinfo": "text",
        }
    )
    delayed = _most_delayed(instance, ids, positions, PICKED)
    in_conflict = list(dict.fromkeys(ids.index(a) for c in collisions[:PICKED] for a in c["agents"]))
    data.append(_picked_paths(f"most delayed: {len(delayed)} paths", ids, positions, delayed))
    data.append(_picked_paths(f"in the first conflicts: {len(in_conflict)} paths", ids, positions, in_conflict))
    if selected is not None:
        data += _highlight_traces(instance, ids[selected], positions[selected], cell, collisions)
    first = len(data)
    data += _crowd_now_traces(cell, selected)

    margin = {"l": 50, "r": 300, "t": 90, "b": 50}
    subtitle = f"{len(ids)} agents at t over the traffic of the whole run; {_vertex_check(analysis)}"
    if selected is not None:
        mine = sum(ids[selected] in c.agents for c in analysis.conflicts or [])
        subtitle += f"; highlighted {ids[selected]}: {mine} conflict{'' if mine == 1 else 's'} in this plan"
    layout = _layout(
        f"Grid: agents at t, traffic and collisions<br><sup>{subtitle}</sup>",
        0,
        **_map_axes(width, height),
        legend={"orientation": "v", "x": 1.12, "y": 1, "font": {"size": 11}},
        margin=margin,
        annotations=[_badge(analysis, inputs.repair)],
        hovermode="closest",
        dragmode="pan",
    )
    layout.update(_map_size(width, height, margin, MIN_CROWD_CELL_PX))
    figure = _figure(data, layout)
    figure["timeline"] = _timeline(ids, positions, collisions, first, selected)
    return figure


def _traffic_trace(positions: np.ndarray, width: int, height: int) -> dict[str, Any]:
    """How many moves went into each cell over the run (cells nobody entered: no colour)."""
    moved = np.any(positions[:, 1:] != positions[:, :-1], axis=2)
    cells = positions[:, 1:][moved]
    counts = np.bincount(cells[:, 1] * width + cells[:, 0], minlength=width * height).reshape(height, width)
    z = np.where(counts > 0, counts, np.nan)
    return {
        "type": "heatmap",
        "z": z,
        "x0": 0,
        "dx": 1,
        "y0": 0,
        "dy": 1,
        "name": "traffic: moves into the cell over t = 1..T",
        "colorscale": "Blues",
        "reversescale": True,  # more traffic, darker
        "zmin": 0,
        "zmax": max(int(counts.max()), 1),
        "opacity": 0.8,
        "hoverongaps": False,
        "hovertemplate": "(%{x}, %{y}): %{z} moves into the cell<extra></extra>",
        "colorbar": {"title": {"text": "moves in"}, "len": 0.5, "y": 0.25, "yanchor": "middle", "x": 1.01},
    }


def _most_delayed(instance: Instance, ids: list[str], positions: np.ndarray, count: int) -> list[int]:
    """The ``count`` agents whose last arrival is latest past the Manhattan length of their task (start, pickups,
    goal): the agents that waited or detoured most; ties go to the earlier agent."""
    agents = {a.id: a for a in instance.agents}
    starts = np.array([agents[aid].start for aid in ids])
    goals = np.array([agents[aid].goal for aid in ids])
    shortest = np.abs(goals - starts).sum(axis=1)
    for i, aid in enumerate(ids):
        if agents[aid].pickups:
            stops = _stops(agents[aid])
            shortest[i] = sum(abs(a[0] - b[0]) + abs(a[1] - b[1]) for a, b in itertools.pairwise(stops))
    away = np.any(positions != positions[:, -1:], axis=2)  # (N, T+1): not yet where the agent ends
    arrival = np.where(away.any(axis=1), positions.shape[1] - np.argmax(away[:, ::-1], axis=1), 0)
    delay = arrival - shortest
    return sorted(np.lexsort((np.arange(len(ids)), -delay))[:count].tolist())


def _stops(agent) -> list:
    return [agent.start, *agent.pickups, agent.goal]


def _picked_paths(name: str, ids: list[str], positions: np.ndarray, picked: list[int]) -> dict[str, Any]:
    """The paths of the ``picked`` agents in one line trace (gaps between agents), shown from the legend."""
    xs, ys, who = [], [], []
    for i in picked:
        xs += positions[i, :, 0].tolist() + [None]
        ys += positions[i, :, 1].tolist() + [None]
        who += [ids[i]] * positions.shape[1] + [None]
    return {
        "type": "scatter",
        "mode": "lines",
        "x": xs[:-1],
        "y": ys[:-1],
        "customdata": who[:-1],
        "name": name,
        "visible": "legendonly",
        "line": {"color": "#e4572e", "width": 2},
        "connectgaps": False,
        "hovertemplate": "<b>%{customdata}</b> (%{x}, %{y})<extra></extra>",
    }


_CROWD = "#ff7f0e"  # the agents of the crowd view, over the blue traffic


def _crowd_now_traces(cell: int, selected: int | None) -> list[dict[str, Any]]:
    """The legend entries of the agents and the collisions at t, which the page draws on a canvas over the map
    from the figure's ``timeline`` (a WebGL restyle of 10,000 points took seconds a step): no points here."""
    size = float(np.clip(cell * 0.9, 3, 12))
    legend_only = {"type": "scatter", "mode": "markers", "x": [None], "y": [None], "hoverinfo": "skip"}
    return [
        {
            **legend_only,
            "name": "agents at t",
            "marker": {"size": max(size, 8), "color": _CROWD, "symbol": "square", "opacity": 0.5 if selected else 0.8},
        },
        {
            **legend_only,
            "name": "collisions at t",
            "marker": {"symbol": "square-open", "size": 10, "color": _COLLISION, "line": {"width": 2}},
        },
    ]


def _timeline(
    ids: list[str], positions: np.ndarray, collisions: list[dict[str, Any]], first: int, selected: int | None
) -> dict[str, Any]:
    """What the page needs to draw the crowd view at any t (see :func:`crowd_grid_figure`)."""
    steps = np.diff(positions, axis=1)  # (N, T, 2), each -1, 0 or 1
    codes = ((steps[:, :, 0] + 1) * 3 + steps[:, :, 1] + 1).astype(np.uint8).T  # timestep-major
    times = [(t, c) for c in collisions for t in c["times"] if t < positions.shape[1]]
    return {
        "agents_trace": first,
        "collisions_trace": first + 1,
        "agents": positions.shape[0],
        "steps": positions.shape[1],
        "ids": ids,
        "start": {"x": positions[:, 0, 0].tolist(), "y": positions[:, 0, 1].tolist()},
        "moves": base64.b64encode(codes.tobytes()).decode(),
        "colors": {"agents": _CROWD, "collisions": _COLLISION},
        "highlighted": selected,
        "highlight_color": None if selected is None else agent_color(selected),
        "collisions": {
            "t": [t for t, _ in times],
            "x": [c["x"] for _, c in times],
            "y": [c["y"] for _, c in times],
            "text": [c["label"] for _, c in times],
        },
    }
