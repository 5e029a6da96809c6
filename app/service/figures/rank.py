"""The CP rank curve."""

from __future__ import annotations

from app.service.figures.base import (
    _COLLISION,
    Figure,
    FigureError,
    FigureInputs,
    _figure,
    _layout,
    needs_cp,
)


def rank_curve_figure(inputs: FigureInputs) -> Figure:
    """Relative CP error against the rank R, epsilon marked, R* highlighted."""
    analysis = inputs.analysis
    needs_cp(analysis)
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
