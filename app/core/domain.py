"""Domain model: grids, agents, instances and joint plans (docs/domain.md).

Coordinates are ``[x, y]`` with ``0 <= x < width`` and ``0 <= y < height``; ``move-N`` is y+1,
``move-S`` y-1, ``move-E`` x+1, ``move-W`` x-1. The action order below is the tensor's action mode.
Every validation error names the field and the offending value.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel, ConfigDict, Field, model_validator

if TYPE_CHECKING:
    import numpy as np

ACTIONS: tuple[str, ...] = ("move-N", "move-S", "move-E", "move-W", "pick-up", "put-down", "wait")
K = len(ACTIONS)
ACTION_INDEX = {name: k for k, name in enumerate(ACTIONS)}
_ACTION_NAMES = frozenset(ACTIONS)
WAIT = ACTION_INDEX["wait"]
MOVES: dict[str, tuple[int, int]] = {"move-N": (0, 1), "move-S": (0, -1), "move-E": (1, 0), "move-W": (-1, 0)}

# Documented default limits (docs/configuration.md): instances beyond them are refused, naming the limit.
MAX_GRID_CELLS = 2**20  # width x height: orz900d, the benchmark's largest map, has 978,096
MAX_AGENTS = 10_000
MAX_AGENT_STEPS = 20_000_000  # agents x horizon, the size of a joint plan
ROWS_FORM_CELLS = 65_536  # grids with more cells are written as rows of text (see Grid), smaller ones as obstacles
FREE, BLOCKED = ".", "@"

AGENT_ID_PATTERN = re.compile(r"^[A-Za-z0-9_-]{1,32}$")
_LACAM_CELL = re.compile(r"\((-?\d+),(-?\d+)\)")
_MOVE_OF_STEP = {step: name for name, step in MOVES.items()}

Cell = tuple[int, int]


@dataclass(frozen=True)
class Limits:
    """What one instance or joint plan may hold; the service reads them from its settings."""

    max_grid_cells: int = MAX_GRID_CELLS
    max_agents: int = MAX_AGENTS
    max_agent_steps: int = MAX_AGENT_STEPS  # agents x horizon

    def max_horizon(self, agents: int) -> int:
        return self.max_agent_steps // max(agents, 1)

    def horizon_problem(self, horizon: int, agents: int) -> str | None:
        """Why a horizon is too long for this many agents, or None."""
        if horizon <= self.max_horizon(agents):
            return None
        return (
            f"{horizon} steps for {agents} agents is above the limit of {self.max_agent_steps} "
            f"agent-steps (agents x horizon): at most {self.max_horizon(agents)} steps"
        )


DEFAULT_LIMITS = Limits()


class DomainError(ValueError):
    """Bad input: ``field`` is the JSON path of the offending value, ``message`` says what is wrong."""

    def __init__(self, field: str, message: str):
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}" if field else message)

    def __reduce__(self):  # picklable, so it crosses from a worker process as it is
        return (type(self), (self.field, self.message))


class Grid(BaseModel):
    """A grid of ``width x height`` cells, held as ``rows``: the lines of the map as text, the first line on top
    (y = height - 1), ``.`` free and ``@`` blocked; one byte per cell. ``Grid(width=, height=, obstacles=)``
    builds one from obstacle cells."""

    model_config = ConfigDict(frozen=True)

    width: int
    height: int
    rows: tuple[str, ...]

    @model_validator(mode="before")
    @classmethod
    def _from_obstacles(cls, data: Any) -> Any:
        if isinstance(data, dict) and "rows" not in data:
            data = dict(data)
            data["rows"] = rows_with_obstacles(data["width"], data["height"], data.pop("obstacles", ()))
        return data

    def __eq__(self, other: object) -> bool:  # the fields only: the cached views (a numpy mask) stay out
        if not isinstance(other, Grid):
            return NotImplemented
        return (self.width, self.height, self.rows) == (other.width, other.height, other.rows)

    def __hash__(self) -> int:
        return hash((self.width, self.height, self.rows))

    @classmethod
    def of_obstacles(cls, width: int, height: int, obstacles: Iterable[Cell]) -> Grid:
        return cls(width=width, height=height, rows=rows_with_obstacles(width, height, obstacles))

    def inside(self, cell: Cell) -> bool:
        return 0 <= cell[0] < self.width and 0 <= cell[1] < self.height

    @cached_property
    def free_mask(self) -> np.ndarray:
        """Per cell id ``y * width + x``: True where the cell is free."""
        import numpy as np  # here: the models, and the client through them, load without numpy

        text = "".join(reversed(self.rows)).encode("ascii")
        return np.frombuffer(text, dtype=np.uint8) == ord(FREE)

    @cached_property
    def obstacles(self) -> tuple[Cell, ...]:
        """The blocked cells, sorted by x, then y."""
        top = self.height - 1
        return tuple(
            (x, top - r) for x in range(self.width) for r in range(self.height - 1, -1, -1) if self.rows[r][x] != FREE
        )

    @cached_property
    def blocked(self) -> frozenset[Cell]:
        return frozenset(self.obstacles)

    def free(self, cell: Cell) -> bool:
        x, y = cell
        return self.inside(cell) and self.rows[self.height - 1 - y][x] == FREE

    def to_json(self) -> dict[str, Any]:
        """Obstacles as ``[x, y]`` pairs up to ``ROWS_FORM_CELLS`` cells, rows of text beyond."""
        if self.width * self.height > ROWS_FORM_CELLS:
            return {"width": self.width, "height": self.height, "rows": list(self.rows)}
        return {"width": self.width, "height": self.height, "obstacles": [list(c) for c in self.obstacles]}


def rows_with_obstacles(width: int, height: int, obstacles) -> tuple[str, ...]:
    """The rows of a ``width x height`` grid (the first on top) with these cells ``[x, y]`` blocked."""
    cells = bytearray(FREE.encode() * (width * height))
    for x, y in obstacles:
        cells[(height - 1 - y) * width + x] = ord(BLOCKED)
    text = cells.decode("ascii")
    return tuple(text[r * width : (r + 1) * width] for r in range(height))


class Agent(BaseModel):
    model_config = ConfigDict(frozen=True)

    id: str
    start: Cell
    pickups: tuple[Cell, ...] = ()
    goal: Cell


class Instance(BaseModel):
    """A multi-agent planning problem: a grid, a horizon T and agents with start, pickups and goal.

    ``horizon_soft``: T is a first estimate (a MovingAI import's derived one) rather than a deadline: plans
    may be longer (a repair returns them when that is what solves it), and T is then their length."""

    model_config = ConfigDict(frozen=True)

    name: str = "instance"
    grid: Grid
    horizon: int
    agents: tuple[Agent, ...]
    horizon_soft: bool = False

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
            "grid": self.grid.to_json(),
            "horizon": self.horizon,
            **({"horizon_soft": True} if self.horizon_soft else {}),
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


def parse_grid(data: Any, field: str = "grid", limits: Limits | None = DEFAULT_LIMITS) -> Grid:
    """A grid ``{"width", "height", "obstacles": [[x, y], ...]}`` or ``{"width", "height", "rows": [...]}``
    (see :class:`Grid`); ``limits=None`` for a grid checked before (a stored job's)."""
    data = _require_mapping(data, field)
    for key in ("width", "height"):
        if key not in data:
            raise DomainError(f"{field}.{key}", "is required")
    width = _int(data["width"], f"{field}.width", minimum=1)
    height = _int(data["height"], f"{field}.height", minimum=1)
    if limits is not None and width * height > limits.max_grid_cells:
        raise DomainError(
            field, f"{width}x{height} is {width * height} cells, above the limit of {limits.max_grid_cells} cells"
        )
    if "rows" in data:
        if data.get("obstacles"):
            raise DomainError(f"{field}.rows", "give either 'rows' or 'obstacles', not both")
        return Grid(width=width, height=height, rows=_rows(data["rows"], f"{field}.rows", width, height))
    obstacles = _cells(data.get("obstacles"), f"{field}.obstacles", (width, height))
    return Grid.of_obstacles(width, height, obstacles)


def _rows(value: Any, field: str, width: int, height: int) -> tuple[str, ...]:
    if not isinstance(value, (list, tuple)) or len(value) != height:
        what = f"{len(value)} rows" if isinstance(value, (list, tuple)) else _show(value)
        raise DomainError(field, f"expected {height} rows (the height), one string per map line, got {what}")
    for r, row in enumerate(value):
        if not isinstance(row, str) or len(row) != width:
            what = f"{len(row)} characters" if isinstance(row, str) else _show(row)
            raise DomainError(f"{field}[{r}]", f"expected {width} characters (the width), got {what}")
        bad = set(row) - {FREE, BLOCKED}
        if bad:
            raise DomainError(f"{field}[{r}]", f"{_show(min(bad))} at column {row.index(min(bad))} is not '.' or '@'")
    return tuple(value)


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
    if not grid.free(start):
        raise DomainError(f"{field}.start", f"[{start[0]}, {start[1]}] is an obstacle")
    if not grid.free(goal):
        raise DomainError(f"{field}.goal", f"[{goal[0]}, {goal[1]}] is an obstacle")
    for i, p in enumerate(pickups):
        if not grid.free(p):
            where = pickup_field if pickup_field.endswith("pickup") else f"{pickup_field}[{i}]"
            raise DomainError(where, f"[{p[0]}, {p[1]}] is an obstacle")
    return Agent(id=agent_id, start=start, pickups=tuple(pickups), goal=goal)


def parse_instance(data: Any, field: str = "", limits: Limits | None = DEFAULT_LIMITS) -> Instance:
    """Validate instance JSON (docs/domain.md) and return an :class:`Instance`.

    ``field`` prefixes error paths (``"instance"`` inside a request body; empty for a whole document).
    ``limits=None`` skips the size limits, for an instance checked before (a stored job's).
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
    grid = parse_grid(data["grid"], f"{prefix}grid", limits)
    raw_agents = data.get("agents")
    if not isinstance(raw_agents, list) or not raw_agents:
        raise DomainError(f"{prefix}agents", f"expected a non-empty list of agents, got {_show(raw_agents)}")
    if limits is not None and len(raw_agents) > limits.max_agents:
        raise DomainError(f"{prefix}agents", f"{len(raw_agents)} agents is above the limit of {limits.max_agents}")
    if "horizon" not in data:
        raise DomainError(f"{prefix}horizon", "is required")
    horizon = _int(data["horizon"], f"{prefix}horizon", minimum=1)
    problem = limits.horizon_problem(horizon, len(raw_agents)) if limits is not None else None
    if problem:
        raise DomainError(f"{prefix}horizon", problem)
    horizon_soft = data.get("horizon_soft", False)
    if not isinstance(horizon_soft, bool):
        raise DomainError(f"{prefix}horizon_soft", f"{_show(horizon_soft)} is not true or false")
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
    return Instance(name=name, grid=grid, horizon=horizon, agents=tuple(agents), horizon_soft=horizon_soft)


def _is_action(value: Any) -> bool:
    return isinstance(value, str) and value in ACTION_INDEX


def _parse_row(value: Any, field: str, max_steps: int | None) -> list[str]:
    if not isinstance(value, (list, tuple)):
        raise DomainError(field, f"expected a list of actions, got {_show(value)}")
    if max_steps is not None and len(value) > max_steps:
        raise DomainError(field, f"{len(value)} actions is above the limit of {max_steps} for this many agents")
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


def _is_path(row: Any) -> bool:
    """A position path (cells ``[x, y]``) rather than an action list: its first step is a pair of integers."""
    if not isinstance(row, (list, tuple)) or not row:
        return False
    first = row[0]
    return (
        isinstance(first, (list, tuple))
        and len(first) == 2
        and all(isinstance(v, int) and not isinstance(v, bool) for v in first)
    )


def path_actions(path: Any, agent: Agent, grid: Grid, field: str) -> list[str]:
    """The actions of a position path as lacam3 writes it: the agent's cell at t = 0, 1, ..., each ``[x, y]``
    in MovingAI coordinates (x the column, y the row from the top: flipped as on import), the first its start."""
    cells = [_cell(value, f"{field}[{t}]", (grid.width, grid.height)) for t, value in enumerate(path)]
    cells = [(x, grid.height - 1 - y) for x, y in cells]
    sx, sy = agent.start
    if cells[0] != agent.start:
        x, y = cells[0]
        raise DomainError(
            f"{field}[0]",
            f"[{x}, {grid.height - 1 - y}] is not the start of agent '{agent.id}', [{sx}, {grid.height - 1 - sy}] "
            "in MovingAI coordinates (x the column, y the row from the top)",
        )
    actions = []
    for t in range(1, len(cells)):
        step = (cells[t][0] - cells[t - 1][0], cells[t][1] - cells[t - 1][1])
        if step == (0, 0):
            actions.append("wait")
        elif step in _MOVE_OF_STEP:
            actions.append(_MOVE_OF_STEP[step])
        else:
            raise DomainError(f"{field}[{t}]", f"{_show(path[t])} is not next to {_show(path[t - 1])}, the cell before")
    return actions


def _paths_as_actions(plans: Any, instance: Instance | None, field: str) -> Any:
    """Plans given as position paths (see :func:`path_actions`), turned into action lists; others unchanged."""
    rows: list[tuple[Any, Any]] = (
        list(plans.items())
        if isinstance(plans, dict)
        else list(enumerate(plans))
        if isinstance(plans, (list, tuple))
        else []
    )
    if not any(_is_path(row) for _, row in rows):
        return plans
    if instance is None:
        raise DomainError(field, "position paths need the instance (its starts, and its height to flip y)")
    with_pickups = next((a.id for a in instance.agents if a.pickups), None)
    if with_pickups is not None:
        raise DomainError(
            field,
            f"position paths carry no pick-up or put-down, and agent '{with_pickups}' has pickups: give action lists",
        )
    agents = {a.id: a for a in instance.agents}
    if isinstance(plans, dict):
        by_id: dict[Any, Any] = {}
        for key, row in rows:
            agent = agents.get(key)
            if agent is None:
                raise DomainError(f"{field}.{key}", f"'{key}' is not an agent of the instance")
            by_id[key] = path_actions(row, agent, instance.grid, f"{field}.{key}") if _is_path(row) else row
        return by_id
    if len(rows) > len(instance.agents):
        raise DomainError(field, f"{len(rows)} plans given for {len(instance.agents)} agents of the instance")
    return [
        path_actions(row, instance.agents[i], instance.grid, f"{field}[{i}]") if _is_path(row) else row
        for i, row in rows
    ]


def parse_lacam_result(text: str, field: str = "plans") -> list[list[Cell]]:
    """The agents' position paths of a lacam3 ``result.txt`` (its ``solution=`` lines, ``t:(x,y),(x,y),...``),
    in its MovingAI coordinates, agent by agent."""
    lines = text.splitlines()
    try:
        start = next(k for k, line in enumerate(lines) if line.strip() == "solution=") + 1
    except StopIteration:
        raise DomainError(field, "no 'solution=' line: not a lacam3 result file (or one of an unsolved run)") from None
    steps: list[list[Cell]] = []
    for k, line in enumerate(lines[start:], start=start + 1):
        if not line.strip():
            continue
        t, sep, rest = line.partition(":")
        pairs = _LACAM_CELL.findall(rest)
        if not sep or not t.strip().isdigit() or int(t) != len(steps) or not pairs:
            raise DomainError(field, f"line {k}: {line.strip()[:40]!r} is not '{len(steps)}:(x,y),(x,y),...'")
        if steps and len(pairs) != len(steps[0]):
            raise DomainError(field, f"line {k}: {len(pairs)} agents, the first step has {len(steps[0])}")
        steps.append([(int(x), int(y)) for x, y in pairs])
    if not steps:
        raise DomainError(field, "the 'solution=' section is empty (lacam3 writes none when it found no solution)")
    return [[step[i] for step in steps] for i in range(len(steps[0]))]


def _rows_by_agent(
    plans: Any, instance: Instance | None, field: str, limits: Limits | None
) -> tuple[list[str], list[list[str]]]:
    if isinstance(plans, (dict, list, tuple)) and limits is not None and len(plans) > limits.max_agents:
        raise DomainError(field, f"{len(plans)} agents is above the limit of {limits.max_agents}")
    max_steps = (
        limits.max_horizon(len(plans)) if limits is not None and isinstance(plans, (dict, list, tuple)) else None
    )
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
        return ids, [_parse_row(plans[aid], f"{field}.{aid}", max_steps) for aid in ids]
    if isinstance(plans, (list, tuple)):
        if not plans:
            raise DomainError(field, "no plans given")
        if instance is not None:
            if len(plans) != len(instance.agents):
                raise DomainError(field, f"{len(plans)} plans given for {len(instance.agents)} agents of the instance")
            ids = instance.agent_ids
        else:
            ids = [f"a{i}" for i in range(len(plans))]
        return ids, [_parse_row(row, f"{field}[{i}]", max_steps) for i, row in enumerate(plans)]
    raise DomainError(field, f"expected an object by agent id or a list of action lists, got {_show(plans)}")


def parse_joint_plan(
    plans: Any, instance: Instance | dict | None = None, field: str = "plans", limits: Limits | None = DEFAULT_LIMITS
) -> JointPlan:
    """Validate plans (a mapping by agent id, or a list in agent order) into a :class:`JointPlan`.

    A plan is an action list, or, with an instance without pickups, a position path as lacam3 writes it (see
    :func:`path_actions`); ``plans`` may also be the text of a lacam3 ``result.txt`` (its paths, agent order).

    With an instance, shorter plans are padded with ``wait`` up to the horizon (reported in ``padded``);
    longer ones are refused, unless the instance's horizon is soft: then all are padded to the longer of the
    horizon and the longest plan. Without an instance, all plans are padded to the longest.
    Lists without an instance get the ids ``a0, a1, ...``.
    """
    if isinstance(plans, JointPlan):
        return plans
    if isinstance(instance, dict):
        instance = parse_instance(instance, limits=limits)
    if isinstance(plans, str) and plans.lstrip().startswith("agents="):  # a lacam3 result.txt
        plans = parse_lacam_result(plans, field)
    plans = _paths_as_actions(plans, instance, field)
    ids, rows = _rows_by_agent(plans, instance, field, limits)
    if instance is not None and instance.horizon_soft:
        horizon = max(instance.horizon, max(len(r) for r in rows))
    elif instance is not None:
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


def parse_joint_plan_document(data: Any, limits: Limits | None = DEFAULT_LIMITS) -> tuple[JointPlan, Instance | None]:
    """A joint-plan document ``{"plans": ..., "instance": {...}?}`` (docs/domain.md)."""
    data = _require_mapping(data, "document")
    if "plans" not in data:
        raise DomainError("plans", "is required")
    instance = parse_instance(data["instance"], "instance", limits) if data.get("instance") is not None else None
    return parse_joint_plan(data["plans"], instance, limits=limits), instance
