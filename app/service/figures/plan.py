"""The joint plan matrix (the paper's Figure 1b)."""

from __future__ import annotations

import numpy as np

from app.core.domain import ACTIONS
from app.service.figures.base import (
    _ACTION_COLORS,
    _ACTION_SHORT,
    Figure,
    FigureInputs,
    _actions,
    _agent_axis,
    _agent_blocks,
    _block_axis,
    _block_reduce,
    _figure,
    _layout,
    _row_highlight,
    _row_px,
    _timesteps,
    agent_colors,
)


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
    size, rows, row = _agent_blocks(ids, selected)
    heat = {
        "type": "heatmap",
        "x": _timesteps(actions.shape[1]),
        "y": rows,
        "zmin": -0.5,
        "zmax": k - 0.5,
        "colorscale": scale,
        "showscale": False,
        "xgap": 1,
        "ygap": 1 if small else 0,
        "name": "actions",
    }
    if size > 1:
        heat.update(_common_actions(actions, size))
    else:
        heat["z"] = actions.tolist()
        heat["customdata"] = [[ACTIONS[a] for a in line] for line in actions.tolist()]
        heat["hovertemplate"] = "<b>%{y}</b> · t=%{x}<br>%{customdata}<extra></extra>"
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
    title = "Joint plan matrix Π (agents × timesteps)"
    if size > 1:
        title += f": the most common action of each {size} agents"
    layout = _layout(
        title,
        130 + _row_px(len(rows)) * len(rows),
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
        yaxis=_block_axis(rows, row) if size > 1 else _agent_axis(ids, colors, selected),
    )
    if size > 1:
        layout["margin"]["l"] = 110
    if selected is not None:
        layout["shapes"] = _row_highlight(len(rows), row, colors[ids[selected]])
    return _figure([heat, *legend], layout)


def _common_actions(actions: np.ndarray, size: int) -> dict:
    """Per block of ``size`` consecutive agents and timestep: the most common action (``z``) and its share."""
    counts = np.stack([_block_reduce((actions == a).astype(np.int32), size, np.sum) for a in range(len(ACTIONS))])
    common = counts.argmax(axis=0)
    share = np.round(counts.max(axis=0) / counts.sum(axis=0), 2)
    names = np.array(ACTIONS)[common]
    return {
        "z": common.tolist(),
        "customdata": np.char.add(np.char.add(names, ": "), (share * 100).astype(int).astype(str)).tolist(),
        "hovertemplate": "<b>%{y}</b> · t=%{x}<br>most common: %{customdata}% of the agents<extra></extra>",
    }
