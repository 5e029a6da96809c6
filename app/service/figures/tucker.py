"""The Tucker factors and core."""

from __future__ import annotations

import numpy as np

from app.core.domain import ACTIONS
from app.service.figures.base import (
    Figure,
    FigureInputs,
    _agent_axis,
    _domains,
    _figure,
    _layout,
    _rounded,
    _row_highlight,
    _row_px,
    _subplot_title,
    _timesteps,
    agent_colors,
)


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
        annotations=[_subplot_title(t, d, 1.0) for t, d in zip(titles, doms, strict=True)],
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
    annotations = [{**_subplot_title(t, d, 1.0), "font": {"size": 11}} for t, d in zip(titles, doms, strict=True)]
    return _figure(data, _layout("Tucker core slices G[:, :, s]", 320, annotations=annotations, **layout))
