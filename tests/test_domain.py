"""Every rule of docs/domain.md for instances and joint plans, and every validation message."""

import pytest

from app.core.domain import (
    ACTIONS,
    MAX_AGENT_STEPS,
    MAX_AGENTS,
    MAX_GRID_CELLS,
    DomainError,
    Grid,
    Limits,
    parse_instance,
    parse_joint_plan,
    parse_joint_plan_document,
)
from app.core.simulate import action_indices


def instance_json(**overrides):
    data = {
        "name": "t",
        "grid": {"width": 5, "height": 5, "obstacles": [[2, 2]]},
        "horizon": 8,
        "agents": [
            {"id": "r0", "start": [0, 0], "pickups": [[1, 3]], "goal": [4, 4]},
            {"id": "r1", "start": [4, 0], "goal": [0, 4]},
        ],
    }
    data.update(overrides)
    return data


def error_of(fn, *args):
    with pytest.raises(DomainError) as info:
        fn(*args)
    return str(info.value)


def test_action_order_is_the_tensor_mode():
    assert ACTIONS == ("move-N", "move-S", "move-E", "move-W", "pick-up", "put-down", "wait")


def test_instance_round_trips_through_json():
    inst = parse_instance(instance_json())
    assert inst.agent_ids == ["r0", "r1"]
    assert inst.agents[0].pickups == ((1, 3),)
    assert inst.agents[1].pickups == ()
    assert parse_instance(inst.to_json()) == inst


def test_pickup_shorthand_is_one_pickup():
    data = instance_json()
    data["agents"][1] = {"id": "r1", "start": [4, 0], "pickup": [3, 3], "goal": [0, 4]}
    assert parse_instance(data).agents[1].pickups == ((3, 3),)


def test_both_pickup_forms_refused():
    data = instance_json()
    data["agents"][1] = {"id": "r1", "start": [4, 0], "pickup": [3, 3], "pickups": [], "goal": [0, 4]}
    assert "agents[1].pickup" in error_of(parse_instance, data)


@pytest.mark.parametrize(
    "agents, message",
    [
        (
            [{"id": "a", "start": [0, 0], "goal": [1, 1]}, {"id": "b", "start": [7, 2], "goal": [1, 1]}],
            "agents[1].start: [7, 2] is outside the 5x5 grid",
        ),
        (
            [{"id": "a", "start": [0, 0], "goal": [1, 1]}, {"id": "a", "start": [1, 0], "goal": [1, 1]}],
            "agents[1].id: 'a' is a duplicate of agents[0].id",
        ),
        (
            [{"id": "a", "start": [0, 0], "goal": [1, 1]}, {"id": "b", "start": [0, 0], "goal": [1, 1]}],
            "agents[1].start: [0, 0] is also the start of agents[0]",
        ),
        ([{"id": "a", "start": [2, 2], "goal": [1, 1]}], "agents[0].start: [2, 2] is an obstacle"),
        ([{"id": "a", "start": [0, 0], "goal": [2, 2]}], "agents[0].goal: [2, 2] is an obstacle"),
        (
            [{"id": "a", "start": [0, 0], "pickups": [[1, 1], [2, 2]], "goal": [1, 1]}],
            "agents[0].pickups[1]: [2, 2] is an obstacle",
        ),
        (
            [{"id": "a", "start": [0, 0], "pickups": [[1, 9]], "goal": [1, 1]}],
            "agents[0].pickups[0]: [1, 9] is outside the 5x5 grid",
        ),
        ([{"id": "bad id!", "start": [0, 0], "goal": [1, 1]}], "agents[0].id: 'bad id!' is not a valid id"),
        ([{"id": "a", "goal": [1, 1]}], "agents[0].start: is required"),
        ([{"id": "a", "start": [0], "goal": [1, 1]}], "agents[0].start: [0] is not a cell [x, y]"),
        ([{"id": "a", "start": ["x", 0], "goal": [1, 1]}], "agents[0].start: 'x' is not an integer"),
        ([], "agents: expected a non-empty list of agents"),
    ],
)
def test_agent_validation_messages(agents, message):
    assert message in error_of(parse_instance, instance_json(agents=agents))


def test_field_prefix_inside_a_request_body():
    data = instance_json(agents=[{"id": "a", "start": [9, 9], "goal": [1, 1]}])
    with pytest.raises(DomainError) as info:
        parse_instance(data, "instance")
    assert info.value.field == "instance.agents[0].start"


@pytest.mark.parametrize(
    "grid, horizon, message",
    [
        (
            {"width": MAX_GRID_CELLS // 4 + 1, "height": 4},
            8,
            f"grid: {MAX_GRID_CELLS // 4 + 1}x4 is {MAX_GRID_CELLS + 4} cells, "
            f"above the limit of {MAX_GRID_CELLS} cells",
        ),
        ({"width": 0, "height": 5}, 8, "grid.width: 0 is below the minimum 1"),
        ({"height": 5}, 8, "grid.width: is required"),
        ({"width": 5, "height": 5, "obstacles": [[5, 0]]}, 8, "grid.obstacles[0]: [5, 0] is outside the 5x5 grid"),
        (
            {"width": 5, "height": 5},
            MAX_AGENT_STEPS + 1,
            f"horizon: {MAX_AGENT_STEPS + 1} steps for 1 agents is above the limit of {MAX_AGENT_STEPS} agent-steps",
        ),
        ({"width": 5, "height": 5}, 0, "horizon: 0 is below the minimum 1"),
        ({"width": 5, "height": 5}, "ten", "horizon: 'ten' is not an integer"),
    ],
)
def test_grid_and_horizon_limits(grid, horizon, message):
    agents = [{"id": "a", "start": [0, 0], "goal": [1, 1]}]
    assert message in error_of(parse_instance, instance_json(grid=grid, horizon=horizon, agents=agents))


def test_too_many_agents():
    agents = [{"id": f"a{i}", "start": [i % 256, i // 256], "goal": [0, 0]} for i in range(MAX_AGENTS + 1)]
    data = instance_json(grid={"width": 256, "height": 256}, agents=agents)
    assert f"{MAX_AGENTS + 1} agents is above the limit of {MAX_AGENTS}" in error_of(parse_instance, data)
    plans = {a["id"]: ["wait"] for a in agents}
    assert f"{MAX_AGENTS + 1} agents is above the limit of {MAX_AGENTS}" in error_of(parse_joint_plan, plans)


def test_the_limits_are_parameters():
    agents = [{"id": f"a{i}", "start": [i, 0], "goal": [i, 1]} for i in range(4)]
    data = instance_json(grid={"width": 8, "height": 8}, horizon=25, agents=agents)
    assert len(parse_instance(data).agents) == 4
    small = Limits(max_grid_cells=63, max_agents=3, max_agent_steps=100)
    with pytest.raises(DomainError, match="8x8 is 64 cells, above the limit of 63 cells"):
        parse_instance(data, limits=small)
    with pytest.raises(DomainError, match="4 agents is above the limit of 3"):
        parse_instance(data, limits=Limits(max_agents=3))
    message = error_of(lambda: parse_instance(data, limits=Limits(max_agent_steps=99)))
    assert (
        message
        == "horizon: 25 steps for 4 agents is above the limit of 99 agent-steps (agents x horizon): at most 24 steps"
    )
    assert parse_instance(data, limits=None).horizon == 25  # a stored instance, checked before
    plans = {f"a{i}": ["wait"] * 26 for i in range(4)}
    assert "26 actions is above the limit of 24" in error_of(
        lambda: parse_joint_plan(plans, limits=Limits(max_agent_steps=99))
    )


def test_grid_rows_form_is_the_obstacles_form():
    """``rows`` are the map's lines, the first on top: row 0 is y = height - 1."""
    agents = [{"id": "a", "start": [0, 0], "goal": [1, 1]}]
    by_obstacles = parse_instance(
        instance_json(grid={"width": 3, "height": 2, "obstacles": [[0, 1], [2, 0]]}, agents=agents)
    )
    by_rows = parse_instance(instance_json(grid={"width": 3, "height": 2, "rows": ["@..", "..@"]}, agents=agents))
    assert by_rows == by_obstacles
    assert by_rows.grid.rows == ("@..", "..@")
    assert by_rows.grid.obstacles == ((0, 1), (2, 0))
    assert not by_rows.grid.free((0, 1)) and by_rows.grid.free((0, 0))
    assert by_rows.grid.free_mask.tolist() == [True, True, False, False, True, True]
    assert by_rows.to_json()["grid"] == {"width": 3, "height": 2, "obstacles": [[0, 1], [2, 0]]}


def test_large_grids_are_written_as_rows_and_read_back():
    grid = Grid(width=300, height=300, obstacles=((1, 2), (299, 299)))
    data = grid.to_json()
    assert set(data) == {"width", "height", "rows"} and data["rows"][0].endswith("@")
    assert data["rows"][297][1] == "@" and data["rows"].count("." * 300) == 298
    agents = [{"id": "a", "start": [0, 0], "goal": [5, 5]}]
    assert parse_instance(instance_json(grid=data, agents=agents)).grid == grid


@pytest.mark.parametrize(
    "rows, message",
    [
        (["..."], "grid.rows: expected 2 rows (the height), one string per map line, got 1 rows"),
        ("...", "grid.rows: expected 2 rows (the height), one string per map line, got '...'"),
        (["...", ".."], "grid.rows[1]: expected 3 characters (the width), got 2 characters"),
        (["...", [1, 2, 3]], "grid.rows[1]: expected 3 characters (the width), got [1, 2, 3]"),
        (["...", ".T."], "grid.rows[1]: 'T' at column 1 is not '.' or '@'"),
    ],
)
def test_bad_grid_rows_are_named(rows, message):
    data = instance_json(
        grid={"width": 3, "height": 2, "rows": rows}, agents=[{"id": "a", "start": [0, 0], "goal": [1, 1]}]
    )
    assert error_of(parse_instance, data) == message


def test_a_start_on_a_blocked_row_cell_is_refused():
    data = instance_json(
        grid={"width": 3, "height": 2, "rows": ["...", "@.."]}, agents=[{"id": "a", "start": [0, 0], "goal": [1, 1]}]
    )
    assert error_of(parse_instance, data) == "agents[0].start: [0, 0] is an obstacle"


def test_not_an_object():
    assert "expected an object" in error_of(parse_instance, [1, 2])


def test_plans_by_id_are_padded_with_wait_and_reported():
    inst = parse_instance(instance_json())
    plan = parse_joint_plan({"r1": ["move-N"], "r0": ["move-E", "move-E"]}, inst)
    assert plan.agent_ids == ("r0", "r1")
    assert plan.actions[0] == ("move-E", "move-E") + ("wait",) * 6
    assert plan.padded == {"r0": 6, "r1": 7}
    assert action_indices(plan).shape == (2, 8)


def test_plans_as_list_in_agent_order():
    inst = parse_instance(instance_json())
    plan = parse_joint_plan([["move-E"] * 8, ["wait"] * 8], inst)
    assert plan.agent_ids == ("r0", "r1") and plan.padded == {}


def test_plans_without_instance_pad_to_longest():
    plan = parse_joint_plan([["move-E", "move-N"], ["wait"]])
    assert plan.agent_ids == ("a0", "a1")
    assert plan.actions[1] == ("wait", "wait") and plan.padded == {"a1": 1}


@pytest.mark.parametrize(
    "plans, message",
    [
        (
            {"r0": ["move-E"] * 4 + ["jump"], "r1": []},
            "plans.r0[4]: 'jump' is not an action "
            "(expected one of move-N, move-S, move-E, move-W, pick-up, put-down, wait)",
        ),
        ({"r0": ["wait", ["move-N"]], "r1": []}, "plans.r0[1]: ['move-N'] is not an action"),
        ({"r0": [], "r1": [{"action": "wait"}]}, "plans.r1[0]: {...} is not an action"),
        ({"r0": ["wait"] * 9, "r1": []}, "plans.r0: 9 actions is longer than the horizon 8"),
        ({"r0": [], "r1": [], "r9": []}, "plans.r9: 'r9' is not an agent of the instance"),
        ({"r0": []}, "plans: no plan for agent 'r1'"),
        ([["wait"]], "plans: 1 plans given for 2 agents of the instance"),
        ([["wait"], "move-N"], "plans[1]: expected a list of actions"),
        ("move-N", "plans: expected an object by agent id or a list of action lists"),
        ({}, "plans: no plans given"),
    ],
)
def test_plan_validation_messages(plans, message):
    inst = parse_instance(instance_json())
    assert message in error_of(parse_joint_plan, plans, inst)


def test_document_with_and_without_instance():
    plan, inst = parse_joint_plan_document({"plans": {"x": ["wait"]}})
    assert inst is None and plan.agent_ids == ("x",)
    plan, inst = parse_joint_plan_document({"plans": {"r0": [], "r1": []}, "instance": instance_json()})
    assert inst.name == "t" and plan.horizon == 8
    assert "plans: is required" in error_of(parse_joint_plan_document, {"instance": instance_json()})
