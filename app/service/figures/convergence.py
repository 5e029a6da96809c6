"""Convergence of a run: exact conflicts, residual detections and CC per iteration."""

from __future__ import annotations

from app.service.figures.base import (
    _COLLISION,
    Figure,
    FigureError,
    FigureInputs,
    _figure,
    _layout,
)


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
