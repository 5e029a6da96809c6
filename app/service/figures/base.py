"""What every figure shares: its inputs, its errors, the agents' colours, layout helpers and agent axes.

Timesteps: positions run over ``t = 0..T`` (``pos(0)`` is the start); the tensor's timestep ``t = 1..T`` is the
action taking an agent from ``pos(t-1)`` to ``pos(t)`` (tensor index ``t-1``).
"""

from __future__ import annotations

import colorsys
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from app.core.domain import ACTION_INDEX, Instance
from app.core.models import Analysis, Conflict, RepairReport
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


def needs_cp(analysis: Analysis) -> None:
    """Refuse a figure of the CP decomposition for an analysis that has none (its message says why)."""
    if analysis.cp_search == "skipped":
        raise FigureError(f"no CP decomposition for these plans: {analysis.cp_rank_message}")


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


_ARRAYS: dict[tuple[int, str], tuple[Analysis, np.ndarray]] = {}
_ARRAYS_KEPT = 8


def _memo(analysis: Analysis, name: str, compute: Callable[[Analysis], np.ndarray]) -> np.ndarray:
    """``compute(analysis)``, kept for the few analyses seen last: the panels of one iteration come in a burst
    from the same stored analysis, and reading 10,000 agents' nested lists into an array takes half a second.
    The analysis is kept with its array, so its id stays its own; the arrays are read-only."""
    key = (id(analysis), name)
    if key not in _ARRAYS:
        if len(_ARRAYS) >= _ARRAYS_KEPT:
            del _ARRAYS[next(iter(_ARRAYS))]
        array = compute(analysis)
        array.flags.writeable = False
        _ARRAYS[key] = (analysis, array)
    return _ARRAYS[key][1]


def _actions(analysis: Analysis) -> np.ndarray:
    """The actions as an (N, T) array of action indices."""
    return _memo(analysis, "actions", _read_actions)


def _read_actions(analysis: Analysis) -> np.ndarray:
    if isinstance(analysis.actions, np.ndarray):  # a stored analysis read for a figure (see stored.py)
        return analysis.actions
    n, horizon = len(analysis.actions), len(analysis.actions[0]) if analysis.actions else 0
    flat = (ACTION_INDEX[a] for a in itertools.chain.from_iterable(analysis.actions))
    return np.fromiter(flat, dtype=np.int64, count=n * horizon).reshape(n, horizon)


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


MAX_AGENT_ROWS = 200  # agents-by-timesteps heatmaps of more agents show one row per block of consecutive agents


def _agent_blocks(ids: list[str], selected: int | None) -> tuple[int, list[str], int | None]:
    """Rows of an agents-by-timesteps heatmap of many agents: the block size (1: a row per agent), each row's
    label (its first and last agent) and the row of the highlighted agent."""
    n = len(ids)
    size = math.ceil(n / MAX_AGENT_ROWS)
    if size == 1:
        return 1, ids, selected
    labels = [f"{ids[s]}–{ids[min(s + size, n) - 1]}" for s in range(0, n, size)]
    return size, labels, None if selected is None else selected // size


def _block_reduce(values: np.ndarray, size: int, reduce: Callable = np.max) -> np.ndarray:
    """``reduce`` (max or sum) over each block of ``size`` consecutive rows of the non-negative ``values`` (the
    last block may be shorter: zeros fill it)."""
    rows = math.ceil(len(values) / size)
    padded = np.zeros((rows * size, *values.shape[1:]), dtype=values.dtype)
    padded[: len(values)] = values
    return reduce(padded.reshape(rows, size, *values.shape[1:]), axis=1)


def _block_axis(labels: list[str], selected: int | None) -> dict[str, Any]:
    """A category axis of agent blocks, first at the top, labelled every few blocks (and the highlighted one)."""
    step = max(1, math.ceil(14 / _row_px(len(labels))))
    shown = [i for i in range(len(labels)) if i % step == 0 or i == selected]
    return {
        "type": "category",
        "autorange": "reversed",
        "tickvals": [labels[i] for i in shown],
        "ticktext": [labels[i] for i in shown],
        "tickfont": {"size": 9},
        "title": {"text": f"agents, {len(labels)} blocks"},
    }


def _agents_shown(n: int, limit: int, selected: int | None) -> list[int]:
    """The first ``limit`` agents, the highlighted one among them."""
    shown = list(range(min(n, limit)))
    if selected is not None and selected not in shown:
        shown = sorted(shown[: limit - 1] + [selected])
    return shown
