"""Instances: the paper's five configurations as seeded presets, and the MovingAI benchmark import.

Presets (paper section 5): random delivery problems on a small grid. Every start, goal and package cell is
a distinct free cell; packages are dealt to the agents round-robin (package j to agent j mod N) and each
agent collects its packages in order, then puts them down at its goal. A few random obstacles are placed
(1 on 5x5 grids, 2 on 6x6 grids) and the free cells always stay connected. Each instance is resampled with
the same seeded generator until every agent alone can do its whole task (moves, pick-ups and the put-down)
within the horizon T. The same (name, seed) gives the same instance on every run and platform.

MovingAI import: ``.map`` and ``.scen`` files of the standard MAPF benchmark (Stern et al., SoCS 2019).
MovingAI's y grows downward (row 0 is the top line of the map). We flip it: ``x = column`` and
``y = height - 1 - row``, so the top line of the map file is our top row (y = height - 1) and ``move-N``
(y + 1) goes up one line in the file, as a picture of the map drawn with north up shows it. Scenario
coordinates are flipped the same way. The scenario's last column is an 8-connected (octile) length and is
ignored; distances here are 4-connected BFS. Without a given horizon,
``T = min(longest, 2 * (longest 4-connected start-goal distance of the chosen agents) + 10)``, where
``longest`` is the longest horizon the limits allow for that many agents (``Limits.max_horizon``), and a
chosen agent whose distance alone is above ``longest`` is refused, naming its line. A derived horizon is
soft (``horizon_soft``): a repair may return longer plans when that is what solves the instance; a given
one is hard.
Scenarios have no pickups; ``pickups=K`` adds K per agent, drawn at random (seeded by ``seed``) from the free
cells its start can reach, again until its whole task alone fits ``longest``; the derived horizon then
counts the whole task (moves, pick-ups and the put-down) instead of the start-goal distance.
The grid keeps the map's lines as its rows (``.`` free, ``@`` blocked; ``G`` and ``S`` read as free, ``O``,
``T`` and ``W`` as blocked), so an instance JSON of a large map holds them as text (see ``Grid.to_json``).
"""

from __future__ import annotations

import random
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit
from scipy.sparse.csgraph import connected_components

from app.core.domain import (
    BLOCKED,
    DEFAULT_LIMITS,
    FREE,
    Cell,
    DomainError,
    Grid,
    Instance,
    Limits,
    parse_instance,
)
from app.core.grid import UNREACHABLE, GridIndex, Task, grid_index
from app.core.mapf.astar import shortest_length

MOVINGAI_DIR = Path(__file__).resolve().parent.parent / "data" / "movingai"
MOVINGAI_MAPS = ("empty-8-8", "random-32-32-20", "room-32-32-4", "maze-32-32-2", "warehouse-10-20-10-2-1")


@dataclass(frozen=True)
class PresetSpec:
    agents: int
    size: int
    packages: int
    horizon: int
    obstacles: int

    def describe(self) -> str:
        return (
            f"{self.agents} agents, {self.size}x{self.size} grid, {self.packages} packages, "
            f"T={self.horizon}, {self.obstacles} random obstacle{'s' if self.obstacles != 1 else ''}"
        )


PRESET_SPECS: dict[str, PresetSpec] = {
    "easy": PresetSpec(agents=2, size=5, packages=2, horizon=10, obstacles=1),
    "medium": PresetSpec(agents=3, size=5, packages=3, horizon=15, obstacles=1),
    "hard": PresetSpec(agents=4, size=5, packages=4, horizon=20, obstacles=1),
    "very-hard": PresetSpec(agents=5, size=6, packages=5, horizon=30, obstacles=2),
    "complex": PresetSpec(agents=3, size=6, packages=6, horizon=35, obstacles=2),
}
PRESETS: dict[str, str] = {name: spec.describe() for name, spec in PRESET_SPECS.items()}

_MAX_ATTEMPTS = 10_000


def preset(name: str, seed: int = 0) -> Instance:
    """The paper's configuration ``name`` (see ``PRESETS``) sampled with ``seed``; named ``"<name>-seed<seed>"``."""
    spec = PRESET_SPECS.get(name)
    if spec is None:
        raise DomainError("preset", f"'{name}' is not a preset (known: {', '.join(PRESET_SPECS)})")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise DomainError("seed", f"{seed!r} is not a non-negative integer")
    rng = random.Random(f"{name}:{seed}")
    for _ in range(_MAX_ATTEMPTS):
        instance = _sample(spec, rng, f"{name}-seed{seed}")
        if instance is not None:
            return instance
    raise DomainError("preset", f"no solvable '{name}' instance found for seed {seed}")  # not seen in practice


def _sample(spec: PresetSpec, rng: random.Random, name: str) -> Instance | None:
    cells = [(x, y) for y in range(spec.size) for x in range(spec.size)]
    obstacles = rng.sample(cells, spec.obstacles)
    free = [c for c in cells if c not in obstacles]
    grid = Grid.of_obstacles(spec.size, spec.size, sorted(obstacles))
    if not _connected(grid, free):
        return None
    chosen = rng.sample(free, 2 * spec.agents + spec.packages)
    starts, goals = chosen[: spec.agents], chosen[spec.agents : 2 * spec.agents]
    packages = chosen[2 * spec.agents :]
    agents = [
        {
            "id": f"r{i}",
            "start": list(starts[i]),
            "goal": list(goals[i]),
            "pickups": [list(p) for j, p in enumerate(packages) if j % spec.agents == i],
        }
        for i in range(spec.agents)
    ]
    instance = parse_instance(
        {
            "name": name,
            "grid": {"width": spec.size, "height": spec.size, "obstacles": [list(c) for c in grid.obstacles]},
            "horizon": spec.horizon,
            "agents": agents,
        }
    )
    index = grid_index(instance.grid)
    if all(shortest_length(index, Task.of(index, a)) <= spec.horizon for a in instance.agents):
        return instance
    return None


def _connected(grid: Grid, free: list[Cell]) -> bool:
    index = grid_index(grid)
    distances = index.distances(index.cell_id(free[0]))
    return all(distances[index.cell_id(c)] < UNREACHABLE for c in free)


# ---------------------------------------------------------------- MovingAI

MAX_IMPORT_PICKUPS = 32  # per agent, added at import
_PICKUP_DRAWS = 100  # draws of one agent's pickups before its task is refused as longer than any horizon
_BLOCKED = frozenset("@OTW")
BYTE_ORDER_MARK = "\ufeff"
_FREE = frozenset(".GS")
_TO_GRID_ROW = str.maketrans({**{c: FREE for c in _FREE}, **{c: BLOCKED for c in _BLOCKED}})


def load_movingai(
    map_path: str | Path,
    scen_path: str | Path,
    agents: int,
    horizon: int | None = None,
    *,
    pickups: int = 0,
    seed: int = 0,
    limits: Limits = DEFAULT_LIMITS,
) -> Instance:
    """The first ``agents`` rows of a MovingAI scenario on its map, read from files (see the module docstring)."""
    map_path, scen_path = Path(map_path), Path(scen_path)
    texts = []
    for field, path in (("map", map_path), ("scen", scen_path)):
        try:
            texts.append(path.read_text(encoding="utf-8", errors="replace"))
        except OSError as exc:
            raise DomainError(field, f"cannot read {path}: {exc.strerror or exc}") from exc
    name = movingai_name(scen_path.stem, agents, pickups, seed)
    return parse_movingai(texts[0], texts[1], agents, horizon, name=name, pickups=pickups, seed=seed, limits=limits)


def movingai_name(scen_stem: str, agents: int, pickups: int = 0, seed: int = 0) -> str:
    """``<scenario>-k<agents>``, with ``-p<pickups>s<seed>`` when pickups were added."""
    return f"{scen_stem}-k{agents}" + (f"-p{pickups}s{seed}" if pickups else "")


def load_shipped_movingai(map_name: str, agents: int, horizon: int | None = None) -> Instance:
    """A benchmark shipped in ``app/data/movingai`` (its ``random-1`` scenario), e.g. ``"random-32-32-20"``."""
    if map_name not in MOVINGAI_MAPS:
        raise DomainError("map", f"'{map_name}' is not a shipped MovingAI map (known: {', '.join(MOVINGAI_MAPS)})")
    return load_movingai(MOVINGAI_DIR / f"{map_name}.map", MOVINGAI_DIR / f"{map_name}-random-1.scen", agents, horizon)


def parse_movingai(
    map_text: str,
    scen_text: str,
    agents: int,
    horizon: int | None = None,
    *,
    name: str | None = None,
    pickups: int = 0,
    seed: int = 0,
    limits: Limits = DEFAULT_LIMITS,
) -> Instance:
    """An instance from the text of a ``.map`` and a ``.scen`` file: the scenario's first ``agents`` rows.

    The map name in the scenario is not checked against anything (copies are often renamed); the width and
    height of the rows taken must match the map (the rows after them are counted, not read), and their starts,
    like their goals, must be distinct (as in the benchmark's own scenarios), each error naming the lines. A
    UTF-8 byte order mark at the start of either text (files saved by some Windows editors) is ignored.
    """
    if isinstance(agents, bool) or not isinstance(agents, int) or not 1 <= agents <= limits.max_agents:
        raise DomainError("agents", f"{agents!r} is not a number of agents from 1 to the limit {limits.max_agents}")
    if isinstance(pickups, bool) or not isinstance(pickups, int) or not 0 <= pickups <= MAX_IMPORT_PICKUPS:
        raise DomainError("pickups", f"{pickups!r} is not a number of pickups per agent from 0 to {MAX_IMPORT_PICKUPS}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise DomainError("seed", f"{seed!r} is not a non-negative integer")
    width, height, map_rows = parse_movingai_map(map_text.removeprefix(BYTE_ORDER_MARK))
    if width * height > limits.max_grid_cells:
        raise DomainError(
            "map", f"{width}x{height} is {width * height} cells, above the limit of {limits.max_grid_cells} cells"
        )
    rows = _parse_scen(scen_text.removeprefix(BYTE_ORDER_MARK), width, height, agents)
    flip = lambda x, y: (x, height - 1 - y)  # noqa: E731
    chosen = []
    first_line: dict[tuple[str, int, int], int] = {}
    for line_no, (sx, sy, gx, gy) in rows[:agents]:
        for what, (x, y) in (("start", (sx, sy)), ("goal", (gx, gy))):
            if map_rows[y][x] == BLOCKED:
                raise DomainError("scen", f"line {line_no}: the {what} (column {x}, row {y}) is an obstacle on the map")
            # two agents without pickups cannot both end on one goal: refused here rather than solved in vain
            earlier = first_line.setdefault((what, x, y), line_no)
            if earlier != line_no:
                raise DomainError(
                    "scen", f"line {line_no}: the {what} (column {x}, row {y}) is also the {what} of line {earlier}"
                )
        chosen.append((flip(sx, sy), flip(gx, gy)))
    grid = Grid(width=width, height=height, rows=map_rows)
    line_numbers = [line_no for line_no, _ in rows[:agents]]
    index = grid_index(grid) if pickups else None
    longest = limits.max_horizon(agents)
    drawn: list[list[Cell]] = [[] for _ in chosen]
    if index is not None:
        drawn = _drawn_pickups(index, chosen, pickups, seed, line_numbers, longest)
    horizon_soft = horizon is None  # a derived horizon is an estimate: the plans may need more
    if horizon is None:
        horizon = _derived_horizon(grid, index, chosen, line_numbers, drawn, longest)
    data = {
        "name": name or movingai_name("movingai", agents, pickups, seed),
        "grid": {"width": width, "height": height, "rows": map_rows},
        "horizon": horizon,
        "horizon_soft": horizon_soft,
        "agents": [
            {"id": f"a{i}", "start": list(s), "pickups": [list(p) for p in ps], "goal": list(g)}
            for i, ((s, g), ps) in enumerate(zip(chosen, drawn))
        ],
    }
    return parse_instance(data, limits=limits)


def _drawn_pickups(
    index: GridIndex,
    chosen: list[tuple[Cell, Cell]],
    per_agent: int,
    seed: int,
    line_numbers: list[int],
    longest: int,
) -> list[list[Cell]]:
    """``per_agent`` pickups for each agent, from the free cells its start reaches, drawn again until its whole
    task alone fits the ``longest`` horizon allowed; the same for the same seed."""
    rng = random.Random(f"movingai-pickups:{seed}")
    _, labels = connected_components(index.graph, directed=False)
    reachable: dict[int, list[int]] = {}
    for c in range(index.ncells):
        if index.free[c]:
            reachable.setdefault(int(labels[c]), []).append(c)
    drawn = []
    for i, ((start, goal), line_no) in enumerate(zip(chosen, line_numbers)):
        component = int(labels[index.cell_id(start)])
        cells = reachable[component]
        for _ in range(_PICKUP_DRAWS):
            picks = [rng.choice(cells) for _ in range(per_agent)]
            if int(labels[index.cell_id(goal)]) != component:  # no task fits: said where the horizon is derived
                break
            if shortest_length(index, Task(index.cell_id(start), tuple(picks), index.cell_id(goal))) <= longest:
                break
        else:
            raise DomainError(
                "pickups",
                f"line {line_no}: agent a{i}: no {per_agent} pickups drawn in "
                f"{_PICKUP_DRAWS} tries let its task fit the longest horizon {longest}",
            )
        drawn.append([index.cell(c) for c in picks])
    return drawn


def parse_movingai_map(text: str) -> tuple[int, int, tuple[str, ...]]:
    """Width, height and the map's lines (row 0 on top) as :class:`~app.core.domain.Grid` rows: ``.`` free,
    ``@`` blocked."""
    lines = text.splitlines()
    header: dict[str, str] = {}
    i = 0
    while i < len(lines) and lines[i].strip().lower() != "map":
        parts = lines[i].split()
        if len(parts) == 2 and parts[0].lower() in ("type", "height", "width"):
            header[parts[0].lower()] = parts[1]
        elif parts:
            raise DomainError(
                "map",
                f"line {i + 1}: {lines[i].strip()[:40]!r} is not a header line "
                "(expected 'type octile', 'height H', 'width W' and 'map')",
            )
        i += 1
    if i == len(lines):
        raise DomainError("map", "no 'map' line: a MovingAI map starts with type, height, width and 'map'")
    if header.get("type", "").lower() != "octile":
        raise DomainError("map", f"type {header.get('type', '(missing)')!r} is not supported (expected 'type octile')")
    width = _header_int(header, "width")
    height = _header_int(header, "height")
    grid_lines = [line.rstrip("\r\n \t") for line in lines[i + 1 :]]
    while grid_lines and not grid_lines[-1]:
        grid_lines.pop()
    if len(grid_lines) != height:
        raise DomainError("map", f"the header says height {height} but {len(grid_lines)} map lines follow")
    rows = []
    for row, line in enumerate(grid_lines):
        if len(line) != width:
            raise DomainError("map", f"line {i + 2 + row}: {len(line)} characters, the header says width {width}")
        unknown = set(line) - _BLOCKED - _FREE
        if unknown:
            col = min(line.index(ch) for ch in unknown)
            raise DomainError(
                "map",
                f"line {i + 2 + row}, column {col}: unknown character {line[col]!r} (free: . G S; blocked: @ O T W)",
            )
        rows.append(line.translate(_TO_GRID_ROW))
    return width, height, tuple(rows)


def _header_int(header: dict[str, str], key: str) -> int:
    value = header.get(key)
    if value is None or not value.isdigit():
        raise DomainError(
            "map", f"header '{key}' is {'missing' if value is None else repr(value)}: expected a positive integer"
        )
    number = int(value)
    if number < 1:
        raise DomainError("map", f"header '{key}' is 0: expected a positive integer")
    return number


def _parse_scen(text: str, width: int, height: int, wanted: int) -> list[tuple[int, tuple[int, int, int, int]]]:
    """(line number, (start col, start row, goal col, goal row)) for the first ``wanted`` scenario rows."""
    lines = text.splitlines()
    if not lines or lines[0].split()[:1] != ["version"] or lines[0].split()[1:] not in (["1"], ["1.0"]):
        first = lines[0].strip()[:40] if lines else ""
        raise DomainError("scen", f"line 1: {first!r} is not 'version 1'")
    numbered = [(n, line) for n, line in enumerate(lines[1:], start=2) if line.strip()]
    if wanted > len(numbered):
        raise DomainError("agents", f"{wanted} agents asked but the scenario has only {len(numbered)} rows")
    rows = []
    for n, line in numbered[:wanted]:
        cols = line.rstrip("\r\n").split("\t")
        if len(cols) != 9:
            cols = line.split()
        if len(cols) != 9:
            raise DomainError(
                "scen",
                f"line {n}: {len(cols)} columns, expected 9 (bucket, map, width, height, "
                "start x, start y, goal x, goal y, optimal length)",
            )
        try:
            w, h, sx, sy, gx, gy = (int(v) for v in cols[2:8])
        except ValueError:
            raise DomainError("scen", f"line {n}: width, height and coordinates must be integers") from None
        if (w, h) != (width, height):
            raise DomainError("scen", f"line {n}: the scenario is for a {w}x{h} map, the map is {width}x{height}")
        for what, x, y in (("start", sx, sy), ("goal", gx, gy)):
            if not (0 <= x < width and 0 <= y < height):
                raise DomainError(
                    "scen", f"line {n}: the {what} (column {x}, row {y}) is outside the {width}x{height} map"
                )
        rows.append((n, (sx, sy, gx, gy)))
    return rows


def _derived_horizon(
    grid: Grid,
    index: GridIndex | None,
    chosen: list[tuple[Cell, Cell]],
    line_numbers: list[int],
    pickups: list[list[Cell]],
    longest_allowed: int,
) -> int:
    """``2 x`` the longest start-goal distance (whole task with pickups, on ``index``) ``+ 10``, at most
    ``longest_allowed``."""
    distances = start_goal_distances(grid, [start for start, _ in chosen], [goal for _, goal in chosen])
    longest = 0
    for i, ((start, goal), line_no, picks, d) in enumerate(zip(chosen, line_numbers, pickups, distances, strict=True)):
        if d < 0:
            raise DomainError(
                "scen",
                f"line {line_no}: agent a{i}: the goal {list(goal)} cannot be reached from the start {list(start)}",
            )
        if d > longest_allowed:  # no horizon allowed would let this agent finish: say so rather than import it
            raise DomainError(
                "scen",
                f"line {line_no}: agent a{i} needs {d} steps from its start to its goal, more "
                f"than the longest horizon {longest_allowed} for {len(chosen)} agents: take fewer agents, "
                "or give a horizon to import them anyway (that agent cannot finish)",
            )
        if picks and index is not None:  # the whole task: each pickup in order, a pick-up at each, then the goal
            d = shortest_length(
                index, Task(index.cell_id(start), tuple(index.cell_id(p) for p in picks), index.cell_id(goal))
            )
        longest = max(longest, int(d))
    return min(longest_allowed, 2 * longest + 10)


def start_goal_distances(grid: Grid, starts: list[Cell], goals: list[Cell]) -> np.ndarray:
    """The 4-connected distance from each start to its goal (-1 when cut off), by a breadth-first search from
    the start that stops at the goal: no distance map is kept, so a thousand agents on a million cells take
    memory for one map, not a thousand."""
    width = grid.width
    source = np.array([y * width + x for x, y in starts], dtype=np.int64)
    target = np.array([y * width + x for x, y in goals], dtype=np.int64)
    return _distances(grid.free_mask, width, grid.height, source, target)


@njit(cache=True)
def _distances(free, width, height, sources, targets):  # pragma: no cover - compiled
    ncells = width * height
    seen = np.zeros(ncells, dtype=np.int32)  # the search (1-based) that last reached each cell
    depth = np.zeros(ncells, dtype=np.int32)
    queue = np.empty(ncells, dtype=np.int32)
    out = np.full(sources.size, -1, dtype=np.int64)
    for k in range(sources.size):
        stamp = k + 1
        head, tail = 0, 1
        queue[0] = sources[k]
        seen[sources[k]] = stamp
        depth[sources[k]] = 0
        while head < tail:
            c = queue[head]
            head += 1
            if c == targets[k]:
                out[k] = depth[c]
                break
            x, y = c % width, c // width
            for n in (
                c + width if y + 1 < height else -1,
                c - width if y > 0 else -1,
                c + 1 if x + 1 < width else -1,
                c - 1 if x > 0 else -1,
            ):
                if n >= 0 and free[n] and seen[n] != stamp:
                    seen[n] = stamp
                    depth[n] = depth[c] + 1
                    queue[tail] = n
                    tail += 1
    return out


def maze_rows(rooms: int, corridor: int, seed: int) -> list[str]:
    """The lines of a MovingAI map (``@`` wall, ``.`` free, the first line on top) of a depth-first maze of
    ``rooms`` x ``rooms`` rooms, corridors ``corridor`` cells wide and walls one cell thick: a square of side
    ``rooms * (corridor + 1) + 1``, the same for the same seed. For trying mazes the repository does not ship."""
    rng = random.Random(seed)
    unit = corridor + 1
    grid = [["@"] * (rooms * unit + 1) for _ in range(rooms * unit + 1)]

    def carve(x0: int, y0: int, width: int, height: int) -> None:
        for y in range(y0, y0 + height):
            for x in range(x0, x0 + width):
                grid[y][x] = "."

    carve(1, 1, corridor, corridor)
    seen, stack = {(0, 0)}, [(0, 0)]
    while stack:
        cx, cy = stack[-1]
        options = [
            (cx + dx, cy + dy)
            for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1))
            if 0 <= cx + dx < rooms and 0 <= cy + dy < rooms and (cx + dx, cy + dy) not in seen
        ]
        if not options:
            stack.pop()
            continue
        nx, ny = rng.choice(options)
        carve(1 + nx * unit, 1 + ny * unit, corridor, corridor)
        if nx != cx:  # the wall between the two rooms
            carve(1 + max(cx, nx) * unit - 1, 1 + cy * unit, 1, corridor)
        else:
            carve(1 + cx * unit, 1 + max(cy, ny) * unit - 1, corridor, 1)
        seen.add((nx, ny))
        stack.append((nx, ny))
    return ["".join(row) for row in grid]
