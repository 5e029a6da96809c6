"""Every rule of docs/domain.md for instances and joint plans, and every validation message."""

import pytest

from app.core.domain import (
    ACTIONS,
    MAX_AGENTS,
    MAX_GRID_SIDE,
    MAX_HORIZON,
    DomainError,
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
            {"width": MAX_GRID_SIDE + 1, "height": 5},
            8,
            f"grid.width: {MAX_GRID_SIDE + 1} is above the limit {MAX_GRID_SIDE}",
        ),
        ({"width": 0, "height": 5}, 8, "grid.width: 0 is below the minimum 1"),
        ({"height": 5}, 8, "grid.width: is required"),
        ({"width": 5, "height": 5, "obstacles": [[5, 0]]}, 8, "grid.obstacles[0]: [5, 0] is outside the 5x5 grid"),
        ({"width": 5, "height": 5}, MAX_HORIZON + 1, f"horizon: {MAX_HORIZON + 1} is above the limit {MAX_HORIZON}"),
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
    assert f"{MAX_AGENTS + 1} agents is above the limit {MAX_AGENTS}" in error_of(parse_instance, data)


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
