"""The soft action tensor (the paper's Figure 2) and its CP residual (Figure 1f)."""

from __future__ import annotations

from typing import Any

import numpy as np

from app.core.domain import ACTIONS
from app.core.tensor.encoding import soft_tensor
from app.service.figures.base import (
    _HEAT,
    Figure,
    FigureInputs,
    _actions,
    _agent_axis,
    _agent_blocks,
    _agents_shown,
    _block_axis,
    _block_reduce,
    _colored,
    _domains,
    _figure,
    _layout,
    _rounded,
    _row_highlight,
    _row_px,
    _subplot_title,
    _timesteps,
    agent_color,
    agent_colors,
    needs_cp,
)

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
    for n, (level, aid) in enumerate(zip(levels, ids, strict=True)):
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
    for level, c in zip(levels, colors, strict=True):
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


def residual_figure(inputs: FigureInputs) -> Figure:
    """rho(i, t) = ||E(i, t, :)||, agents x timesteps; above ``MAX_AGENT_ROWS`` agents, the highest rho of each
    block of consecutive agents."""
    analysis = inputs.analysis
    needs_cp(analysis)
    ids = analysis.agent_ids
    colors = agent_colors(ids)
    selected = inputs.agent_index()
    rho = np.asarray(analysis.rho, dtype=float)
    size, rows, row = _agent_blocks(ids, selected)
    blocked = size > 1
    heat = {
        "type": "heatmap",
        "z": _rounded(_block_reduce(rho, size) if blocked else rho, 5),
        "x": _timesteps(rho.shape[1]),
        "y": rows,
        "colorscale": _HEAT,
        "colorbar": {"title": {"text": "max ρ" if blocked else "ρ(i,t)"}},
        "xgap": 1,
        "ygap": 1 if len(rows) <= 60 else 0,
        "hovertemplate": f"<b>%{{y}}</b> · t=%{{x}}<br>{'max ' if blocked else ''}ρ = %{{z:.4f}}<extra></extra>",
    }
    title = "Residual ρ(i,t) = ‖E(i,t,:)‖ (agents × timesteps)"
    if blocked:
        title += f": the highest of each {size} agents"
    layout = _layout(
        title,
        120 + _row_px(len(rows)) * len(rows),
        margin={"l": 110 if blocked else 70, "r": 30, "t": 60, "b": 50},
        xaxis={"title": {"text": "timestep t"}},
        yaxis=_block_axis(rows, row) if blocked else _agent_axis(ids, colors, selected),
    )
    if selected is not None:
        layout["shapes"] = _row_highlight(len(rows), row, colors[ids[selected]])
    return _figure([heat], layout)
