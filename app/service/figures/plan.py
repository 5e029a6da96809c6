"""The joint plan matrix (the paper's Figure 1b)."""

from __future__ import annotations

from app.core.domain import ACTIONS
from app.service.figures.base import (
    _ACTION_COLORS,
    _ACTION_SHORT,
    Figure,
    FigureInputs,
    _actions,
    _agent_axis,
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
