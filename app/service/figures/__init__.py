"""Plotly figures of a run, built from stored data only (the paper's Figures 1 to 3, for any run).

Every builder is a pure function of one :class:`FigureInputs`: an :class:`~app.core.models.Analysis` (an
iteration's, the final plans', or a pasted plan's), the :class:`~app.core.domain.Instance` for the grid, the
repair report for the grid's badge, the iteration summaries for the convergence figure, every stored
iteration's exact conflicts for the conflict heat map, and optionally one agent to highlight.

Builders return plain Plotly JSON (``data``, ``layout``, ``frames``: dicts and lists of plain numbers and
strings) that any Plotly.js can draw and any test can read. They do not go through ``plotly.graph_objects``:
its validation of every attribute took seconds for a 200-agent grid, plain JSON takes milliseconds.

One module per figure family (grid, conflicts, convergence, plan, tensor, rank, tucker) and one
:class:`FigureSpec` per figure in ``SPECS``: its name, its builder and what it reads. To add a figure, write its
builder in its family's module and add its spec here.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import orjson

from app.core.domain import Instance
from app.core.models import Analysis
from app.service.figures import conflicts, convergence, grid, plan, rank, tensor, tucker
from app.service.figures.base import PALETTE_SIZE, Figure, FigureError, FigureInputs, agent_color, agent_colors
from app.service.figures.stored import (
    ARRAY_FIELDS,
    BASE_READS,
    decode_field,
    garbage_collector_held,
    stored_analysis,
    stored_instance,
)

__all__ = [
    "AGENT_FIGURES",
    "FIGURE_NAMES",
    "LIGHT_READS",
    "FIGURES",
    "NEEDS_HISTORY",
    "PALETTE_SIZE",
    "ARRAY_FIELDS",
    "SPECS",
    "WITHOUT_ANALYSIS",
    "Figure",
    "FigureError",
    "FigureInputs",
    "FigureSpec",
    "agent_color",
    "agent_colors",
    "all_figures",
    "decode_field",
    "garbage_collector_held",
    "stored_analysis",
    "stored_instance",
    "build_figure",
    "encode_json",
    "figure_json",
]

Builder = Callable[[FigureInputs], Figure]


@dataclass(frozen=True)
class FigureSpec:
    """One figure: ``build`` makes it; ``analysis`` says whether it reads an analysis (the convergence figure
    reads the run's iteration summaries alone), ``history`` whether it reads every stored iteration's exact
    conflicts, ``highlights`` whether it highlights an agent. ``reads`` are the Analysis fields it draws, besides
    ``stored.BASE_READS`` (``highlight_reads`` too when an agent is highlighted): of a stored analysis only
    those are read. ``instance`` says whether it draws the instance (the map)."""

    name: str
    build: Builder
    analysis: bool = True
    history: bool = False
    highlights: bool = False
    reads: tuple[str, ...] = ()
    highlight_reads: tuple[str, ...] = ()
    instance: bool = False

    def fields(self, agent: str | None) -> tuple[str, ...]:
        """The Analysis fields this figure reads (none without an analysis)."""
        if not self.analysis:
            return ()
        return (*BASE_READS, *self.reads, *(self.highlight_reads if agent is not None else ()))


_GRID_READS = ("positions", "conflicts", "vertex_conflicts", "swap_conflicts", "occupancy_vertex_conflicts", "success")
SPECS: tuple[FigureSpec, ...] = (
    FigureSpec("grid", grid.grid_figure, highlights=True, reads=_GRID_READS, instance=True),
    FigureSpec(
        "conflict_heatmap",
        conflicts.conflict_heatmap_figure,
        history=True,
        highlights=True,
        reads=("conflicts",),
        highlight_reads=("positions",),
        instance=True,
    ),
    FigureSpec("convergence", convergence.convergence_figure, analysis=False),
    FigureSpec("plan_matrix", plan.plan_matrix_figure, highlights=True, reads=("actions",)),
    FigureSpec("tensor_slices", tensor.tensor_slices_figure, highlights=True, reads=("actions",)),
    FigureSpec("tensor_3d", tensor.tensor_3d_figure, highlights=True, reads=("actions",)),
    FigureSpec("residual", tensor.residual_figure, highlights=True, reads=("rho",)),
    FigureSpec("conflict_scores", conflicts.conflict_scores_figure, highlights=True, reads=("rho", "conflicts")),
    FigureSpec("rank_curve", rank.rank_curve_figure, reads=("rank_curve", "cp_rank", "cc")),
    FigureSpec("tucker_factors", tucker.tucker_factors_figure, highlights=True, reads=("tucker",)),
    FigureSpec("tucker_core", tucker.tucker_core_figure, reads=("tucker",)),
)
# what a figure worker reads of a stored analysis it has not read yet: the figure's own fields and all the light
# ones (not agents x timesteps), which the other panels of the same iteration read next
LIGHT_READS: tuple[str, ...] = tuple(
    dict.fromkeys(f for spec in SPECS for f in spec.fields("highlighted") if f not in ARRAY_FIELDS)
)
FIGURES: dict[str, FigureSpec] = {spec.name: spec for spec in SPECS}
FIGURE_NAMES: tuple[str, ...] = tuple(FIGURES)
WITHOUT_ANALYSIS = frozenset(spec.name for spec in SPECS if not spec.analysis)
NEEDS_HISTORY = frozenset(spec.name for spec in SPECS if spec.history)
AGENT_FIGURES = frozenset(spec.name for spec in SPECS if spec.highlights)


def build_figure(name: str, inputs: FigureInputs) -> Figure:
    """The figure ``name`` (one of ``FIGURE_NAMES``) built from ``inputs``.

    Raises ``KeyError`` for an unknown name and ``FigureError`` when the data cannot make that figure (or the
    highlighted agent is not in the plan).
    """
    if name not in FIGURES:
        raise KeyError(name)
    return FIGURES[name].build(inputs)


def encode_json(document: Any) -> bytes:
    """JSON of figures and the data around them (NaN becomes null, numpy arrays become lists)."""
    return orjson.dumps(document, option=orjson.OPT_SERIALIZE_NUMPY)


def figure_json(figure: Figure) -> dict[str, Any]:
    """The figure as Plotly.js receives it (through JSON)."""
    return json.loads(encode_json(figure))


def all_figures(analysis: Analysis, instance: Instance | None = None) -> dict[str, Figure]:
    """Every figure of a joint plan analysed on its own (all but those that need a run), by name; a figure that
    cannot be built maps to ``{"error": why}``."""
    inputs = FigureInputs(analysis=analysis, instance=instance)
    out: dict[str, Figure] = {}
    for spec in SPECS:
        if not spec.analysis:
            continue
        try:
            out[spec.name] = spec.build(inputs)
        except FigureError as exc:
            out[spec.name] = {"error": str(exc)}
    return out
