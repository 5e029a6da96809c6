"""Structured coordination constraints and their natural-language text (paper section 4.4).

The built-in planner reads the structured fields; an LLM reads ``text``. Kinds:

- ``avoid``: the agent must not be at ``cell`` at timestep ``t`` (``other`` will be there).
- ``synchronize``: finish the current phase before the boundary timestep ``t``.
- ``stagger``: the agent shares a coordination role with ``other``; it must not enter any cell of
  ``region`` before timestep ``t`` (a delay of ``delay`` steps against its previous plan).
"""

from __future__ import annotations

import numpy as np

from .models import Analysis, Constraint, render
from .simulate import Conflict

__all__ = ["Constraint", "detections", "generate_constraints", "merge_constraints", "render"]


# ---------------------------------------------------------------- generation from detected conflicts
#
# Rules (pure functions; the loop calls them after every iteration):
#
# - Who yields: of the two agents of a detection, the one with more slack (horizon minus its shortest task
#   length alone on the grid) yields: it can afford a detour or a wait. Ties go to the later agent in the
#   instance's order. A pair always gets the same yielding agent, so the other keeps its plan.
# - Spatial AVOID, to the yielding agent: a vertex conflict at (cell, t) gives AVOID (cell, t), and one
#   more AVOID for each of the next ``AVOID_HOLD`` steps the other agent stays on that cell (it is often
#   parked there). A swap between t and t+1 gives AVOID (the other's cell at t, t+1): the cell the yielding
#   agent would step into. A residual detection (pair, t) names no cell: the yielding agent gets AVOID of
#   its own cell at timestep t in the current plan (the analysis' t is the t-th action, which ends at pos(t)).
# - Phase SYNCHRONIZE, to the yielding agent: for every phase boundary of Tucker V within
#   ``SYNC_WINDOW`` steps of the detection's t.
# - Role STAGGER, to the yielding agent, when both agents are in one role group of Tucker U: do not enter
#   the shared region before t_enter + ``STAGGER_DELAY``. The region is the conflict cell, the other
#   agent's cells one step before and after, and the yielding agent's next cell (never the cell it comes
#   from); t_enter is when the yielding agent entered that region on its way to the conflict. One STAGGER
#   per pair and iteration, from the pair's earliest detection.
# - Accumulation (:func:`merge_constraints`): constraints are kept across iterations, duplicates (same
#   kind, agent, t, cell, other, region) keep the newest iteration, and each agent keeps at most ``cap``:
#   those of the latest iterations first and, within one iteration, the earliest timesteps (the paper saw
#   LLMs fail past about 15 constraints).

AVOID_WINDOW = 1
AVOID_HOLD = 2
SYNC_WINDOW = 2
STAGGER_DELAY = 2


def agent_slack(instance) -> dict[str, int]:
    """Horizon minus the shortest task length of each agent alone on the grid (negative when out of reach)."""
    from .search import Task, grid_index, shortest_length

    index = grid_index(instance.grid)
    return {a.id: instance.horizon - shortest_length(index, Task.of(index, a)) for a in instance.agents}


def yielding_agent(instance, pair: tuple[str, str], slack: dict[str, int] | None = None) -> tuple[str, str]:
    """(the agent that yields, the other one) for a detected pair: more slack yields, ties the later agent."""
    slack = agent_slack(instance) if slack is None else slack
    order = {aid: k for k, aid in enumerate(instance.agent_ids)}
    a, b = pair
    yields = max(pair, key=lambda aid: (slack[aid], order[aid]))
    return (yields, b if yields == a else a)


def generate_constraints(instance, plans, analysis: Analysis, conflicts: list[Conflict], *, detector: str = "exact",
                         iteration: int = 1) -> list[Constraint]:
    """The constraints for the next iteration from one iteration's detections (rules above).

    ``plans`` is the joint plan (mapping by agent id or a JointPlan); ``analysis`` its
    :class:`~app.core.models.Analysis` (its ``residual_conflicts``, Tucker roles and phase boundaries, and
    the positions when it was made with the instance, are read); ``conflicts`` the exact conflicts. ``detector`` picks the detections: ``exact``, ``residual`` or ``union`` (residual
    detections of a pair and step that an exact conflict already covers are not counted twice).
    """
    from .simulate import simulate

    if detector not in ("exact", "residual", "union"):
        raise ValueError(f"detector: {detector!r} is not one of exact, residual, union")
    if analysis.positions is not None:  # an analysis with its instance has simulated the plan already
        positions = np.asarray(analysis.positions, dtype=np.int64)
    else:
        positions = simulate(instance, plans).positions
    row = {aid: k for k, aid in enumerate(instance.agent_ids)}
    slack = agent_slack(instance)
    roles = {aid: role.role for role in analysis.tucker.roles for aid in role.agents}
    boundaries = analysis.tucker.phase_boundaries

    def at(aid: str, t: int) -> tuple[int, int]:
        t = min(max(t, 0), positions.shape[1] - 1)
        return (int(positions[row[aid], t, 0]), int(positions[row[aid], t, 1]))

    out: list[Constraint] = []
    staggered: set[frozenset[str]] = set()
    for kind, pair, t, cell in detections(conflicts, analysis, detector):
        me, other = yielding_agent(instance, pair, slack)
        made = dict(agent=me, other=other, iteration=iteration)
        if kind == "vertex":
            out += [Constraint(kind="avoid", t=s, cell=at(other, s), **made) for s in _around(t, positions.shape[1])]
            hold = t + AVOID_WINDOW + 1
            while hold <= t + AVOID_WINDOW + AVOID_HOLD and hold < positions.shape[1] and at(other, hold) == cell:
                out.append(Constraint(kind="avoid", t=hold, cell=cell, **made))
                hold += 1
        elif kind == "swap":
            cell = at(other, t)
            out.append(Constraint(kind="avoid", t=t + 1, cell=cell, **made))
            out += [Constraint(kind="avoid", t=s, cell=at(other, s), **made)
                    for s in _around(t, positions.shape[1]) if at(other, s) != cell]
        else:  # residual: no cell
            cell = at(me, t)
            out.append(Constraint(kind="avoid", t=t, cell=cell, **made))
        near = [b for b in boundaries if abs(b - t) <= SYNC_WINDOW]
        if near:
            out.append(Constraint(kind="synchronize", t=min(near, key=lambda b: (abs(b - t), b)), **made))
        key = frozenset(pair)
        if key not in staggered and roles.get(me) is not None and roles.get(me) == roles.get(other):
            staggered.add(key)
            out.append(_stagger(me, other, t, cell, at, iteration))
    return merge_constraints([], out, cap=len(out) or 1)


def _around(t: int, steps: int) -> range:
    return range(max(1, t - AVOID_WINDOW), min(steps - 1, t + AVOID_WINDOW) + 1)


def _stagger(me: str, other: str, t: int, cell, at, iteration: int) -> Constraint:
    # The yielding agent's own cell before the meeting stays out: it must be outside to be held back.
    region = {cell, at(other, t - 1), at(other, t + 1), at(me, t + 1)} - ({at(me, t - 1)} - {cell})
    enter = t
    while enter > 0 and at(me, enter - 1) in region:
        enter -= 1
    return Constraint(kind="stagger", agent=me, other=other, t=enter + STAGGER_DELAY,
                      region=tuple(sorted(region)), delay=STAGGER_DELAY, iteration=iteration)


def merge_constraints(old: list[Constraint], new: list[Constraint], cap: int) -> list[Constraint]:
    """Old and new constraints together, deduplicated, at most ``cap`` per agent (rules above)."""
    merged: dict[tuple, Constraint] = {}
    for c in [*old, *new]:
        key = (c.kind, c.agent, c.t, c.cell, c.other, c.region)
        if key not in merged or c.iteration >= merged[key].iteration:
            merged[key] = c
    kept: set[tuple] = set()
    by_agent: dict[str, list[tuple]] = {}
    for key, c in merged.items():
        by_agent.setdefault(c.agent, []).append(key)
    for keys in by_agent.values():
        keys.sort(key=lambda k: (-merged[k].iteration, merged[k].t))
        kept.update(keys[:max(cap, 0)])
    return [c for key, c in merged.items() if key in kept]


def detections(conflicts: list[Conflict], analysis: Analysis, detector: str) -> list[tuple[str, tuple[str, str], int, tuple | None]]:
    """What ``detector`` sees, as (kind, pair, t, cell) sorted by t: the exact conflicts (kind vertex or swap),
    the analysis' residual detections (kind residual, no cell), or both without counting a pair and step twice."""
    found = []
    if detector in ("exact", "union"):
        found += [(c.kind, tuple(c.agents), c.t, tuple(c.cell)) for c in conflicts]
    if detector in ("residual", "union"):
        exact = {(frozenset(c.agents), c.action_timestep) for c in conflicts} if detector == "union" else set()
        for r in analysis.residual_conflicts:
            if (frozenset(r.agents), r.t) not in exact:
                found.append(("residual", tuple(r.agents), r.t, None))
    found.sort(key=lambda d: d[2])
    return found
