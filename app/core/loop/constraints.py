"""Structured coordination constraints and their natural-language text (paper section 4.4).

The built-in planner reads the structured fields; an LLM reads ``text``. Kinds:

- ``avoid``: the agent must not be at ``cell`` at timestep ``t`` (``other`` will be there).
- ``synchronize``: finish the current phase before the boundary timestep ``t``.
- ``stagger``: the agent shares a coordination role with ``other``; it must not enter any cell of
  ``region`` before timestep ``t`` (a delay of ``delay`` steps against its previous plan).
- ``reserve``: ``other`` keeps its route through ``path`` (its cell at timesteps ``t``, ``t + 1``, ...,
  ``until``): the agent must not be on that cell at that timestep, nor trade cells with ``other`` between two
  of them. The reservation window of a conflict, so the agent that yields plans around the other one.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel

from app.core.models import Analysis, Conflict, Constraint, render

__all__ = [
    "Constraint",
    "ConstraintStep",
    "detections",
    "generate_constraints",
    "merge_constraints",
    "next_constraints",
    "refresh_reservations",
    "render",
    "replan_rounds",
]


# ---------------------------------------------------------------- generation from detected conflicts
#
# Rules (pure functions; the loop calls :func:`next_constraints` after every iteration):
#
# - Who yields: of the two agents of a detection, the one of lower priority. Priority is the agent's level
#   (0 to start with, raised as below), then less slack (horizon minus its shortest task length alone on the
#   grid: more slack can afford a detour or a wait), then the earlier agent in the instance's order. It is a
#   total order, so a pair always has one yielding agent and the other keeps its plan.
# - RESERVE, to the yielding agent, for an exact conflict at t (vertex at pos(t); swap between t and t+1):
#   the other agent's cells from ``t - RESERVE_BEFORE`` to ``t + 1 + RESERVE_AFTER``, extended for as long
#   as the other agent then stays on one cell (it is often parked at its goal); and the same window of every
#   agent that comes within ``NEAR_RADIUS`` of the conflict cell in it (the yielding agent's detour passes
#   them). One reservation per (agent, other): a new conflict of the pair widens it to cover both windows.
# - Refresh: before each iteration every reservation in force is rewritten with the reserved agent's
#   current cells over its window (the reserved agent may have replanned), and one that no longer goes
#   from a lower to a higher priority agent is dropped.
# - Priorities change: when an agent still conflicts with an agent it holds a reservation on, inside the
#   window and where the reservation shows that agent's current cells, its planner could not (or did not)
#   honour it; the agent is then raised just above the other (its level becomes the other's plus one), so
#   the other yields from then on. A pair changes order at most once, so no pair ping-pongs.
# - Spatial AVOID, to the yielding agent, for a residual detection (pair, t), which names no cell: its own
#   cell at timestep t in the current plan (the analysis' t is the t-th action, which ends at pos(t)).
# - Phase SYNCHRONIZE, to the yielding agent: for every phase boundary of Tucker V within
#   ``SYNC_WINDOW`` steps of the detection's t.
# - Role STAGGER, to the yielding agent, when both agents are in one role group of Tucker U: do not enter
#   the shared region before t_enter + ``STAGGER_DELAY``. The region is the conflict cell, the other
#   agent's cells one step before and after, and the yielding agent's next cell (never the cell it comes
#   from); t_enter is when the yielding agent entered that region on its way to the conflict. One STAGGER
#   per pair and iteration, from the pair's earliest detection.
# - Accumulation (:func:`merge_constraints`): constraints are kept across iterations, duplicates (same
#   kind, agent, t, cell, other, region; a reservation: same agent and other) keep the newest iteration,
#   and each agent keeps at most ``cap`` besides its reservations: those of the latest iterations first
#   and, within one iteration, the earliest timesteps (the paper saw LLMs fail past about 15 constraints).
#   Reservations are not capped: an agent holds at most one per other agent, and one dropped lets the
#   agent run into that agent again (the loop then did not converge on 50-agent MovingAI maps).
# - Who replans: the agents given a constraint of this iteration; every other agent keeps its plan.

RESERVE_BEFORE = 3
RESERVE_AFTER = 6
NEAR_RADIUS = 1
SYNC_WINDOW = 2
STAGGER_DELAY = 2


def agent_slack(instance) -> dict[str, int]:
    """Horizon minus the shortest task length of each agent alone on the grid (negative when out of reach)."""
    from app.core.grid import Task, grid_index
    from app.core.mapf.astar import shortest_length

    index = grid_index(instance.grid)
    return {a.id: instance.horizon - shortest_length(index, Task.of(index, a)) for a in instance.agents}


class _Priority:
    """The total order of the rules above: ``key(aid)`` is larger for the agent that does not yield."""

    def __init__(self, instance, levels: dict[str, int] | None = None, slack: dict[str, int] | None = None):
        self.slack = agent_slack(instance) if slack is None else slack
        self.order = {aid: k for k, aid in enumerate(instance.agent_ids)}
        self.levels = dict(levels or {})

    def key(self, aid: str) -> tuple[int, int, int]:
        return (self.levels.get(aid, 0), -self.slack[aid], -self.order[aid])

    def split(self, pair) -> tuple[str, str]:
        a, b = pair
        yields = min(pair, key=self.key)
        return (yields, b if yields == a else a)


def yielding_agent(
    instance, pair: tuple[str, str], slack: dict[str, int] | None = None, levels: dict[str, int] | None = None
) -> tuple[str, str]:
    """(the agent that yields, the other one) for a detected pair: the lower priority (rules above)."""
    return _Priority(instance, levels, slack).split(pair)


class ConstraintStep(BaseModel):
    """What :func:`next_constraints` decides: the constraints in force for the next iteration, the agents
    that replan (those given a constraint of this iteration), and the priority levels and order changes."""

    constraints: list[Constraint]
    replan: list[str]
    levels: dict[str, int]
    raised: list[tuple[str, str]]  # every (raised agent, agent it now outranks) so far


def next_constraints(
    instance,
    plans,
    analysis: Analysis,
    conflicts: list[Conflict],
    in_force: list[Constraint],
    *,
    detector: str = "exact",
    iteration: int = 1,
    cap: int = 15,
    levels: dict[str, int] | None = None,
    raised: list[tuple[str, str]] = (),
    positions=None,
) -> ConstraintStep:
    """One step of the rules above: priorities updated from broken reservations, reservations refreshed,
    the detections' new constraints merged in. ``positions`` (N, T+1, 2) saves a simulation when known."""
    positions = _positions(instance, plans, analysis, positions)
    at = _cell_reader(instance, positions)
    priority = _Priority(instance, levels)
    raised = [tuple(p) for p in raised]
    for me, other in _broken_reservations(conflicts, in_force, at):
        if (other, me) not in raised and (me, other) not in raised and priority.key(me) < priority.key(other):
            priority.levels[me] = priority.levels.get(other, 0) + 1
            raised.append((me, other))
    kept = [
        _refreshed(c, at) if c.kind == "reserve" else c
        for c in in_force
        if c.kind != "reserve" or priority.key(c.agent) < priority.key(c.other)
    ]
    new = generate_constraints(
        instance,
        plans,
        analysis,
        conflicts,
        detector=detector,
        iteration=iteration,
        in_force=kept,
        levels=priority.levels,
        positions=positions,
    )
    merged = merge_constraints(kept, new, cap)
    replan = sorted({c.agent for c in merged if c.iteration == iteration}, key=priority.order.get)
    return ConstraintStep(
        constraints=merged, replan=replan, levels={a: v for a, v in priority.levels.items() if v}, raised=raised
    )


def refresh_reservations(instance, constraints: list[Constraint], positions) -> list[Constraint]:
    """The constraints with every reservation showing the reserved agent's cells in ``positions`` (N, T+1, 2)."""
    at = _cell_reader(instance, np.asarray(positions, dtype=np.int64))
    return [_refreshed(c, at) if c.kind == "reserve" else c for c in constraints]


def replan_rounds(
    instance, agents: list[str], constraints: list[Constraint], levels: dict[str, int] | None = None
) -> list[list[str]]:
    """``agents`` in rounds: an agent comes after every agent of higher priority it holds a reservation on
    that replans too, so its reservation can show that agent's new plan. Within a round, instance order."""
    priority = _Priority(instance, levels)
    replanning = set(agents)
    after: dict[str, set[str]] = {aid: set() for aid in agents}
    for c in constraints:
        if (
            c.kind == "reserve"
            and c.agent in after
            and c.other in replanning
            and priority.key(c.other) > priority.key(c.agent)
        ):
            after[c.agent].add(c.other)
    depth: dict[str, int] = {}
    for aid in sorted(agents, key=priority.key, reverse=True):  # the agents it waits for come first
        depth[aid] = 1 + max((depth[o] for o in after[aid]), default=-1)
    rounds = [[] for _ in range(max(depth.values(), default=-1) + 1)]
    for aid in sorted(agents, key=priority.order.get):
        rounds[depth[aid]].append(aid)
    return rounds


def _broken_reservations(conflicts, in_force: list[Constraint], at) -> list[tuple[str, str]]:
    """(agent, other) for each exact conflict that breaks a reservation of agent on other showing other's
    current cells at the conflict."""
    reservations = {(c.agent, c.other): c for c in in_force if c.kind == "reserve"}
    out = []
    for conflict in conflicts:
        a, b = conflict.agents
        steps = (conflict.t, conflict.t + 1) if conflict.kind == "swap" else (conflict.t,)
        for me, other in ((a, b), (b, a)):
            r = reservations.get((me, other))
            if r is not None and all(r.t <= s <= r.until and r.path[s - r.t] == at(other, s) for s in steps):
                out.append((me, other))
    return list(dict.fromkeys(out))


def _passing_by(positions: np.ndarray, ids: list[str], me: str, other: str, t: int, cell) -> list[str]:
    """The agents but ``me`` and ``other`` that come within ``NEAR_RADIUS`` of the conflict cell in its window."""
    first, last = max(0, t - RESERVE_BEFORE), min(positions.shape[1] - 1, t + 1 + RESERVE_AFTER)
    window = positions[:, first : last + 1, :]
    distance = np.abs(window[..., 0] - cell[0]) + np.abs(window[..., 1] - cell[1])
    close = np.flatnonzero((distance <= NEAR_RADIUS).any(axis=1))
    return [ids[i] for i in close.tolist() if ids[i] not in (me, other)]


def _refreshed(c: Constraint, at) -> Constraint:
    return c.model_copy(update={"path": at.route(c.other, c.t, c.until)})


def _reservation(me: str, other: str, t: int, at, steps: int, iteration: int, wider: Constraint | None) -> Constraint:
    first, last = max(0, t - RESERVE_BEFORE), min(steps - 1, t + 1 + RESERVE_AFTER)
    last = at.stay_end(other, last)
    if wider is not None:
        first, last = min(first, wider.t), max(last, wider.until)
    return Constraint(
        kind="reserve", agent=me, other=other, t=first, path=at.route(other, first, last), iteration=iteration
    )


def _positions(instance, plans, analysis, positions):
    if positions is not None:
        return np.asarray(positions, dtype=np.int64)
    if analysis.positions is not None:  # an analysis with its instance has simulated the plan already
        return np.asarray(analysis.positions, dtype=np.int64)
    from app.core.simulate import simulate

    return simulate(instance, plans).positions


def _cell_reader(instance, positions):
    """``at(aid, t)``: the agent's cell at t (clamped to 0..T); ``at.route(aid, first, last)`` its cells over
    first..last. An agent's positions are read into tuples once, when first asked for: the rules read them
    a great many times."""
    positions = np.asarray(positions)
    rows = {aid: k for k, aid in enumerate(instance.agent_ids)}
    read: dict[str, list[tuple[int, int]]] = {}
    end = positions.shape[1] - 1

    def route_of(aid: str) -> list[tuple[int, int]]:
        if aid not in read:
            read[aid] = list(map(tuple, positions[rows[aid]].tolist()))
        return read[aid]

    def at(aid: str, t: int) -> tuple[int, int]:
        return route_of(aid)[min(max(t, 0), end)]

    stays: dict[str, list[int]] = {}

    def stay_end(aid: str, t: int) -> int:
        """The last timestep of the agent's stay on its cell at t."""
        if aid not in stays:
            route, ends = route_of(aid), [end] * (end + 1)
            for s in range(end - 1, -1, -1):
                ends[s] = ends[s + 1] if route[s] == route[s + 1] else s
            stays[aid] = ends
        return stays[aid][t]

    at.route = lambda aid, first, last: tuple(route_of(aid)[first : last + 1])
    at.stay_end = stay_end
    return at


def generate_constraints(
    instance,
    plans,
    analysis: Analysis,
    conflicts: list[Conflict],
    *,
    detector: str = "exact",
    iteration: int = 1,
    in_force: list[Constraint] = (),
    levels: dict[str, int] | None = None,
    positions=None,
) -> list[Constraint]:
    """The new constraints of one iteration's detections (rules above).

    ``plans`` is the joint plan (mapping by agent id or a JointPlan); ``analysis`` its
    :class:`~app.core.models.Analysis` (its ``residual_conflicts``, Tucker roles and phase boundaries, and
    the positions when it was made with the instance, are read); ``conflicts`` the exact conflicts.
    ``detector`` picks the detections: ``exact``, ``residual`` or ``union`` (residual detections of a pair and
    step that an exact conflict already covers are not counted twice).
    ``in_force`` are the constraints already given (a pair's reservation widens), ``levels`` the priority
    levels.
    """
    if detector not in ("exact", "residual", "union"):
        raise ValueError(f"detector: {detector!r} is not one of exact, residual, union")
    positions = _positions(instance, plans, analysis, positions)
    steps = positions.shape[1]
    at = _cell_reader(instance, positions)
    priority = _Priority(instance, levels)
    roles = {aid: role.role for role in analysis.tucker.roles for aid in role.agents}
    boundaries = analysis.tucker.phase_boundaries
    reservations = {(c.agent, c.other): c for c in in_force if c.kind == "reserve"}
    ids = instance.agent_ids

    out: list[Constraint] = []
    staggered: set[frozenset[str]] = set()
    for kind, pair, t, cell in detections(conflicts, analysis, detector):
        me, other = priority.split(pair)
        made = dict(agent=me, other=other, iteration=iteration)
        if kind in ("vertex", "swap"):
            for near in [other] + _passing_by(positions, ids, me, other, t, cell):
                reserve = _reservation(me, near, t, at, steps, iteration, reservations.get((me, near)))
                reservations[(me, near)] = reserve
                out.append(reserve)
        else:  # residual: no cell
            cell = at(me, t)
            out.append(Constraint(kind="avoid", t=t, cell=cell, **made))
        near = [b for b in boundaries if abs(b - t) <= SYNC_WINDOW]
        if near:
            out.append(Constraint(kind="synchronize", t=min(near, key=lambda b: (abs(b - t), b)), **made))
        key = frozenset(pair)
        if (
            kind == "residual"
            and key not in staggered
            and roles.get(me) is not None
            and roles.get(me) == roles.get(other)
        ):
            staggered.add(key)
            out.append(_stagger(me, other, t, cell, at, iteration))
    return merge_constraints([], out, cap=len(out) or 1)


def _stagger(me: str, other: str, t: int, cell, at, iteration: int) -> Constraint:
    # The yielding agent's own cell before the meeting stays out: it must be outside to be held back.
    region = {cell, at(other, t - 1), at(other, t + 1), at(me, t + 1)} - ({at(me, t - 1)} - {cell})
    enter = t
    while enter > 0 and at(me, enter - 1) in region:
        enter -= 1
    return Constraint(
        kind="stagger",
        agent=me,
        other=other,
        t=enter + STAGGER_DELAY,
        region=tuple(sorted(region)),
        delay=STAGGER_DELAY,
        iteration=iteration,
    )


def _merge_key(c: Constraint) -> tuple:
    if c.kind == "reserve":
        return (c.kind, c.agent, c.other)
    return (c.kind, c.agent, c.t, c.cell, c.other, c.region)


def merge_constraints(old: list[Constraint], new: list[Constraint], cap: int) -> list[Constraint]:
    """Old and new constraints together, deduplicated, at most ``cap`` per agent besides its reservations
    (rules above)."""
    merged: dict[tuple, Constraint] = {}
    for c in [*old, *new]:
        key = _merge_key(c)
        if key not in merged or c.iteration >= merged[key].iteration:
            merged[key] = c
    kept: set[tuple] = set()
    by_agent: dict[str, list[tuple]] = {}
    for key, c in merged.items():
        if c.kind == "reserve":
            kept.add(key)
        else:
            by_agent.setdefault(c.agent, []).append(key)
    for keys in by_agent.values():
        keys.sort(key=lambda k: (-merged[k].iteration, merged[k].t))
        kept.update(keys[: max(cap, 0)])
    return [c for key, c in merged.items() if key in kept]


def detections(
    conflicts: list[Conflict], analysis: Analysis, detector: str
) -> list[tuple[str, tuple[str, str], int, tuple | None]]:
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
