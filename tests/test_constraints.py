"""Constraint generation rules: who yields, AVOID / SYNCHRONIZE / STAGGER, residual mode, merge, cap, dedupe."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.core.analysis import analyze
from app.core.models import Analysis, ResidualConflict, Role
from app.core.constraints import (STAGGER_DELAY, Constraint, render, agent_slack, detections, generate_constraints,
                                  merge_constraints, yielding_agent)
from app.core.domain import parse_instance
from app.core.simulate import simulate

# a crosses y=1 eastwards (length 4); b goes north along x=2 (length 2): they meet at (2,1) at t=2.
CROSSING = parse_instance({
    "grid": {"width": 5, "height": 3}, "horizon": 6,
    "agents": [{"id": "a", "start": [0, 1], "goal": [4, 1]}, {"id": "b", "start": [2, 0], "goal": [2, 2]}],
})
CROSSING_PLANS = {"a": ["move-E"] * 4 + ["wait"] * 2, "b": ["wait", "move-N", "move-N"] + ["wait"] * 3}

# Two agents trade places in a corridor: a swap between t=0 and t=1, equal slack.
SWAP = parse_instance({
    "grid": {"width": 4, "height": 1}, "horizon": 4,
    "agents": [{"id": "a", "start": [1, 0], "goal": [2, 0]}, {"id": "b", "start": [2, 0], "goal": [1, 0]}],
})
SWAP_PLANS = {"a": ["move-E", "wait", "wait", "wait"], "b": ["move-W", "wait", "wait", "wait"]}


def exact(instance, plans):
    return list(simulate(instance, plans).conflicts)


_BLANK = analyze([["wait"]])  # an analysis without an instance, whose detections and structure each test sets


def tucker(roles=(), boundaries=(), residual=()):
    structure = _BLANK.tucker.model_copy(update={"roles": [Role(role=p, agents=list(g)) for p, g in enumerate(roles)],
                                                 "phase_boundaries": list(boundaries)})
    return _BLANK.model_copy(update={"tucker": structure,
                                     "residual_conflicts": [ResidualConflict(**r) for r in residual]})


def test_the_agent_with_more_slack_yields():
    assert agent_slack(CROSSING) == {"a": 2, "b": 4}
    assert yielding_agent(CROSSING, ("a", "b")) == ("b", "a")
    assert yielding_agent(CROSSING, ("b", "a")) == ("b", "a")


def test_ties_go_to_the_later_agent():
    assert agent_slack(SWAP) == {"a": 3, "b": 3}
    assert yielding_agent(SWAP, ("a", "b")) == ("b", "a")


def test_vertex_conflict_gives_avoid_along_the_others_path():
    conflicts = exact(CROSSING, CROSSING_PLANS)
    assert [(c.kind, c.t, c.cell) for c in conflicts] == [("vertex", 2, (2, 1))]
    out = generate_constraints(CROSSING, CROSSING_PLANS, tucker(), conflicts, iteration=3)
    assert all(c.agent == "b" and c.other == "a" and c.iteration == 3 for c in out)
    avoids = {(c.t, c.cell) for c in out if c.kind == "avoid"}
    assert (2, (2, 1)) in avoids  # the conflict itself
    assert avoids == {(1, (1, 1)), (2, (2, 1)), (3, (3, 1))}  # and a's cells one step either side
    text = next(c for c in out if c.t == 2).text
    assert text == ("AVOID position (2,1) at timestep 2. Robot a will be there. "
                    "Take an alternate route or wait one step.")


def test_avoid_covers_an_agent_parked_on_the_conflict_cell():
    plans = {"a": ["move-E", "move-E", "wait", "wait", "wait", "wait"],
             "b": ["wait", "move-N", "wait", "wait", "wait", "wait"]}
    instance = CROSSING.model_copy(update={"agents": (CROSSING.agents[0].model_copy(update={"goal": (2, 1)}),
                                                      CROSSING.agents[1].model_copy(update={"goal": (2, 1)}))})
    out = generate_constraints(instance, plans, tucker(), exact(instance, plans))
    parked = sorted(c.t for c in out if c.kind == "avoid" and c.cell == (2, 1))
    assert parked[0] == 2 and len(parked) >= 3


def test_swap_avoids_the_cell_the_other_leaves():
    conflicts = exact(SWAP, SWAP_PLANS)
    assert [(c.kind, c.t) for c in conflicts] == [("swap", 0)]
    out = generate_constraints(SWAP, SWAP_PLANS, tucker(), conflicts)
    assert Constraint(kind="avoid", agent="b", t=1, cell=(1, 0), other="a") in out
    assert all(c.agent == "b" for c in out)


def test_residual_detections_avoid_the_yielding_agents_own_cell():
    analysis = tucker(residual=[{"agents": ["a", "b"], "t": 3, "score": 0.4}])
    out = generate_constraints(CROSSING, CROSSING_PLANS, analysis, exact(CROSSING, CROSSING_PLANS),
                               detector="residual")
    assert [(c.kind, c.agent, c.t, c.cell) for c in out] == [("avoid", "b", 3, (2, 2))]  # b's cell at t=3


def test_union_counts_a_pair_and_step_once():
    conflicts = exact(CROSSING, CROSSING_PLANS)
    analysis = tucker(residual=[{"agents": ["b", "a"], "t": 2, "score": 0.4},
                                {"agents": ["a", "b"], "t": 5, "score": 0.3}])
    assert len(detections(conflicts, analysis, "exact")) == 1
    assert len(detections(conflicts, analysis, "residual")) == 2
    assert [(d[0], d[2]) for d in detections(conflicts, analysis, "union")] == [("vertex", 2), ("residual", 5)]
    with pytest.raises(ValueError, match="detector"):
        generate_constraints(CROSSING, CROSSING_PLANS, analysis, conflicts, detector="psychic")


@pytest.mark.parametrize("boundaries, expected", [([4], [4]), ([5], []), ([1, 3], [1]), ([0, 2, 9], [2])])
def test_synchronize_at_the_nearest_phase_boundary_within_two_steps(boundaries, expected):
    out = generate_constraints(CROSSING, CROSSING_PLANS, tucker(boundaries=boundaries),
                               exact(CROSSING, CROSSING_PLANS))
    assert [c.t for c in out if c.kind == "synchronize"] == expected
    assert all(c.agent == "b" for c in out)


def test_stagger_only_within_one_role_group():
    conflicts = exact(CROSSING, CROSSING_PLANS)
    apart = generate_constraints(CROSSING, CROSSING_PLANS, tucker(roles=[["a"], ["b"]]), conflicts)
    assert not [c for c in apart if c.kind == "stagger"]
    shared = generate_constraints(CROSSING, CROSSING_PLANS, tucker(roles=[["a", "b"]]), conflicts)
    [stagger] = [c for c in shared if c.kind == "stagger"]
    assert stagger.agent == "b" and stagger.other == "a" and stagger.delay == STAGGER_DELAY
    assert (2, 1) in stagger.region and len(stagger.region) <= 5
    assert stagger.t == 2 + STAGGER_DELAY  # b entered the region at t=2
    assert "share a coordination role with Robot a" in stagger.text


def test_generation_reads_a_real_analysis():
    analysis = analyze(CROSSING_PLANS, CROSSING, seed=0)
    out = generate_constraints(CROSSING, CROSSING_PLANS, analysis, exact(CROSSING, CROSSING_PLANS))
    assert out == generate_constraints(CROSSING, CROSSING_PLANS, Analysis.model_validate_json(analysis.model_dump_json()),
                                       exact(CROSSING, CROSSING_PLANS))
    assert any(c.kind == "avoid" and c.t == 2 for c in out)


def test_no_conflicts_no_constraints():
    plans = {"a": ["move-E"] * 4 + ["wait"] * 2, "b": ["wait"] * 3 + ["move-N", "move-N", "wait"]}
    assert generate_constraints(CROSSING, plans, tucker(), exact(CROSSING, plans)) == []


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


constraints = st.builds(avoid, agent=st.sampled_from("abc"), t=st.integers(1, 6),
                        cell=st.tuples(st.integers(0, 2), st.integers(0, 2)), iteration=st.integers(1, 4))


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
