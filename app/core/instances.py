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
``T = min(MAX_HORIZON, 2 * (longest 4-connected start-goal distance of the chosen agents) + 10)``, and a
chosen agent whose distance alone is above ``MAX_HORIZON`` (long mazes) is refused, naming its line.
Scenarios have no pickups; ``pickups=K`` adds K per agent, drawn at random (seeded by ``seed``) from the free
cells its start can reach, again until its whole task alone fits ``MAX_HORIZON``; the derived horizon then
counts the whole task (moves, pick-ups and the put-down) instead of the start-goal distance.
"""

from __future__ import annotations

import random
from dataclasses import dataclass
from pathlib import Path

from scipy.sparse.csgraph import connected_components

from app.core.domain import MAX_AGENTS, MAX_GRID_SIDE, MAX_HORIZON, Cell, DomainError, Grid, Instance, parse_instance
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
    grid = Grid(width=spec.size, height=spec.size, obstacles=tuple(sorted(obstacles)))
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


def load_movingai(
    map_path: str | Path,
    scen_path: str | Path,
    agents: int,
    horizon: int | None = None,
    *,
    pickups: int = 0,
    seed: int = 0,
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
    return parse_movingai(texts[0], texts[1], agents, horizon, name=name, pickups=pickups, seed=seed)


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
) -> Instance:
    """An instance from the text of a ``.map`` and a ``.scen`` file: the scenario's first ``agents`` rows.

    The map name in the scenario is not checked against anything (copies are often renamed); the width and
    height of the rows taken must match the map (the rows after them are counted, not read), and their starts,
    like their goals, must be distinct (as in the benchmark's own scenarios), each error naming the lines. A
    UTF-8 byte order mark at the start of either text (files saved by some Windows editors) is ignored.
    """
    if isinstance(agents, bool) or not isinstance(agents, int) or not 1 <= agents <= MAX_AGENTS:
        raise DomainError("agents", f"{agents!r} is not a number of agents from 1 to {MAX_AGENTS}")
    if isinstance(pickups, bool) or not isinstance(pickups, int) or not 0 <= pickups <= MAX_IMPORT_PICKUPS:
        raise DomainError("pickups", f"{pickups!r} is not a number of pickups per agent from 0 to {MAX_IMPORT_PICKUPS}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise DomainError("seed", f"{seed!r} is not a non-negative integer")
    width, height, blocked = parse_movingai_map(map_text.removeprefix(BYTE_ORDER_MARK))
    rows = _parse_scen(scen_text.removeprefix(BYTE_ORDER_MARK), width, height, agents)
    flip = lambda x, y: (x, height - 1 - y)  # noqa: E731
    chosen = []
    first_line: dict[tuple[str, int, int], int] = {}
    for line_no, (sx, sy, gx, gy) in rows[:agents]:
        for what, (x, y) in (("start", (sx, sy)), ("goal", (gx, gy))):
            if (x, y) in blocked:
                raise DomainError("scen", f"line {line_no}: the {what} (column {x}, row {y}) is an obstacle on the map")
            # two agents without pickups cannot both end on one goal: refused here rather than solved in vain
            earlier = first_line.setdefault((what, x, y), line_no)
            if earlier != line_no:
                raise DomainError(
                    "scen", f"line {line_no}: the {what} (column {x}, row {y}) is also the {what} of line {earlier}"
                )
        chosen.append((flip(sx, sy), flip(gx, gy)))
    obstacles = sorted(flip(x, y) for x, y in blocked)
    grid = Grid(width=width, height=height, obstacles=tuple(obstacles))
    line_numbers = [line_no for line_no, _ in rows[:agents]]
    index = grid_index(grid) if pickups or horizon is None else None  # only when needed: it takes a while
    drawn: list[list[Cell]] = [[] for _ in chosen]
    if pickups and index is not None:
        drawn = _drawn_pickups(index, chosen, pickups, seed, line_numbers)
    if horizon is None and index is not None:
        horizon = _derived_horizon(index, chosen, line_numbers, drawn)
    data = {
        "name": name or movingai_name("movingai", agents, pickups, seed),
        "grid": {"width": width, "height": height, "obstacles": [list(c) for c in obstacles]},
        "horizon": horizon,
        "agents": [
            {"id": f"a{i}", "start": list(s), "pickups": [list(p) for p in ps], "goal": list(g)}
            for i, ((s, g), ps) in enumerate(zip(chosen, drawn))
        ],
    }
    return parse_instance(data)


def _drawn_pickups(
    index: GridIndex, chosen: list[tuple[Cell, Cell]], per_agent: int, seed: int, line_numbers: list[int]
) -> list[list[Cell]]:
    """``per_agent`` pickups for each agent, from the free cells its start reaches, drawn again until its whole
    task alone fits ``MAX_HORIZON``; the same for the same seed."""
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
            if shortest_length(index, Task(index.cell_id(start), tuple(picks), index.cell_id(goal))) <= MAX_HORIZON:
                break
        else:
            raise DomainError(
                "pickups",
                f"line {line_no}: agent a{i}: no {per_agent} pickups drawn in "
                f"{_PICKUP_DRAWS} tries let its task fit the longest horizon {MAX_HORIZON}",
            )
        drawn.append([index.cell(c) for c in picks])
    return drawn


def parse_movingai_map(text: str) -> tuple[int, int, set[tuple[int, int]]]:
    """Width, height and the blocked cells as (column, row) in the file's own coordinates (row 0 on top)."""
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
    blocked = set()
    for row, line in enumerate(grid_lines):
        if len(line) != width:
            raise DomainError("map", f"line {i + 2 + row}: {len(line)} characters, the header says width {width}")
        for col, ch in enumerate(line):
            if ch in _BLOCKED:
                blocked.add((col, row))
            elif ch not in _FREE:
                raise DomainError(
                    "map", f"line {i + 2 + row}, column {col}: unknown character {ch!r} (free: . G S; blocked: @ O T W)"
                )
    return width, height, blocked


def _header_int(header: dict[str, str], key: str) -> int:
    value = header.get(key)
    if value is None or not value.isdigit():
        raise DomainError(
            "map", f"header '{key}' is {'missing' if value is None else repr(value)}: expected a positive integer"
        )
    number = int(value)
    if not 1 <= number <= MAX_GRID_SIDE:
        raise DomainError("map", f"{key} {number} is outside 1..{MAX_GRID_SIDE}")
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
    index: GridIndex, chosen: list[tuple[Cell, Cell]], line_numbers: list[int], pickups: list[list[Cell]]
) -> int:
    longest = 0
    for i, ((start, goal), line_no, picks) in enumerate(zip(chosen, line_numbers, pickups)):
        d = index.distances(index.cell_id(goal))[index.cell_id(start)]
        if d >= UNREACHABLE:
            raise DomainError(
                "scen",
                f"line {line_no}: agent a{i}: the goal {list(goal)} cannot be reached from the start {list(start)}",
            )
        if d > MAX_HORIZON:  # no horizon allowed would let this agent finish: say so rather than import it
            raise DomainError(
                "scen",
                f"line {line_no}: agent a{i} needs {d} steps from its start to its goal, more "
                f"than the longest horizon {MAX_HORIZON}: take fewer agents, or give a horizon "
                "to import them anyway (that agent cannot finish)",
            )
        if picks:  # the whole task: to each pickup in order, a pick-up at each, then the goal and the put-down
            d = shortest_length(
                index, Task(index.cell_id(start), tuple(index.cell_id(p) for p in picks), index.cell_id(goal))
            )
        longest = max(longest, d)
    return min(MAX_HORIZON, 2 * longest + 10)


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
