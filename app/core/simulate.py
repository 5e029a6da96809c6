"""The exact simulator: ground truth for positions, invalid actions, conflicts and task success.

Semantics are DESIGN section 4. The simulation is vectorised over agents; conflicts are found by
sorting hashed (t, cell) keys, O(N*T log(N*T)), never by comparing every pair of agents.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, field_serializer

from .domain import ACTION_INDEX, ACTIONS, Instance, JointPlan, parse_joint_plan

_DX = np.array([0, 0, 1, -1, 0, 0, 0], dtype=np.int64)
_DY = np.array([1, -1, 0, 0, 0, 0, 0], dtype=np.int64)
_PICK = ACTION_INDEX["pick-up"]
_PUT = ACTION_INDEX["put-down"]


class Conflict(BaseModel):
    """An exact conflict. A swap's ``t`` is the step from t to t+1; its ``cell`` is the first agent's cell at t."""

    model_config = ConfigDict(frozen=True)

    kind: Literal["vertex", "swap"]
    agents: tuple[str, str]
    t: int
    cell: tuple[int, int]


class InvalidAction(BaseModel):
    """An action that could not be carried out at step t (the agent stayed where it was)."""

    model_config = ConfigDict(frozen=True)

    agent: str
    t: int
    action: str
    reason: str


class SimulationResult(BaseModel):
    model_config = ConfigDict(arbitrary_types_allowed=True, frozen=True)

    agent_ids: tuple[str, ...]
    horizon: int
    positions: np.ndarray  # (N, T+1, 2): pos_i(t) as [x, y]
    invalid_actions: tuple[InvalidAction, ...]
    conflicts: tuple[Conflict, ...]
    vertex_conflicts: int
    swap_conflicts: int
    agent_success: dict[str, bool]
    delivered: dict[str, int]
    costs: dict[str, int]
    conflict_free: bool
    success: bool
    sum_of_costs: int
    makespan: int

    @field_serializer("positions")
    def _positions_json(self, positions: np.ndarray) -> list:
        return positions.tolist()

    def positions_array(self) -> np.ndarray:
        return self.positions

    @property
    def total_conflicts(self) -> int:
        return self.vertex_conflicts + self.swap_conflicts


def simulate(instance: Instance, plans: JointPlan | dict | list) -> SimulationResult:
    """Run the joint plan on the instance and report everything DESIGN section 4 defines."""
    plan = parse_joint_plan(plans, instance)
    actions = plan.action_indices()
    positions, invalid, delivered = _transition(instance, actions)
    conflicts = find_conflicts(positions, instance.agent_ids)
    ids = instance.agent_ids
    success = _task_success(instance, positions, delivered)
    costs = _costs(positions)
    n_vertex = sum(1 for c in conflicts if c.kind == "vertex")
    return SimulationResult(
        agent_ids=tuple(ids),
        horizon=actions.shape[1],
        positions=positions,
        invalid_actions=tuple(_describe_invalid(instance, actions, positions, invalid)),
        conflicts=tuple(conflicts),
        vertex_conflicts=n_vertex,
        swap_conflicts=len(conflicts) - n_vertex,
        agent_success=dict(zip(ids, success)),
        delivered=dict(zip(ids, (int(d) for d in delivered))),
        costs=dict(zip(ids, costs)),
        conflict_free=not conflicts,
        success=not conflicts and all(success),
        sum_of_costs=sum(costs),
        makespan=max(costs, default=0),
    )


# ---------------------------------------------------------------- transition


def _pickup_table(instance: Instance) -> tuple[np.ndarray, np.ndarray]:
    """Pickup cells padded to (N, P_max+1, 2) with -1, and each agent's pickup count."""
    counts = np.array([len(a.pickups) for a in instance.agents], dtype=np.int64)
    table = -np.ones((len(instance.agents), int(counts.max(initial=0)) + 1, 2), dtype=np.int64)
    for i, a in enumerate(instance.agents):
        if a.pickups:
            table[i, : len(a.pickups)] = a.pickups
    return table, counts


def _transition(instance: Instance, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions (N, T+1, 2), an invalid mask (N, T) and the number of packages each agent delivered."""
    n, horizon = actions.shape
    grid = instance.grid
    blocked = np.zeros((grid.width, grid.height), dtype=bool)
    for x, y in grid.obstacles:
        blocked[x, y] = True
    goals = np.array([a.goal for a in instance.agents], dtype=np.int64).reshape(n, 2)
    pickups, pickup_counts = _pickup_table(instance)
    rows = np.arange(n)

    positions = np.empty((n, horizon + 1, 2), dtype=np.int64)
    positions[:, 0] = np.array([a.start for a in instance.agents], dtype=np.int64).reshape(n, 2)
    invalid = np.zeros((n, horizon), dtype=bool)
    next_pickup = np.zeros(n, dtype=np.int64)
    carrying = np.zeros(n, dtype=np.int64)
    delivered = np.zeros(n, dtype=np.int64)

    for t in range(horizon):
        here = positions[:, t]
        a = actions[:, t]
        target = here + np.stack([_DX[a], _DY[a]], axis=1)
        inside = (target[:, 0] >= 0) & (target[:, 0] < grid.width) & (target[:, 1] >= 0) & (target[:, 1] < grid.height)
        clipped = np.clip(target, 0, [grid.width - 1, grid.height - 1])
        move_ok = inside & ~blocked[clipped[:, 0], clipped[:, 1]]

        pending = next_pickup < pickup_counts
        at_pickup = pending & np.all(here == pickups[rows, next_pickup], axis=1)
        at_goal = np.all(here == goals, axis=1)
        is_pick = a == _PICK
        is_put = a == _PUT
        pick_ok = is_pick & at_pickup
        put_ok = is_put & at_goal & (carrying > 0)

        is_move = a < 4
        bad = (is_move & ~move_ok) | (is_pick & ~pick_ok) | (is_put & ~put_ok)
        invalid[:, t] = bad
        positions[:, t + 1] = np.where((is_move & move_ok)[:, None], target, here)
        next_pickup += pick_ok
        carrying += pick_ok
        delivered += np.where(put_ok, carrying, 0)
        carrying = np.where(put_ok, 0, carrying)
    return positions, invalid, delivered


def _describe_invalid(
    instance: Instance, actions: np.ndarray, positions: np.ndarray, invalid: np.ndarray
) -> list[InvalidAction]:
    """Reasons for the (few) invalid steps, replaying each offending agent's pickup state."""
    grid = instance.grid
    out: list[InvalidAction] = []
    for i in np.flatnonzero(invalid.any(axis=1)):
        agent = instance.agents[i]
        next_pickup = carrying = 0
        for t in range(actions.shape[1]):
            name = ACTIONS[actions[i, t]]
            x, y = (int(v) for v in positions[i, t])
            if invalid[i, t]:
                out.append(InvalidAction(agent=agent.id, t=t, action=name,
                                         reason=_reason(name, (x, y), agent, next_pickup, carrying, grid)))
            elif name == "pick-up":
                next_pickup += 1
                carrying += 1
            elif name == "put-down":
                carrying = 0
    out.sort(key=lambda e: (e.t, instance.agent_ids.index(e.agent)))
    return out


def _reason(name, here, agent, next_pickup, carrying, grid) -> str:
    x, y = here
    if name.startswith("move-"):
        dx, dy = {"move-N": (0, 1), "move-S": (0, -1), "move-E": (1, 0), "move-W": (-1, 0)}[name]
        tx, ty = x + dx, y + dy
        if not grid.inside((tx, ty)):
            return f"{name} from [{x}, {y}] leaves the {grid.width}x{grid.height} grid"
        return f"{name} from [{x}, {y}] runs into the obstacle at [{tx}, {ty}]"
    if name == "pick-up":
        if next_pickup >= len(agent.pickups):
            return f"pick-up at [{x}, {y}] but no pickup is pending"
        px, py = agent.pickups[next_pickup]
        return f"pick-up at [{x}, {y}] but the next pickup is at [{px}, {py}]"
    gx, gy = agent.goal
    if (x, y) != agent.goal:
        return f"put-down at [{x}, {y}] is not at the goal [{gx}, {gy}]"
    return f"put-down at the goal [{gx}, {gy}] while carrying nothing"


# ---------------------------------------------------------------- conflicts


def find_conflicts(positions: np.ndarray, agent_ids: list[str] | tuple[str, ...]) -> list[Conflict]:
    """Exact vertex and swap conflicts from positions (N, T+1, 2), sorted by (t, kind, agents).

    Each (pair, t, kind) counts once; following into a cell being vacated is allowed.
    """
    n, steps, _ = positions.shape
    if n < 2:
        return []
    width = int(positions[..., 0].max()) + 1
    cells = positions[..., 1] * width + positions[..., 0]  # (N, T+1)
    ncells = int(cells.max()) + 1
    conflicts = [
        Conflict(kind="vertex", agents=(agent_ids[i], agent_ids[j]), t=t,
                 cell=(int(positions[i, t, 0]), int(positions[i, t, 1])))
        for i, j, t in _vertex_pairs(cells, ncells)
    ]
    conflicts += [
        Conflict(kind="swap", agents=(agent_ids[i], agent_ids[j]), t=t,
                 cell=(int(positions[i, t, 0]), int(positions[i, t, 1])))
        for i, j, t in _swap_pairs(cells, ncells)
    ]
    order = {aid: k for k, aid in enumerate(agent_ids)}
    conflicts.sort(key=lambda c: (c.t, c.kind != "vertex", order[c.agents[0]], order[c.agents[1]]))
    return conflicts


def _groups(keys: np.ndarray) -> list[np.ndarray]:
    """Indices of entries sharing a key, for every key that occurs more than once."""
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]
    dup = sorted_keys[1:] == sorted_keys[:-1]
    if not dup.any():
        return []
    starts = np.flatnonzero(np.concatenate(([True], ~dup)))
    bounds = np.append(starts, len(keys))
    return [order[a:b] for a, b in zip(bounds[:-1], bounds[1:]) if b - a > 1]


def _pairs(members: np.ndarray) -> list[tuple[int, int]]:
    m = sorted(int(v) for v in members)
    return [(m[a], m[b]) for a in range(len(m)) for b in range(a + 1, len(m))]


def _vertex_pairs(cells: np.ndarray, ncells: int) -> list[tuple[int, int, int]]:
    n, steps = cells.shape
    keys = (np.arange(steps)[None, :] * ncells + cells).ravel()
    out = []
    for group in _groups(keys):
        t = int(group[0] % steps)
        out.extend((i, j, t) for i, j in _pairs(group // steps))
    return out


def _swap_pairs(cells: np.ndarray, ncells: int) -> list[tuple[int, int, int]]:
    a, b = cells[:, :-1], cells[:, 1:]
    moving = a != b
    agent_idx, t_idx = np.nonzero(moving)
    if agent_idx.size < 2:
        return []
    lo = np.minimum(a, b)[moving]
    hi = np.maximum(a, b)[moving]
    forward = (a < b)[moving]
    keys = (t_idx * ncells + lo) * ncells + hi
    out = []
    for group in _groups(keys):
        t = int(t_idx[group[0]])
        ups = sorted(int(agent_idx[g]) for g in group if forward[g])
        downs = sorted(int(agent_idx[g]) for g in group if not forward[g])
        out.extend((min(i, j), max(i, j), t) for i in ups for j in downs)
    return sorted(out, key=lambda p: (p[2], p[0], p[1]))


# ---------------------------------------------------------------- success and costs


def _task_success(instance: Instance, positions: np.ndarray, delivered: np.ndarray) -> list[bool]:
    out = []
    for i, agent in enumerate(instance.agents):
        if agent.pickups:
            out.append(int(delivered[i]) == len(agent.pickups))
        else:
            out.append(tuple(int(v) for v in positions[i, -1]) == agent.goal)
    return out


def _costs(positions: np.ndarray) -> list[int]:
    """Each agent's last arrival at its final cell: waiting there afterwards is free."""
    final = positions[:, -1:, :]
    away = np.any(positions != final, axis=2)  # (N, T+1)
    steps = positions.shape[1]
    last_away = np.where(away.any(axis=1), steps - 1 - np.argmax(away[:, ::-1], axis=1), -1)
    return [int(v) + 1 for v in last_away]


def single_agent_instance(instance: Instance, agent_id: str) -> Instance:
    """The instance with only this agent: for checking one agent's plan alone."""
    return instance.model_copy(update={"agents": (instance.agent(agent_id),)})
