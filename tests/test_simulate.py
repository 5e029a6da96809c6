"""The exact simulator against a plain, independent reading of docs/domain.md."""

from hypothesis import given, settings
from hypothesis import strategies as st

from app.core.domain import ACTIONS, parse_instance
from app.core.simulate import simulate

MOVES = {"move-N": (0, 1), "move-S": (0, -1), "move-E": (1, 0), "move-W": (-1, 0)}


def reference_run(instance, plans):
    """Positions, invalid steps and delivered counts, one agent and one step at a time."""
    grid = instance.grid
    blocked = set(grid.obstacles)
    out = []
    for agent, plan in zip(instance.agents, plans):
        pos, nxt, carrying, delivered = agent.start, 0, 0, 0
        path, bad = [pos], []
        for t, a in enumerate(plan):
            if a in MOVES:
                dx, dy = MOVES[a]
                cand = (pos[0] + dx, pos[1] + dy)
                if 0 <= cand[0] < grid.width and 0 <= cand[1] < grid.height and cand not in blocked:
                    pos = cand
                else:
                    bad.append(t)
            elif a == "pick-up":
                if nxt < len(agent.pickups) and pos == agent.pickups[nxt]:
                    nxt += 1
                    carrying += 1
                else:
                    bad.append(t)
            elif a == "put-down":
                if pos == agent.goal and carrying > 0:
                    delivered += carrying
                    carrying = 0
                else:
                    bad.append(t)
            path.append(pos)
        out.append((path, bad, delivered))
    return out


def reference_conflicts(instance, paths):
    ids = instance.agent_ids
    found = set()
    horizon = len(paths[0]) - 1
    for i in range(len(paths)):
        for j in range(i + 1, len(paths)):
            for t in range(horizon + 1):
                if paths[i][t] == paths[j][t]:
                    found.add(("vertex", ids[i], ids[j], t, paths[i][t]))
                if (
                    t < horizon
                    and paths[i][t] != paths[j][t]
                    and paths[i][t] == paths[j][t + 1]
                    and paths[j][t] == paths[i][t + 1]
                ):
                    found.add(("swap", ids[i], ids[j], t, paths[i][t]))
    return found


@st.composite
def instances_and_plans(draw):
    width = draw(st.integers(1, 5))
    height = draw(st.integers(1, 5))
    cells = [(x, y) for x in range(width) for y in range(height)]
    n = draw(st.integers(1, min(5, len(cells))))
    chosen = draw(st.permutations(cells))
    starts = chosen[:n]
    rest = [c for c in cells if c not in starts]
    obstacles = draw(st.lists(st.sampled_from(rest), max_size=3, unique=True)) if rest else []
    free = [c for c in cells if c not in obstacles]
    horizon = draw(st.integers(1, 10))
    agents = []
    for i, s in enumerate(starts):
        pickups = draw(st.lists(st.sampled_from(free), max_size=2))
        agents.append(
            {
                "id": f"r{i}",
                "start": list(s),
                "pickups": [list(p) for p in pickups],
                "goal": list(draw(st.sampled_from(free))),
            }
        )
    inst = parse_instance(
        {
            "grid": {"width": width, "height": height, "obstacles": [list(o) for o in obstacles]},
            "horizon": horizon,
            "agents": agents,
        }
    )
    plans = [draw(st.lists(st.sampled_from(ACTIONS), min_size=horizon, max_size=horizon)) for _ in range(n)]
    return inst, plans


@settings(max_examples=300, deadline=None)
@given(instances_and_plans())
def test_simulator_matches_reference(case):
    inst, plans = case
    result = simulate(inst, plans)
    ref = reference_run(inst, plans)
    assert result.positions.tolist() == [[list(p) for p in path] for path, _, _ in ref]
    assert [(e.agent, e.t) for e in sorted(result.invalid_actions, key=lambda e: (e.agent, e.t))] == sorted(
        (a.id, t) for a, (_, bad, _) in zip(inst.agents, ref) for t in bad
    )
    found = {(c.kind, *c.agents, c.t, c.cell) for c in result.conflicts}
    assert found == reference_conflicts(inst, [path for path, _, _ in ref])
    assert len(found) == len(result.conflicts)
    assert result.vertex_conflicts == sum(1 for c in found if c[0] == "vertex")
    assert result.total_conflicts == len(found)
    index = {aid: i for i, aid in enumerate(inst.agent_ids)}
    assert result.agents_in_conflict.tolist() == sorted({index[a] for c in found for a in c[1:3]})
    for agent, (path, _, delivered) in zip(inst.agents, ref):
        expected = delivered == len(agent.pickups) if agent.pickups else path[-1] == agent.goal
        assert result.agent_success[agent.id] == expected
    assert result.success == (not found and all(result.agent_success.values()))


def two_agents(horizon=4, **extra):
    return parse_instance(
        {
            "grid": {"width": 4, "height": 1},
            "horizon": horizon,
            "agents": [
                {"id": "a", "start": [0, 0], "goal": [3, 0], **extra},
                {"id": "b", "start": [1, 0], "goal": [0, 0]},
            ],
        }
    )


def test_swap_is_a_conflict_at_the_step_from_t():
    result = simulate(two_agents(), {"a": ["move-E"], "b": ["move-W"]})
    assert [c.model_dump(mode="json") for c in result.conflicts] == [
        {"kind": "swap", "agents": ["a", "b"], "t": 0, "cell": [0, 0]}
    ]
    assert result.vertex_conflicts == 0 and result.swap_conflicts == 1


def test_following_into_a_vacated_cell_is_allowed():
    result = simulate(two_agents(), {"a": ["move-E", "move-E"], "b": ["move-E", "move-E"]})
    assert result.conflicts == ()


def test_invalid_action_keeps_the_agent_in_place_with_a_reason():
    result = simulate(two_agents(), {"a": ["move-W", "pick-up", "put-down"], "b": ["move-N"]})
    reasons = {(e.agent, e.t): e.reason for e in result.invalid_actions}
    assert reasons == {
        ("a", 0): "move-W from [0, 0] leaves the 4x1 grid",
        ("a", 1): "pick-up at [0, 0] but no pickup is pending",
        ("a", 2): "put-down at [0, 0] is not at the goal [3, 0]",
        ("b", 0): "move-N from [1, 0] leaves the 4x1 grid",
    }
    assert result.positions[0].tolist() == [[0, 0]] * 5


def test_pickup_delivery_and_success():
    inst = parse_instance(
        {
            "grid": {"width": 3, "height": 1},
            "horizon": 6,
            "agents": [{"id": "a", "start": [0, 0], "pickups": [[1, 0]], "goal": [2, 0]}],
        }
    )
    done = simulate(inst, {"a": ["move-E", "pick-up", "move-E", "put-down"]})
    assert done.agent_success == {"a": True} and done.delivered == {"a": 1} and done.success
    not_delivered = simulate(inst, {"a": ["move-E", "pick-up", "move-E"]})
    assert not_delivered.agent_success == {"a": False}
    wrong_order = simulate(inst, {"a": ["move-E", "move-E", "put-down"]})
    assert wrong_order.agent_success == {"a": False}
    assert [e.reason for e in wrong_order.invalid_actions] == ["put-down at the goal [2, 0] while carrying nothing"]


def test_wait_only_plan_is_conflict_free_and_fails():
    result = simulate(two_agents(), {"a": [], "b": []})
    assert result.conflict_free and not result.success
    assert result.agent_success == {"a": False, "b": False}


def test_costs_count_the_last_arrival_and_waiting_after_is_free():
    result = simulate(two_agents(horizon=6), {"a": ["wait", "move-E", "move-E", "move-E"], "b": ["move-W"]})
    # b starts moving at 0 into (0,0), a waits one step then follows
    assert result.costs == {"a": 4, "b": 1}
    assert result.sum_of_costs == 5 and result.makespan == 4
    back_and_forth = simulate(two_agents(horizon=6), {"a": ["move-E", "move-W"], "b": ["wait"]})
    assert back_and_forth.costs["a"] == 2 and back_and_forth.costs["b"] == 0
