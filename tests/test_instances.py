"""Presets (the paper's configurations, seeded) and the MovingAI import on the shipped benchmark files."""

from collections import deque

import pytest

from app.core.domain import DEFAULT_LIMITS, MAX_AGENTS, DomainError, Limits
from app.core.instances import (
    MOVINGAI_DIR,
    MOVINGAI_MAPS,
    PRESET_SPECS,
    PRESETS,
    load_movingai,
    load_shipped_movingai,
    parse_movingai,
    preset,
)

PAPER = {  # name: (agents, grid side, packages, T)
    "easy": (2, 5, 2, 10),
    "medium": (3, 5, 3, 15),
    "hard": (4, 5, 4, 20),
    "very-hard": (5, 6, 5, 30),
    "complex": (3, 6, 6, 35),
}


def bfs(instance, source):
    """4-connected distances from ``source`` on the instance's grid."""
    grid = instance.grid
    blocked = set(grid.obstacles)
    dist = {source: 0}
    queue = deque([source])
    while queue:
        x, y = queue.popleft()
        for nxt in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
            if 0 <= nxt[0] < grid.width and 0 <= nxt[1] < grid.height and nxt not in blocked and nxt not in dist:
                dist[nxt] = dist[(x, y)] + 1
                queue.append(nxt)
    return dist


def steps_alone(instance, agent):
    """Moves through the pickups in order to the goal, plus one pick-up each and the put-down."""
    stops = [agent.start, *agent.pickups, agent.goal]
    total = 0
    for a, b in zip(stops, stops[1:]):
        total += bfs(instance, a)[b]
    return total + len(agent.pickups) + (1 if agent.pickups else 0)


# ---------------------------------------------------------------- presets


def test_presets_are_the_papers_configurations():
    assert set(PRESETS) == set(PAPER)
    for name, (agents, side, packages, horizon) in PAPER.items():
        spec = PRESET_SPECS[name]
        assert (spec.agents, spec.size, spec.packages, spec.horizon) == (agents, side, packages, horizon)
        assert f"{agents} agents" in PRESETS[name] and f"T={horizon}" in PRESETS[name]


@pytest.mark.parametrize("name", list(PAPER))
@pytest.mark.parametrize("seed", range(10))
def test_every_preset_is_solvable_by_each_agent_alone(name, seed):
    agents, side, packages, horizon = PAPER[name]
    instance = preset(name, seed)
    assert instance.name == f"{name}-seed{seed}"
    assert (instance.grid.width, instance.grid.height, instance.horizon) == (side, side, horizon)
    assert len(instance.agents) == agents
    assert 1 <= len(instance.grid.obstacles) <= 3
    assert sum(len(a.pickups) for a in instance.agents) == packages
    counts = sorted(len(a.pickups) for a in instance.agents)
    assert counts[-1] - counts[0] <= 1  # dealt round-robin
    cells = [a.start for a in instance.agents] + [a.goal for a in instance.agents]
    cells += [p for a in instance.agents for p in a.pickups]
    assert len(set(cells)) == len(cells)
    for agent in instance.agents:
        assert steps_alone(instance, agent) <= horizon
    free = [(x, y) for x in range(side) for y in range(side) if (x, y) not in set(instance.grid.obstacles)]
    assert len(bfs(instance, free[0])) == len(free)  # free cells connected


def test_presets_are_deterministic_for_a_seed():
    assert preset("hard", 3) == preset("hard", 3)
    assert preset("hard", 3) != preset("hard", 4)
    assert preset("easy", 0).to_json() == EASY_SEED0  # pinned: the same on every run and platform


EASY_SEED0 = {
    "name": "easy-seed0",
    "grid": {"width": 5, "height": 5, "obstacles": [[3, 0]]},
    "horizon": 10,
    "agents": [
        {"id": "r0", "start": [0, 4], "pickups": [[1, 0]], "goal": [1, 3]},
        {"id": "r1", "start": [1, 2], "pickups": [[4, 1]], "goal": [3, 1]},
    ],
}


def test_unknown_preset_names_the_name_and_the_known_ones():
    with pytest.raises(DomainError) as err:
        preset("impossible")
    message = str(err.value)
    assert "'impossible'" in message
    for name in PAPER:
        assert name in message


def test_negative_seed_is_refused():
    with pytest.raises(DomainError, match="seed"):
        preset("easy", -1)


# ---------------------------------------------------------------- MovingAI

EXPECTED = {  # map: (width, height, obstacles, scenario rows)
    "empty-8-8": (8, 8, 0, 32),
    "random-32-32-20": (32, 32, 205, 409),
    "room-32-32-4": (32, 32, None, 341),
    "maze-32-32-2": (32, 32, None, 333),
    "warehouse-10-20-10-2-1": (161, 63, None, 1000),
}


def scen_rows(map_name):
    lines = (MOVINGAI_DIR / f"{map_name}-random-1.scen").read_text().splitlines()[1:]
    return [line.split("\t") for line in lines if line.strip()]


def map_lines(map_name):
    return (MOVINGAI_DIR / f"{map_name}.map").read_text().splitlines()[4:]


def test_the_benchmark_files_are_shipped_with_their_source():
    names = {p.name for p in MOVINGAI_DIR.iterdir()}
    assert "SOURCE.md" in names
    for m in MOVINGAI_MAPS:
        assert f"{m}.map" in names and f"{m}-random-1.scen" in names
    assert "Stern" in (MOVINGAI_DIR / "SOURCE.md").read_text()


@pytest.mark.parametrize("map_name", MOVINGAI_MAPS)
def test_shipped_maps_import_with_the_right_counts(map_name):
    width, height, obstacles, rows = EXPECTED[map_name]
    assert len(scen_rows(map_name)) == rows
    instance = load_shipped_movingai(map_name, 10)
    assert (instance.grid.width, instance.grid.height) == (width, height)
    blocked_in_file = sum(ch in "@OTW" for line in map_lines(map_name) for ch in line)
    assert len(instance.grid.obstacles) == blocked_in_file
    if obstacles is not None:
        assert blocked_in_file == obstacles
    assert len(instance.agents) == 10
    assert instance.agent_ids == [f"a{i}" for i in range(10)]
    too_many = rows + 1
    with pytest.raises(DomainError, match=f"only {rows} rows" if too_many <= MAX_AGENTS else "from 1 to"):
        load_shipped_movingai(map_name, too_many)


@pytest.mark.parametrize("map_name", ["empty-8-8", "random-32-32-20", "warehouse-10-20-10-2-1"])
def test_y_is_flipped_so_the_top_line_of_the_map_is_the_top_row(map_name):
    instance = load_shipped_movingai(map_name, 20)
    height = instance.grid.height
    lines = map_lines(map_name)
    blocked = set(instance.grid.obstacles)
    for row, line in enumerate(lines):
        for col, ch in enumerate(line):
            assert ((col, height - 1 - row) in blocked) == (ch in "@OTW")
    for agent, cols in zip(instance.agents, scen_rows(map_name)):
        sx, sy, gx, gy = (int(v) for v in cols[4:8])
        assert agent.start == (sx, height - 1 - sy)
        assert agent.goal == (gx, height - 1 - gy)


def test_horizon_is_derived_from_4_connected_distances():
    instance = load_shipped_movingai("random-32-32-20", 12)
    longest = max(bfs(instance, a.start)[a.goal] for a in instance.agents)
    assert instance.horizon == 2 * longest + 10
    # the scenario's last column is octile, not the 4-connected distance
    first = scen_rows("random-32-32-20")[0]
    a0 = instance.agents[0]
    assert bfs(instance, a0.start)[a0.goal] != round(float(first[8]))
    empty = load_shipped_movingai("empty-8-8", 1)
    a0 = empty.agents[0]
    assert bfs(empty, a0.start)[a0.goal] == abs(a0.start[0] - a0.goal[0]) + abs(a0.start[1] - a0.goal[1])
    assert load_shipped_movingai("empty-8-8", 3, horizon=40).horizon == 40
    assert load_shipped_movingai("warehouse-10-20-10-2-1", 50).horizon <= DEFAULT_LIMITS.max_horizon(50)


def test_text_and_file_import_agree(tmp_path):
    map_text = (MOVINGAI_DIR / "maze-32-32-2.map").read_text()
    scen_text = (MOVINGAI_DIR / "maze-32-32-2-random-1.scen").read_text()
    from_text = parse_movingai(map_text, scen_text, 7)
    from_files = load_movingai(MOVINGAI_DIR / "maze-32-32-2.map", MOVINGAI_DIR / "maze-32-32-2-random-1.scen", 7)
    assert from_text.model_copy(update={"name": from_files.name}) == from_files
    assert from_files.name == "maze-32-32-2-random-1-k7"


SMALL_MAP = "type octile\nheight 3\nwidth 4\nmap\n@...\n.T..\n....\n"
SMALL_SCEN = "version 1\n0\tother-name.map\t4\t3\t1\t0\t3\t2\t3.4\n0\tother-name.map\t4\t3\t0\t2\t2\t0\t2.8\n"


def test_small_map_coordinates():
    instance = parse_movingai(SMALL_MAP, SMALL_SCEN, 2)  # the scen's map name differs: tolerated
    assert set(instance.grid.obstacles) == {(0, 2), (1, 1)}
    assert instance.agents[0].start == (1, 2) and instance.agents[0].goal == (3, 0)
    assert instance.agents[1].start == (0, 0) and instance.agents[1].goal == (2, 2)
    assert instance.horizon == 2 * 4 + 10


def test_a_byte_order_mark_and_crlf_line_ends_import_as_plain_text():
    """Files saved by Windows editors: a UTF-8 byte order mark before 'type octile' and 'version 1', CRLF line ends
    (was "'\\ufefftype octile' is not a header line")."""
    bom = "\ufeff"
    crlf = lambda text: text.replace("\n", "\r\n")  # noqa: E731
    plain = parse_movingai(SMALL_MAP, SMALL_SCEN, 2)
    assert parse_movingai(bom + crlf(SMALL_MAP), bom + crlf(SMALL_SCEN), 2) == plain


def test_only_the_scenario_rows_taken_are_checked_against_the_map():
    """A row for another map size after the first k rows does not refuse the first k; among them it does."""
    other_size = "0\tother.map\t5\t3\t1\t0\t3\t2\t3.4\n"
    scen = SMALL_SCEN + other_size
    assert parse_movingai(SMALL_MAP, scen, 2) == parse_movingai(SMALL_MAP, SMALL_SCEN, 2)
    with pytest.raises(DomainError, match="line 4: the scenario is for a 5x3 map, the map is 4x3"):
        parse_movingai(SMALL_MAP, scen, 3)
    with pytest.raises(DomainError, match="4 agents asked but the scenario has only 3 rows"):
        parse_movingai(SMALL_MAP, scen, 4)


@pytest.mark.parametrize(
    "map_text, scen_text, agents, message",
    [
        ("type octile\nheight 3\nwidth 4\n@...\n", SMALL_SCEN, 1, "not a header line"),
        ("type octile\nheight 3\nwidth 4\n", SMALL_SCEN, 1, "no 'map' line"),
        ("type hex\nheight 3\nwidth 4\nmap\n@...\n.T..\n....\n", SMALL_SCEN, 1, "type 'hex'"),
        ("type octile\nheight x\nwidth 4\nmap\n@...\n.T..\n....\n", SMALL_SCEN, 1, "height"),
        ("type octile\nheight 3\nwidth 4\nmap\n@...\n.T..\n", SMALL_SCEN, 1, "height 3 but 2"),
        ("type octile\nheight 3\nwidth 4\nmap\n@...\n.T.\n....\n", SMALL_SCEN, 1, "width 4"),
        ("type octile\nheight 3\nwidth 4\nmap\n@...\n.X..\n....\n", SMALL_SCEN, 1, "unknown character 'X'"),
        ("type octile\nheight 300\nwidth 4\nmap\n", SMALL_SCEN, 1, "height 300"),
        (SMALL_MAP, "version 2\n", 1, "version 1"),
        (SMALL_MAP, SMALL_SCEN, 3, "only 2 rows"),
        (SMALL_MAP, SMALL_SCEN, 0, "agents"),
        (SMALL_MAP, "version 1\n0\tm.map\t4\t3\t0\t0\t3\t2\n", 1, "8 columns"),
        (SMALL_MAP, "version 1\n0\tm.map\t4\t3\t0\t0\t3\t2\t3.4\n", 1, "start (column 0, row 0) is an obstacle"),
        (SMALL_MAP, "version 1\n0\tm.map\t4\t3\t3\t0\t1\t1\t3.4\n", 1, "goal (column 1, row 1) is an obstacle"),
        (SMALL_MAP, "version 1\n0\tm.map\t5\t3\t1\t0\t3\t2\t3.4\n", 1, "5x3 map"),
        (SMALL_MAP, "version 1\n0\tm.map\t4\t3\t1\t0\t9\t2\t3.4\n", 1, "outside"),
        (SMALL_MAP, "version 1\n0\tm.map\t4\t3\t1\tx\t3\t2\t3.4\n", 1, "integers"),
    ],
)
def test_bad_movingai_input_is_a_clear_domain_error(map_text, scen_text, agents, message):
    with pytest.raises(DomainError) as err:
        parse_movingai(map_text, scen_text, agents)
    assert message in str(err.value)


def test_a_start_or_goal_taken_twice_names_both_scenario_lines():
    """Was refused as 'agents[1].start: [1, 2] is also the start of agents[0]' (the instance's field, flipped
    coordinates: nothing a user finds in the .scen file), and a shared goal was imported, then solved in vain."""
    two_starts = "version 1\n0\tm.map\t4\t3\t1\t0\t3\t2\t3.4\n0\tm.map\t4\t3\t1\t0\t2\t2\t3.4\n"
    with pytest.raises(DomainError, match=r"line 3: the start \(column 1, row 0\) is also the start of line 2") as err:
        parse_movingai(SMALL_MAP, two_starts, 2)
    assert err.value.field == "scen"
    two_goals = "version 1\n0\tm.map\t4\t3\t1\t0\t3\t2\t3.4\n0\tm.map\t4\t3\t2\t0\t3\t2\t3.4\n"
    with pytest.raises(DomainError, match=r"line 3: the goal \(column 3, row 2\) is also the goal of line 2"):
        parse_movingai(SMALL_MAP, two_goals, 2)
    assert len(parse_movingai(SMALL_MAP, two_goals, 1).agents) == 1  # rows not taken are not compared
    one_agent_start_is_another_goal = "version 1\n0\tm.map\t4\t3\t1\t0\t3\t2\t3.4\n0\tm.map\t4\t3\t3\t2\t1\t0\t3.4\n"
    assert len(parse_movingai(SMALL_MAP, one_agent_start_is_another_goal, 2).agents) == 2


def test_pickups_added_at_import_are_seeded_reachable_and_counted_by_the_derived_horizon():
    """A 400-agent import with one pickup added by hand kept the horizon of the start-goal distances (264 on
    den312d): the repair's plan needed 388 steps and 98 agents could not finish."""
    from app.core.grid import Task, grid_index
    from app.core.mapf.astar import shortest_length

    walled = "type octile\nheight 3\nwidth 5\nmap\n..@..\n..@..\n..@..\n"  # two halves, not connected
    scen = "version 1\n0\tm\t5\t3\t0\t0\t1\t2\t2\n0\tm\t5\t3\t4\t0\t3\t2\t2\n"
    plain = parse_movingai(walled, scen, 2)
    assert all(a.pickups == () for a in plain.agents) and plain.horizon == 2 * 3 + 10
    first = parse_movingai(walled, scen, 2, pickups=3, seed=5)
    assert first == parse_movingai(walled, scen, 2, pickups=3, seed=5)
    assert first != parse_movingai(walled, scen, 2, pickups=3, seed=6)
    left, right = first.agents
    assert len(left.pickups) == len(right.pickups) == 3
    assert all(x < 2 for x, _ in left.pickups) and all(x > 2 for x, _ in right.pickups)  # the start's side
    index = grid_index(first.grid)
    longest = max(shortest_length(index, Task.of(index, a)) for a in first.agents)
    assert first.horizon == 2 * longest + 10 > plain.horizon
    assert parse_movingai(walled, scen, 2, horizon=7, pickups=1).horizon == 7
    for pickups, seed, field in ((-1, 0, "pickups"), (33, 0, "pickups"), (True, 0, "pickups"), (1, -2, "seed")):
        with pytest.raises(DomainError) as err:
            parse_movingai(walled, scen, 2, pickups=pickups, seed=seed)
        assert err.value.field == field


def test_pickups_that_no_horizon_fits_are_refused_naming_the_line():
    """Along a 256-wide serpentine of 1026 steps, twelve pickups visited in the order drawn need far more than
    the 1024 steps the limits allow (each leg is a third of the corridor on average): no draw fits, and the
    agent's line is named."""
    text = serpentine_map(256, 4)
    scen = "version 1\n0\ts.map\t256\t7\t0\t6\t1\t6\t1\n"
    with pytest.raises(DomainError, match=r"line 2: agent a0: no 12 pickups drawn in 100 tries") as err:
        parse_movingai(text, scen, 1, pickups=12, seed=1, limits=Limits(max_agent_steps=1024))
    assert err.value.field == "pickups"


def test_unreachable_goal_is_a_domain_error_when_the_horizon_is_derived():
    walled = "type octile\nheight 3\nwidth 3\nmap\n.@.\n.@.\n.@.\n"
    scen = "version 1\n0\tm.map\t3\t3\t0\t0\t2\t0\t2\n"
    with pytest.raises(DomainError, match="cannot be reached"):
        parse_movingai(walled, scen, 1)
    assert parse_movingai(walled, scen, 1, horizon=5).horizon == 5


def serpentine_map(width: int, free_rows: int) -> str:
    """One corridor winding over ``free_rows`` full rows joined by gaps at alternate ends: from the top-left
    cell, the far end of the last row is ``free_rows * (width - 1) + 2 * (free_rows - 1)`` steps away."""
    rows = []
    for r in range(free_rows):
        rows.append("." * width)
        if r < free_rows - 1:
            rows.append("@" * (width - 1) + "." if r % 2 == 0 else "." + "@" * (width - 1))
    return f"type octile\nheight {len(rows)}\nwidth {width}\nmap\n" + "\n".join(rows) + "\n"


def test_an_agent_farther_than_any_horizon_is_refused_when_the_horizon_is_derived():
    """A 256-wide serpentine of 4 rows: 4 x 255 + 6 = 1026 steps from the start (column 0, row 0) to the
    goal (column 0, row 6), more than the longest horizon 1024 that 2048 agent-steps allow two agents (was
    imported with T = 1024, so that the agent could never finish)."""
    text = serpentine_map(256, 4)
    scen = "version 1\n0\ts.map\t256\t7\t10\t0\t12\t0\t2\n0\ts.map\t256\t7\t0\t0\t0\t6\t1026\n"
    limits = Limits(max_agent_steps=2048)
    assert parse_movingai(text, scen, 1, limits=limits).horizon == 2 * 2 + 10
    with pytest.raises(DomainError, match=r"line 3: agent a1 needs 1026 steps .* more than the longest horizon 1024"):
        parse_movingai(text, scen, 2, limits=limits)
    assert parse_movingai(text, scen, 2, horizon=1024, limits=limits).horizon == 1024
    assert parse_movingai(text, scen, 2).horizon == 2 * 1026 + 10  # the default limits let it finish


def test_missing_file_is_a_domain_error(tmp_path):
    with pytest.raises(DomainError, match="cannot read"):
        load_movingai(tmp_path / "nope.map", MOVINGAI_DIR / "empty-8-8-random-1.scen", 1)
    with pytest.raises(DomainError, match="not a shipped"):
        load_shipped_movingai("den520d", 1)
