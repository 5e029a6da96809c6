"""Domain model: grids, agents, instances and joint plans (DESIGN section 4).

Coordinates are ``[x, y]`` with ``0 <= x < width`` and ``0 <= y < height``; ``move-N`` is y+1,
``move-S`` y-1, ``move-E`` x+1, ``move-W`` x-1. The action order below is the tensor's action mode.
Every validation error names the field and the offending value.
"""

from __future__ import annotations

import re
from functools import cached_property
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

ACTIONS: tuple[str, ...] = ("move-N", "move-S", "move-E", "move-W", "pick-up", "put-down", "wait")
K = len(ACTIONS)
ACTION_INDEX = {name: k for k, name in enumerate(ACTIONS)}
_ACTION_NAMES = frozenset(ACTIONS)
WAIT = ACTION_INDEX["wait"]
MOVES: dict[str, tuple[int, int]] = {"move-N": (0, 1), "move-S": (0, -1), "move-E": (1, 0), "move-W": (-1, 0)}

# Documented limits: instances beyond these are refused with a clear message.
MAX_GRID_SIDE = 1024
MAX_AGENTS = 10_000
MAX_HORIZON = 4096

AGENT_ID_PATTERN = re.compile(r"^[A-Za-z0-9_-]{1,32}$")

Cell = tuple[int, int]


class DomainError(ValueError):
    """Bad input: ``field`` is the JSON path of the offending value, ``message`` says what is wrong."""

    def __init__(self, field: str, message: str):
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}" if field else message)

    def __reduce__(self):  # picklable, so it crosses from a worker process as it is
        return (type(self), (self.field, self.message))


class Grid(BaseModel):
    model_config = ConfigDict(frozen=True)

    width: int
    height: int
    obstacles: tuple[Cell, ...] = ()

    def inside(self, cell: Cell) -> bool:
        return 0 <= cell[0] < self.width and 0 <= cell[1] < self.height

    @cached_property
    def blocked(self) -> frozenset[Cell]:
        return frozenset(self.obstacles)

    def free(self, cell: Cell) -> bool:
        return self.inside(cell) and cell not in self.blocked


class Agent(BaseModel):
    model_config = ConfigDict(frozen=True)

    id: str
    start: Cell
    pickups: tuple[Cell, ...] = ()
    goal: Cell


class Instance(BaseModel):
    """A multi-agent planning problem: a grid, a horizon T and agents with start, pickups and goal."""

    model_config = ConfigDict(frozen=True)

    name: str = "instance"
    grid: Grid
    horizon: int
    agents: tuple[Agent, ...]

    @property
    def agent_ids(self) -> list[str]:
        return [a.id for a in self.agents]

    def agent(self, agent_id: str) -> Agent:
        for a in self.agents:
            if a.id == agent_id:
                return a
        raise KeyError(agent_id)

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "grid": {
                "width": self.grid.width,
                "height": self.grid.height,
                "obstacles": [list(c) for c in self.grid.obstacles],
            },
            "horizon": self.horizon,
            "agents": [
                {"id": a.id, "start": list(a.start), "pickups": [list(p) for p in a.pickups], "goal": list(a.goal)}
                for a in self.agents
            ],
        }


class JointPlan(BaseModel):
    """One action list per agent, all of length T, in agent order.

    ``padded`` maps an agent id to the number of ``wait`` actions appended to reach the horizon.
    """

    model_config = ConfigDict(frozen=True)

    agent_ids: tuple[str, ...]
    actions: tuple[tuple[str, ...], ...]
    padded: dict[str, int] = Field(default_factory=dict)

    @property
    def horizon(self) -> int:
        return len(self.actions[0]) if self.actions else 0

    def as_dict(self) -> dict[str, list[str]]:
        return {aid: list(row) for aid, row in zip(self.agent_ids, self.actions)}


# ---------------------------------------------------------------- parsing helpers


def _require_mapping(value: Any, field: str) -> dict:
    if not isinstance(value, dict):
        raise DomainError(field, f"expected an object, got {_show(value)}")
    return value


def _show(value: Any) -> str:
    text = repr(value) if isinstance(value, str) else _json_like(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _json_like(value: Any) -> str:
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_json_like(v) for v in value) + "]"
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return repr(value)
    if isinstance(value, dict):
        return "{...}"
    return str(value)


def _int(value: Any, field: str, *, minimum: int | None = None, maximum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        else:
            raise DomainError(field, f"{_show(value)} is not an integer")
    if minimum is not None and value < minimum:
        raise DomainError(field, f"{value} is below the minimum {minimum}")
    if maximum is not None and value > maximum:
        raise DomainError(field, f"{value} is above the limit {maximum}")
    return value


def _cell(value: Any, field: str, grid: tuple[int, int] | None = None) -> Cell:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise DomainError(field, f"{_show(value)} is not a cell [x, y]")
    x = _int(value[0], field)
    y = _int(value[1], field)
    if grid is not None:
        width, height = grid
        if not (0 <= x < width and 0 <= y < height):
            raise DomainError(field, f"[{x}, {y}] is outside the {width}x{height} grid")
    return (x, y)


def _cells(value: Any, field: str, grid: tuple[int, int]) -> list[Cell]:
    if value is None:
        return []
    if not isinstance(value, (list, tuple)):
        raise DomainError(field, f"expected a list of cells [x, y], got {_show(value)}")
    return [_cell(v, f"{field}[{i}]", grid) for i, v in enumerate(value)]


def parse_grid(data: Any, field: str = "grid") -> Grid:
    data = _require_mapping(data, field)
    for key in ("width", "height"):
        if key not in data:
            raise DomainError(f"{field}.{key}", "is required")
    width = _int(data["width"], f"{field}.width", minimum=1, maximum=MAX_GRID_SIDE)
    height = _int(data["height"], f"{field}.height", minimum=1, maximum=MAX_GRID_SIDE)
    obstacles = _cells(data.get("obstacles"), f"{field}.obstacles", (width, height))
    return Grid(width=width, height=height, obstacles=tuple(dict.fromkeys(obstacles)))


def _parse_agent(data: Any, field: str, grid: Grid) -> Agent:
    data = _require_mapping(data, field)
    if "id" not in data:
        raise DomainError(f"{field}.id", "is required")
    agent_id = data["id"]
    if not isinstance(agent_id, str) or not AGENT_ID_PATTERN.match(agent_id):
        raise DomainError(f"{field}.id", f"{_show(agent_id)} is not a valid id (1 to 32 of A-Z a-z 0-9 _ -)")
    size = (grid.width, grid.height)
    for key in ("start", "goal"):
        if key not in data:
            raise DomainError(f"{field}.{key}", "is required")
    start = _cell(data["start"], f"{field}.start", size)
    goal = _cell(data["goal"], f"{field}.goal", size)
    if "pickups" in data and "pickup" in data:
        raise DomainError(f"{field}.pickup", "give either 'pickup' or 'pickups', not both")
    if "pickup" in data:
        pickups = [] if data["pickup"] is None else [_cell(data["pickup"], f"{field}.pickup", size)]
        pickup_field = f"{field}.pickup"
    else:
        pickups = _cells(data.get("pickups"), f"{field}.pickups", size)
        pickup_field = f"{field}.pickups"
    blocked = grid.blocked
    if start in blocked:
        raise DomainError(f"{field}.start", f"[{start[0]}, {start[1]}] is an obstacle")
    if goal in blocked:
        raise DomainError(f"{field}.goal", f"[{goal[0]}, {goal[1]}] is an obstacle")
    for i, p in enumerate(pickups):
        if p in blocked:
            where = pickup_field if pickup_field.endswith("pickup") else f"{pickup_field}[{i}]"
            raise DomainError(where, f"[{p[0]}, {p[1]}] is an obstacle")
    return Agent(id=agent_id, start=start, pickups=tuple(pickups), goal=goal)


def parse_instance(data: Any, field: str = "") -> Instance:
    """Validate instance JSON (DESIGN section 4) and return an :class:`Instance`.

    ``field`` prefixes error paths (``"instance"`` inside a request body; empty for a whole document).
    """
    if isinstance(data, Instance):
        return data
    prefix = f"{field}." if field else ""
    data = _require_mapping(data, field or "instance")
    name = data.get("name", "instance")
    if not isinstance(name, str) or len(name) > 200:
        raise DomainError(f"{prefix}name", f"{_show(name)} is not a name (a string of at most 200 characters)")
    if "grid" not in data:
        raise DomainError(f"{prefix}grid", "is required")
    grid = parse_grid(data["grid"], f"{prefix}grid")
    if "horizon" not in data:
        raise DomainError(f"{prefix}horizon", "is required")
    horizon = _int(data["horizon"], f"{prefix}horizon", minimum=1, maximum=MAX_HORIZON)
    raw_agents = data.get("agents")
    if not isinstance(raw_agents, list) or not raw_agents:
        raise DomainError(f"{prefix}agents", f"expected a non-empty list of agents, got {_show(raw_agents)}")
    if len(raw_agents) > MAX_AGENTS:
        raise DomainError(f"{prefix}agents", f"{len(raw_agents)} agents is above the limit {MAX_AGENTS}")
    agents: list[Agent] = []
    seen_ids: dict[str, int] = {}
    seen_starts: dict[Cell, int] = {}
    for i, raw in enumerate(raw_agents):
        agent = _parse_agent(raw, f"{prefix}agents[{i}]", grid)
        if agent.id in seen_ids:
            raise DomainError(
                f"{prefix}agents[{i}].id", f"'{agent.id}' is a duplicate of agents[{seen_ids[agent.id]}].id"
            )
        if agent.start in seen_starts:
            x, y = agent.start
            raise DomainError(
                f"{prefix}agents[{i}].start",
                f"[{x}, {y}] is also the start of agents[{seen_starts[agent.start]}]",
            )
        seen_ids[agent.id] = i
        seen_starts[agent.start] = i
        agents.append(agent)
    return Instance(name=name, grid=grid, horizon=horizon, agents=tuple(agents))


def _is_action(value: Any) -> bool:
    return isinstance(value, str) and value in ACTION_INDEX


def _parse_row(value: Any, field: str) -> list[str]:
    if not isinstance(value, (list, tuple)):
        raise DomainError(field, f"expected a list of actions, got {_show(value)}")
    if len(value) > MAX_HORIZON:
        raise DomainError(field, f"{len(value)} actions is above the limit {MAX_HORIZON}")
    row = list(value)
    # checked as a whole first: rows are parsed at every simulation, and naming each step costs more than the check
    try:
        valid = _ACTION_NAMES.issuperset(row)
    except TypeError:  # an unhashable step (a list, an object): found below
        valid = False
    if not valid:
        t, bad = next((t, a) for t, a in enumerate(row) if not _is_action(a))
        raise DomainError(f"{field}[{t}]", f"{_show(bad)} is not an action (expected one of {', '.join(ACTIONS)})")
    return row


def _rows_by_agent(plans: Any, instance: Instance | None, field: str) -> tuple[list[str], list[list[str]]]:
    if isinstance(plans, dict):
        if not plans:
            raise DomainError(field, "no plans given")
        if instance is not None:
            known = set(instance.agent_ids)
            for aid in plans:
                if aid not in known:
                    raise DomainError(f"{field}.{aid}", f"'{aid}' is not an agent of the instance")
            missing = [aid for aid in instance.agent_ids if aid not in plans]
            if missing:
                raise DomainError(field, f"no plan for agent '{missing[0]}'")
            ids = instance.agent_ids
        else:
            ids = list(plans)
            for aid in ids:
                if not isinstance(aid, str) or not AGENT_ID_PATTERN.match(aid):
                    raise DomainError(f"{field}.{aid}", f"{_show(aid)} is not a valid agent id")
            if len(ids) > MAX_AGENTS:
                raise DomainError(field, f"{len(ids)} agents is above the limit {MAX_AGENTS}")
        return ids, [_parse_row(plans[aid], f"{field}.{aid}") for aid in ids]
    if isinstance(plans, (list, tuple)):
        if not plans:
            raise DomainError(field, "no plans given")
        if instance is not None:
            if len(plans) != len(instance.agents):
                raise DomainError(field, f"{len(plans)} plans given for {len(instance.agents)} agents of the instance")
            ids = instance.agent_ids
        else:
            if len(plans) > MAX_AGENTS:
                raise DomainError(field, f"{len(plans)} agents is above the limit {MAX_AGENTS}")
            ids = [f"a{i}" for i in range(len(plans))]
        return ids, [_parse_row(row, f"{field}[{i}]") for i, row in enumerate(plans)]
    raise DomainError(field, f"expected an object by agent id or a list of action lists, got {_show(plans)}")


def parse_joint_plan(plans: Any, instance: Instance | dict | None = None, field: str = "plans") -> JointPlan:
    """Validate plans (a mapping by agent id, or a list in agent order) into a :class:`JointPlan`.

    With an instance, shorter plans are padded with ``wait`` up to the horizon (reported in ``padded``);
    longer ones are refused. Without one, all plans are padded to the longest.
    Lists without an instance get the ids ``a0, a1, ...``.
    """
    if isinstance(plans, JointPlan):
        return plans
    if isinstance(instance, dict):
        instance = parse_instance(instance)
    ids, rows = _rows_by_agent(plans, instance, field)
    if instance is not None:
        horizon = instance.horizon
        for aid, row, i in zip(ids, rows, range(len(rows))):
            if len(row) > horizon:
                where = f"{field}.{aid}" if isinstance(plans, dict) else f"{field}[{i}]"
                raise DomainError(where, f"{len(row)} actions is longer than the horizon {horizon}")
    else:
        horizon = max(len(r) for r in rows)
        if horizon == 0:
            raise DomainError(field, "every plan is empty")
    padded = {aid: horizon - len(row) for aid, row in zip(ids, rows) if len(row) < horizon}
    actions = tuple(tuple(row) + ("wait",) * (horizon - len(row)) for row in rows)
    return JointPlan(agent_ids=tuple(ids), actions=actions, padded=padded)


def parse_joint_plan_document(data: Any) -> tuple[JointPlan, Instance | None]:
    """A joint-plan document ``{"plans": ..., "instance": {...}?}`` (DESIGN section 4)."""
    data = _require_mapping(data, "document")
    if "plans" not in data:
        raise DomainError("plans", "is required")
    instance = parse_instance(data["instance"], "instance") if data.get("instance") is not None else None
    return parse_joint_plan(data["plans"], instance), instance
