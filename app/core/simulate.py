"""The exact simulator: ground truth for positions, invalid actions, conflicts and task success.

Semantics are those of docs/domain.md. The simulation is vectorised over agents; conflicts are found by
sorting hashed (t, cell) keys, O(N*T log(N*T)), never by comparing every pair of agents.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from itertools import chain

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, computed_field, field_serializer

from app.core.domain import ACTION_INDEX, ACTIONS, Instance, JointPlan, parse_joint_plan
from app.core.models import Conflict, InvalidAction

_DX = np.array([0, 0, 1, -1, 0, 0, 0], dtype=np.int64)
_DY = np.array([1, -1, 0, 0, 0, 0, 0], dtype=np.int64)
_PICK = ACTION_INDEX["pick-up"]
_PUT = ACTION_INDEX["put-down"]


def action_indices(plan: JointPlan) -> np.ndarray:
    """The plan as an int array of shape (N, T) of indices into ``ACTIONS`` (one byte each)."""
    n, horizon = len(plan.actions), plan.horizon
    flat = map(ACTION_INDEX.__getitem__, chain.from_iterable(plan.actions))
    return np.fromiter(flat, dtype=np.int8, count=n * horizon).reshape(n, horizon)


@dataclass(frozen=True)
class ConflictArrays:
    """Every exact conflict as parallel arrays, sorted by (t, vertex before swap, i, j): agent indices i < j,
    the step t, whether it is a swap, and the first agent's cell (x, y) at t."""

    i: np.ndarray
    j: np.ndarray
    t: np.ndarray
    is_swap: np.ndarray
    x: np.ndarray
    y: np.ndarray

    def __len__(self) -> int:
        return int(self.i.size)

    def agents(self) -> np.ndarray:
        """The sorted indices of the agents in at least one conflict."""
        return np.union1d(self.i, self.j)

    def build(self, agent_ids: list[str] | tuple[str, ...]) -> list[Conflict]:
        """The conflicts as objects (about 70 us each: built only when asked for)."""
        kinds = ("vertex", "swap")
        columns = (v.tolist() for v in (self.is_swap, self.i, self.j, self.t, self.x, self.y))
        return [
            Conflict(kind=kinds[k], agents=(agent_ids[a], agent_ids[b]), t=tt, cell=(cx, cy))
            for k, a, b, tt, cx, cy in zip(*columns)
        ]


class SimulationResult(BaseModel):
    """What the simulator found. ``conflicts`` are built from ``conflict_arrays`` on first access: the counts,
    ``conflict_free`` and ``agents_in_conflict`` never build them."""

    model_config = ConfigDict(arbitrary_types_allowed=True, frozen=True)

    agent_ids: tuple[str, ...]
    horizon: int
    positions: np.ndarray  # (N, T+1, 2): pos_i(t) as [x, y]
    invalid_actions: tuple[InvalidAction, ...]
    conflict_arrays: ConflictArrays = Field(exclude=True, repr=False)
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

    @computed_field  # type: ignore[prop-decorator]
    @cached_property
    def conflicts(self) -> tuple[Conflict, ...]:
        return tuple(self.conflict_arrays.build(self.agent_ids))

    @property
    def agents_in_conflict(self) -> np.ndarray:
        """The sorted indices of the agents in at least one conflict."""
        return self.conflict_arrays.agents()

    @property
    def total_conflicts(self) -> int:
        return self.vertex_conflicts + self.swap_conflicts


def simulate(instance: Instance, plans: JointPlan | dict | list) -> SimulationResult:
    """Run the joint plan on the instance and report everything docs/domain.md defines."""
    plan = parse_joint_plan(plans, instance)
    actions = action_indices(plan)
    positions, invalid, delivered, pickup_state = _transition(instance, actions)
    conflicts = conflict_arrays(positions)
    ids = instance.agent_ids
    success = _task_success(instance, positions, delivered)
    costs = _costs(positions)
    n_vertex = len(conflicts) - int(conflicts.is_swap.sum())
    return SimulationResult(
        agent_ids=tuple(ids),
        horizon=actions.shape[1],
        positions=positions,
        invalid_actions=tuple(_describe_invalid(instance, actions, positions, invalid, pickup_state)),
        conflict_arrays=conflicts,
        vertex_conflicts=n_vertex,
        swap_conflicts=len(conflicts) - n_vertex,
        agent_success=dict(zip(ids, success)),
        delivered=dict(zip(ids, (int(d) for d in delivered))),
        costs=dict(zip(ids, costs)),
        conflict_free=not len(conflicts),
        success=not len(conflicts) and all(success),
        sum_of_costs=sum(costs),
        makespan=max(costs, default=0),
    )


# ---------------------------------------------------------------- transition


def _move_table(grid) -> np.ndarray:
    """Cell index ``y * width + x`` after each action from each cell, shape (cells, K).

    An invalid move (off the grid, into an obstacle) and every non-move action leave the agent in its cell.
    """
    width, height = grid.width, grid.height
    cells = np.arange(width * height, dtype=np.int32)
    x, y = cells % width, cells // width
    blocked = ~grid.free_mask
    table = np.repeat(cells[:, None], len(ACTIONS), axis=1)
    for k in range(4):
        tx, ty = x + _DX[k], y + _DY[k]
        target = ty * width + tx
        ok = (tx >= 0) & (tx < width) & (ty >= 0) & (ty < height)
        ok[ok] = ~blocked[target[ok]]
        table[ok, k] = target[ok]
    return table


def _transition(instance: Instance, actions: np.ndarray):
    """Positions (N, T+1, 2), an invalid mask (N, T), the number of packages each agent delivered, and the
    pickup state (next pickup, carrying) at every invalid pick-up or put-down, keyed by (agent, t).

    Moves never depend on the pickup state, so the cells follow from one table lookup per step for all
    agents at once; the (few) pick-up and put-down steps are then replayed in time order per agent.
    """
    n, horizon = actions.shape
    width = instance.grid.width
    flat_table = _move_table(instance.grid).ravel()
    k = len(ACTIONS)
    cells = np.empty((n, horizon + 1), dtype=np.int32)  # cell ids: at most 2^20 cells (Limits)
    cells[:, 0] = [a.start[1] * width + a.start[0] for a in instance.agents]
    for t in range(horizon):
        cells[:, t + 1] = flat_table[cells[:, t].astype(np.int64) * k + actions[:, t]]
    invalid = (actions < 4) & (cells[:, 1:] == cells[:, :-1])  # a valid move always changes the cell
    delivered, pickup_state = _replay_deliveries(instance, actions, cells, invalid)
    positions = np.stack((cells % width, cells // width), axis=2).astype(np.int64)
    return positions, invalid, delivered, pickup_state


def _replay_deliveries(instance: Instance, actions: np.ndarray, cells: np.ndarray, invalid: np.ndarray):
    """Pick-up and put-down steps in time order per agent: marks the invalid ones in ``invalid``; returns the
    packages delivered per agent and the pickup state at each invalid one (see :func:`_transition`)."""
    width = instance.grid.width
    n = len(instance.agents)
    event_i, event_t = np.nonzero((actions == _PICK) | (actions == _PUT))  # sorted by agent, then t
    pickups = [[y * width + x for x, y in a.pickups] for a in instance.agents]
    goals = [a.goal[1] * width + a.goal[0] for a in instance.agents]
    next_pickup, carrying, delivered = [0] * n, [0] * n, [0] * n
    state_at_invalid = {}
    events = zip(
        event_i.tolist(), event_t.tolist(), cells[event_i, event_t].tolist(), actions[event_i, event_t].tolist()
    )
    for i, t, here, action in events:
        if action == _PICK:
            if next_pickup[i] < len(pickups[i]) and here == pickups[i][next_pickup[i]]:
                next_pickup[i] += 1
                carrying[i] += 1
                continue
        elif here == goals[i] and carrying[i] > 0:
            delivered[i] += carrying[i]
            carrying[i] = 0
            continue
        state_at_invalid[(i, t)] = (next_pickup[i], carrying[i])
    if state_at_invalid:
        bad_i, bad_t = zip(*state_at_invalid)
        invalid[list(bad_i), list(bad_t)] = True
    return np.array(delivered, dtype=np.int64), state_at_invalid


def _describe_invalid(
    instance: Instance,
    actions: np.ndarray,
    positions: np.ndarray,
    invalid: np.ndarray,
    pickup_state: dict[tuple[int, int], tuple[int, int]],
) -> list[InvalidAction]:
    """Reasons for the invalid steps, sorted by (t, agent); ``pickup_state`` is (next pickup, carrying)
    at each invalid pick-up or put-down."""
    grid = instance.grid
    steps, agents = np.nonzero(invalid.T)
    out = []
    for t, i in zip(steps.tolist(), agents.tolist()):
        agent, name = instance.agents[i], ACTIONS[actions[i, t]]
        x, y = positions[i, t].tolist()
        next_pickup, carrying = pickup_state.get((i, t), (0, 0))
        out.append(
            InvalidAction(
                agent=agent.id, t=t, action=name, reason=_reason(name, (x, y), agent, next_pickup, carrying, grid)
            )
        )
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
    return conflict_arrays(positions).build(agent_ids)


def conflict_arrays(positions: np.ndarray) -> ConflictArrays:
    """:func:`find_conflicts` as arrays of agent indices, without building an object per conflict."""
    if positions.shape[0] < 2:
        empty = np.zeros(0, dtype=np.int64)
        return ConflictArrays(empty, empty, empty, empty.astype(bool), empty, empty)
    width = int(positions[..., 0].max()) + 1
    i, j, t, is_swap = conflict_pairs(positions[..., 1] * width + positions[..., 0])
    return ConflictArrays(i, j, t, is_swap, positions[i, t, 0], positions[i, t, 1])


def conflict_pairs(cells: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The conflict finder: every vertex and swap conflict among paths of cell ids (N, T+1), any numbering.

    Returns arrays ``(i, j, t, is_swap)`` with i < j, sorted by (t, vertex before swap, i, j): a vertex
    conflict has both agents in one cell at t, a swap has them cross one edge between t and t+1.
    """
    cells = np.asarray(cells, dtype=np.int64)
    if cells.shape[0] < 2:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, empty, empty.astype(bool)
    ncells = int(cells.max()) + 1
    vertex, swap = _vertex_pairs(cells, ncells), _swap_pairs(cells, ncells)
    i, j, t = (np.concatenate((v, s)) for v, s in zip(vertex, swap))
    is_swap = np.repeat([False, True], [len(vertex[0]), len(swap[0])])
    order = np.lexsort((j, i, is_swap, t))
    return i[order], j[order], t[order], is_swap[order]


def _pairs_within_runs(sorted_keys: np.ndarray, partner_start: np.ndarray | None = None):
    """Positions (p, q), p < q, of every pair of entries with equal keys in a sorted key array.

    With ``partner_start`` (for each entry, where its partners begin in its run), an entry pairs only with
    the entries from there to the end of its run.
    """
    size = sorted_keys.size
    if size == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty
    new_run = np.concatenate(([True], sorted_keys[1:] != sorted_keys[:-1]))
    run_id = np.cumsum(new_run) - 1
    run_end = np.append(np.flatnonzero(new_run)[1:], size)[run_id]  # one past each entry's run
    first_partner = np.arange(1, size + 1) if partner_start is None else partner_start
    count = np.maximum(run_end - first_partner, 0)
    p = np.repeat(np.arange(size), count)
    offset = np.arange(p.size) - np.repeat(np.cumsum(count) - count, count)
    return p, np.repeat(first_partner, count) + offset


def _vertex_pairs(cells: np.ndarray, ncells: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(i, j, t) arrays, i < j, of every pair of agents in the same cell at the same time."""
    n, steps = cells.shape
    keys = (np.arange(steps)[None, :] * ncells + cells).ravel()  # entry f is agent f // steps at t = f % steps
    order = np.argsort(keys, kind="stable")  # equal keys keep increasing agent order
    sorted_keys = keys[order]
    del keys
    # only the entries of runs of two or more (few): the pairs' arrays then grow with the conflicts, not N x T
    same = sorted_keys[1:] == sorted_keys[:-1]
    shared = np.flatnonzero(np.concatenate(([False], same)) | np.concatenate((same, [False])))
    order = order[shared]
    p, q = _pairs_within_runs(sorted_keys[shared])
    return order[p] // steps, order[q] // steps, order[p] % steps


def _swap_pairs(cells: np.ndarray, ncells: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(i, j, t) arrays, i < j, of every pair of agents crossing the same edge in opposite directions."""
    a, b = cells[:, :-1], cells[:, 1:]
    moving = a != b
    agent_idx, t_idx = np.nonzero(moving)
    lo = np.minimum(a, b)[moving]
    hi = np.maximum(a, b)[moving]
    forward = (a < b)[moving]
    edge = (t_idx * ncells + lo) * ncells + hi
    key = edge * 2 + forward
    order = np.argsort(key, kind="stable")  # per edge: backward movers, then forward movers
    edge, key, forward = edge[order], key[order], forward[order]
    # a backward mover pairs with the forward movers of its edge, which start at the first forward entry
    partner_start = np.where(forward, edge.size, np.searchsorted(key, edge * 2 + 1))
    p, q = _pairs_within_runs(edge, partner_start)
    i, j = agent_idx[order[p]], agent_idx[order[q]]
    return np.minimum(i, j), np.maximum(i, j), t_idx[order[p]]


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
