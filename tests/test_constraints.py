"""Constraint generation rules: who yields, AVOID / SYNCHRONIZE / STAGGER, residual mode, merge, cap, dedupe."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.core.domain import parse_instance
from app.core.loop.constraints import (
    STAGGER_DELAY,
    Constraint,
    agent_slack,
    detections,
    generate_constraints,
    merge_constraints,
    next_constraints,
    refresh_reservations,
    render,
    replan_rounds,
    yielding_agent,
)
from app.core.models import Analysis, ResidualConflict, Role
from app.core.simulate import simulate
from app.core.tensor.analysis import analyze

# a crosses y=1 eastwards (length 4); b goes north along x=2 (length 2): they meet at (2,1) at t=2.
CROSSING = parse_instance(
    {
        "grid": {"width": 5, "height": 3},
        "horizon": 6,
        "agents": [{"id": "a", "start": [0, 1], "goal": [4, 1]}, {"id": "b", "start": [2, 0], "goal": [2, 2]}],
    }
)
CROSSING_PLANS = {"a": ["move-E"] * 4 + ["wait"] * 2, "b": ["wait", "move-N", "move-N"] + ["wait"] * 3}

# Two agents trade places in a corridor: a swap between t=0 and t=1, equal slack.
SWAP = parse_instance(
    {
        "grid": {"width": 4, "height": 1},
        "horizon": 4,
        "agents": [{"id": "a", "start": [1, 0], "goal": [2, 0]}, {"id": "b", "start": [2, 0], "goal": [1, 0]}],
    }
)
SWAP_PLANS = {"a": ["move-E", "wait", "wait", "wait"], "b": ["move-W", "wait", "wait", "wait"]}


def exact(instance, plans):
    return list(simulate(instance, plans).conflicts)


_BLANK = analyze([["wait"]])  # an analysis without an instance, whose detections and structure each test sets


def tucker(roles=(), boundaries=(), residual=()):
    structure = _BLANK.tucker.model_copy(
        update={
            "roles": [Role(role=p, agents=list(g)) for p, g in enumerate(roles)],
            "phase_boundaries": list(boundaries),
        }
    )
    return _BLANK.model_copy(
        update={"tucker": structure, "residual_conflicts": [ResidualConflict(**r) for r in residual]}
    )


def test_the_agent_with_more_slack_yields():
    assert agent_slack(CROSSING) == {"a": 2, "b": 4}
    assert yielding_agent(CROSSING, ("a", "b")) == ("b", "a")
    assert yielding_agent(CROSSING, ("b", "a")) == ("b", "a")


def test_ties_go_to_the_later_agent():
    assert agent_slack(SWAP) == {"a": 3, "b": 3}
    assert yielding_agent(SWAP, ("a", "b")) == ("b", "a")


def test_vertex_conflict_gives_a_reservation_of_the_others_route():
    conflicts = exact(CROSSING, CROSSING_PLANS)
    assert [(c.kind, c.t, c.cell) for c in conflicts] == [("vertex", 2, (2, 1))]
    out = generate_constraints(CROSSING, CROSSING_PLANS, tucker(), conflicts, iteration=3)
    [reserve] = out
    assert (reserve.kind, reserve.agent, reserve.other, reserve.iteration) == ("reserve", "b", "a", 3)
    assert (reserve.t, reserve.until) == (0, 6)  # t-3 .. t+1+6, clipped to 0..T
    assert reserve.path == ((0, 1), (1, 1), (2, 1), (3, 1), (4, 1), (4, 1), (4, 1))  # a's cells
    assert reserve.text == (
        "RESERVED: Robot a keeps its route and will be at (0,1) at t=0, (1,1) at t=1, "
        "(2,1) at t=2, (3,1) at t=3, (4,1) at t=4-6. Do not be in those cells at those "
        "timesteps and do not trade places with Robot a: wait or take another way."
    )


# a runs east along y=1 (11 steps, T=20); b goes north across it at x=6 and meets a there at t=6
LONG = parse_instance(
    {
        "grid": {"width": 12, "height": 3},
        "horizon": 20,
        "agents": [
            {"id": "a", "start": [0, 1], "goal": [11, 1]},
            {"id": "b", "start": [6, 0], "goal": [6, 2]},
            {"id": "c", "start": [7, 0], "goal": [6, 0]},
            {"id": "d", "start": [0, 0], "goal": [1, 0]},
        ],
    }
)
LONG_PLANS = {
    "a": ["move-E"] * 11 + ["wait"] * 9,
    "b": ["wait"] * 5 + ["move-N"] * 2 + ["wait"] * 13,
    "c": ["wait"] * 20,
    "d": ["move-E"] + ["wait"] * 19,
}


def test_the_window_runs_from_three_before_to_seven_after_and_on_while_the_other_stays():
    conflicts = exact(LONG, LONG_PLANS)
    assert [(c.kind, c.agents, c.t) for c in conflicts] == [("vertex", ("a", "b"), 6)]
    reserves = {c.other: c for c in generate_constraints(LONG, LONG_PLANS, tucker(), conflicts)}
    on_a = reserves["a"]
    assert on_a.agent == "b" and on_a.t == 3
    assert on_a.until == 20  # to t+7 = 13, then on: a stays at its goal from t=11 to the horizon
    assert on_a.path[:9] == tuple((x, 1) for x in range(3, 12)) and set(on_a.path[8:]) == {(11, 1)}


def test_agents_passing_by_the_conflict_are_reserved_too():
    reserves = generate_constraints(LONG, LONG_PLANS, tucker(), exact(LONG, LONG_PLANS))
    # c waits at (7,0), at distance 2 > NEAR_RADIUS from the conflict cell (6,1): not near
    assert {c.other for c in reserves} == {"a"}
    near = {**LONG_PLANS, "c": ["wait"] * 8 + ["move-W"] + ["wait"] * 11}  # at (6,0), next to (6,1), from t=9
    reserves = generate_constraints(LONG, near, tucker(), exact(LONG, near))
    assert {(c.agent, c.other) for c in reserves} == {("b", "a"), ("b", "c")}
    assert all(c.t == 3 for c in reserves)


def test_a_new_conflict_of_the_pair_widens_its_reservation():
    conflicts = exact(LONG, LONG_PLANS)
    [old] = generate_constraints(LONG, LONG_PLANS, tucker(), conflicts)
    earlier = old.model_copy(update={"t": 0, "path": old.path[:1] * 2, "iteration": 1})  # covered t=0..1
    [wider] = generate_constraints(LONG, LONG_PLANS, tucker(), conflicts, in_force=[earlier], iteration=2)
    assert (wider.t, wider.until, wider.iteration) == (0, 20, 2)
    assert wider.path[0] == (0, 1)  # a's cells, read again from the plans


def test_swap_reserves_both_steps():
    conflicts = exact(SWAP, SWAP_PLANS)
    assert [(c.kind, c.t) for c in conflicts] == [("swap", 0)]
    [reserve] = generate_constraints(SWAP, SWAP_PLANS, tucker(), conflicts)
    assert (reserve.agent, reserve.other, reserve.t) == ("b", "a", 0)
    assert reserve.path == ((1, 0), (2, 0), (2, 0), (2, 0), (2, 0))


def test_residual_detections_avoid_the_yielding_agents_own_cell():
    analysis = tucker(residual=[{"agents": ["a", "b"], "t": 3, "score": 0.4}])
    out = generate_constraints(CROSSING, CROSSING_PLANS, analysis, exact(CROSSING, CROSSING_PLANS), detector="residual")
    assert [(c.kind, c.agent, c.t, c.cell) for c in out] == [("avoid", "b", 3, (2, 2))]  # b's cell at t=3


def test_union_counts_a_pair_and_step_once():
    conflicts = exact(CROSSING, CROSSING_PLANS)
    analysis = tucker(
        residual=[{"agents": ["b", "a"], "t": 2, "score": 0.4}, {"agents": ["a", "b"], "t": 5, "score": 0.3}]
    )
    assert len(detections(conflicts, analysis, "exact")) == 1
    assert len(detections(conflicts, analysis, "residual")) == 2
    assert [(d[0], d[2]) for d in detections(conflicts, analysis, "union")] == [("vertex", 2), ("residual", 5)]
    with pytest.raises(ValueError, match="detector"):
        generate_constraints(CROSSING, CROSSING_PLANS, analysis, conflicts, detector="psychic")


@pytest.mark.parametrize("boundaries, expected", [([4], [4]), ([5], []), ([1, 3], [1]), ([0, 2, 9], [2])])
def test_synchronize_at_the_nearest_phase_boundary_within_two_steps(boundaries, expected):
    out = generate_constraints(CROSSING, CROSSING_PLANS, tucker(boundaries=boundaries), exact(CROSSING, CROSSING_PLANS))
    assert [c.t for c in out if c.kind == "synchronize"] == expected
    assert all(c.agent == "b" for c in out)


def test_stagger_for_residual_detections_within_one_role_group():
    conflicts = exact(CROSSING, CROSSING_PLANS)
    residual = [{"agents": ["a", "b"], "t": 2, "score": 0.4}]

    def staggers(roles, detector="residual"):
        out = generate_constraints(
            CROSSING, CROSSING_PLANS, tucker(roles=roles, residual=residual), conflicts, detector=detector
        )
        return [c for c in out if c.kind == "stagger"]

    assert not staggers([["a"], ["b"]])
    assert not staggers([["a", "b"]], detector="exact")  # an exact conflict has its reservation instead
    [stagger] = staggers([["a", "b"]])
    assert stagger.agent == "b" and stagger.other == "a" and stagger.delay == STAGGER_DELAY
    assert (2, 2) in stagger.region and len(stagger.region) <= 5  # around b's own cell at t=2
    assert stagger.t == 2 + STAGGER_DELAY
    assert "share a coordination role with Robot a" in stagger.text


def test_generation_reads_a_real_analysis():
    analysis = analyze(CROSSING_PLANS, CROSSING, seed=0)
    out = generate_constraints(CROSSING, CROSSING_PLANS, analysis, exact(CROSSING, CROSSING_PLANS))
    assert out == generate_constraints(
        CROSSING,
        CROSSING_PLANS,
        Analysis.model_validate_json(analysis.model_dump_json()),
        exact(CROSSING, CROSSING_PLANS),
    )
    assert any(c.kind == "reserve" and c.t <= 2 <= c.until for c in out)


def test_no_conflicts_no_constraints():
    plans = {"a": ["move-E"] * 4 + ["wait"] * 2, "b": ["wait"] * 3 + ["move-N", "move-N", "wait"]}
    assert generate_constraints(CROSSING, plans, tucker(), exact(CROSSING, plans)) == []


# ---------------------------------------------------------------- priorities, refresh, who replans


def test_a_broken_reservation_raises_the_agent_above_the_other_once():
    conflicts = exact(CROSSING, CROSSING_PLANS)
    first = next_constraints(CROSSING, CROSSING_PLANS, tucker(), conflicts, [], iteration=1)
    assert first.replan == ["b"] and first.levels == {} and first.raised == []
    # b was replanned under the reservation and still meets a where it shows a: it could not honour it
    second = next_constraints(
        CROSSING,
        CROSSING_PLANS,
        tucker(),
        conflicts,
        first.constraints,
        iteration=2,
        levels=first.levels,
        raised=first.raised,
    )
    assert second.levels == {"b": 1} and second.raised == [("b", "a")]
    assert yielding_agent(CROSSING, ("a", "b"), levels=second.levels) == ("a", "b")
    assert [(c.agent, c.other, c.iteration) for c in second.constraints if c.kind == "reserve"] == [("a", "b", 2)]
    assert second.replan == ["a"]
    # a cannot honour it either: the pair has changed order once, so it keeps this order
    third = next_constraints(
        CROSSING,
        CROSSING_PLANS,
        tucker(),
        conflicts,
        second.constraints,
        iteration=3,
        levels=second.levels,
        raised=second.raised,
    )
    assert third.levels == {"b": 1} and third.raised == [("b", "a")]
    assert third.replan == ["a"]


def test_a_reservation_of_an_old_route_is_not_broken_and_is_refreshed():
    conflicts = exact(CROSSING, CROSSING_PLANS)
    [reserve] = generate_constraints(CROSSING, CROSSING_PLANS, tucker(), conflicts)
    moved = {**CROSSING_PLANS, "a": ["wait"] + ["move-E"] * 4 + ["wait"]}  # a replanned: (2,1) at t=3
    step = next_constraints(CROSSING, moved, tucker(), exact(CROSSING, moved), [reserve], iteration=2)
    assert step.raised == [] and step.levels == {}
    [refreshed] = refresh_reservations(CROSSING, [reserve], simulate(CROSSING, moved).positions)
    assert refreshed.path == ((0, 1), (0, 1), (1, 1), (2, 1), (3, 1), (4, 1), (4, 1))
    assert refreshed.iteration == reserve.iteration


def test_replan_rounds_put_an_agent_after_the_agents_it_holds_reservations_on():
    def reserve(agent, other):
        return Constraint(kind="reserve", agent=agent, other=other, t=0, path=((0, 0),))

    agents = ["a", "b", "c", "d"]
    held = [reserve("c", "a"), reserve("d", "c"), reserve("b", "x")]
    # a has less slack than c; c and d tie and c comes first: a outranks c, c outranks d
    assert agent_slack(LONG)["a"] < agent_slack(LONG)["c"] == agent_slack(LONG)["d"]
    assert replan_rounds(LONG, agents, held) == [["a", "b"], ["c"], ["d"]]  # b waits for nobody replanning
    assert replan_rounds(LONG, ["d", "b"], held) == [["b", "d"]]  # c keeps its plan: d need not wait


# ---------------------------------------------------------------- merge, dedupe, cap


def avoid(agent="a", t=1, cell=(0, 0), iteration=1):
    return Constraint(kind="avoid", agent=agent, t=t, cell=cell, other="z", iteration=iteration)


def test_merge_dedupes_keeping_the_newest_iteration():
    merged = merge_constraints([avoid(iteration=1), avoid(t=2)], [avoid(iteration=2)], cap=15)
    assert merged == [avoid(iteration=2), avoid(t=2)]


def test_cap_keeps_the_newest_per_agent():
    old = [avoid(t=t, iteration=1) for t in range(1, 11)]
    new = [avoid(t=t, cell=(1, 1), iteration=2) for t in range(1, 9)] + [avoid(agent="b", t=1)]
    merged = merge_constraints(old, new, cap=12)
    mine = [c for c in merged if c.agent == "a"]
    assert len(mine) == 12
    assert sum(c.iteration == 2 for c in mine) == 8  # every new one
    assert sorted(c.t for c in mine if c.iteration == 1) == [1, 2, 3, 4]  # then the earliest old ones
    assert [c for c in merged if c.agent == "b"] == [avoid(agent="b", t=1)]
    assert merge_constraints(old, new, cap=0) == []


def test_reservations_are_one_per_pair_and_not_capped():
    reserves = [Constraint(kind="reserve", agent="a", other=f"o{k}", t=1, path=((k, 0),)) for k in range(20)]
    newer = reserves[0].model_copy(update={"t": 0, "path": ((5, 5), (0, 0)), "iteration": 2})
    merged = merge_constraints(reserves + [avoid(t=t) for t in range(1, 6)], [newer], cap=3)
    assert sum(c.kind == "reserve" for c in merged) == 20 and sum(c.kind == "avoid" for c in merged) == 3
    assert newer in merged and reserves[0] not in merged


constraints = st.builds(
    avoid,
    agent=st.sampled_from("abc"),
    t=st.integers(1, 6),
    cell=st.tuples(st.integers(0, 2), st.integers(0, 2)),
    iteration=st.integers(1, 4),
)


@settings(max_examples=80, deadline=None)
@given(old=st.lists(constraints, max_size=25), new=st.lists(constraints, max_size=25), cap=st.integers(0, 8))
def test_merge_properties(old, new, cap):
    merged = merge_constraints(old, new, cap)
    assert all(c in old or c in new for c in merged)
    keys = [(c.kind, c.agent, c.t, c.cell, c.other, c.region) for c in merged]
    assert len(keys) == len(set(keys))
    for agent in "abc":
        assert sum(c.agent == agent for c in merged) <= cap
    assert merge_constraints(merged, [], cap) == merged


def test_the_text_travels_with_the_constraint_in_json():
    c = Constraint(kind="avoid", agent="r0", t=3, cell=(1, 2), other="r1")
    data = c.model_dump(mode="json")
    assert data["text"] == render(c) and data["text"].startswith("AVOID position (1,2) at timestep 3.")
    assert Constraint.model_validate(data) == c
