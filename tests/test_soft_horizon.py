"""A soft horizon (``horizon_soft``, what a MovingAI import without a horizon writes) follows the plan."""

import pytest

from app.core.domain import DomainError, parse_instance, parse_joint_plan
from app.core.instances import MOVINGAI_DIR, load_movingai
from app.core.loop.refine import solve
from app.core.mapf.repair import repair
from app.core.models import SolveConfig
from app.core.simulate import simulate
from app.core.tensor.analysis import analyze

# a corridor of 5 with a pocket above its middle: the two agents swap ends, one waiting in the pocket; each
# alone needs 4 steps, together at least 6
POCKET = {
    "name": "pocket",
    "grid": {"width": 5, "height": 2, "obstacles": [[0, 1], [1, 1], [3, 1], [4, 1]]},
    "horizon": 4,
    "agents": [{"id": "a", "start": [0, 0], "goal": [4, 0]}, {"id": "b", "start": [4, 0], "goal": [0, 0]}],
}
STRAIGHT = {"a": ["move-E"] * 4, "b": ["move-W"] * 4}  # they meet in the middle


def test_horizon_soft_is_read_written_and_checked():
    assert parse_instance(POCKET).horizon_soft is False
    assert "horizon_soft" not in parse_instance(POCKET).to_json()
    soft = parse_instance({**POCKET, "horizon_soft": True})
    assert soft.horizon_soft and soft.to_json()["horizon_soft"] is True
    assert parse_instance(soft.to_json()) == soft
    with pytest.raises(DomainError, match="horizon_soft: 'yes' is not true or false"):
        parse_instance({**POCKET, "horizon_soft": "yes"})


def test_a_soft_horizon_accepts_longer_plans_a_hard_one_refuses_them():
    longer = {"a": ["wait"] * 6 + ["move-E"], "b": ["move-W"]}
    with pytest.raises(DomainError, match="plans.a: 7 actions is longer than the horizon 4"):
        parse_joint_plan(longer, parse_instance(POCKET))
    plan = parse_joint_plan(longer, parse_instance({**POCKET, "horizon_soft": True}))
    assert plan.horizon == 7 and plan.padded == {"b": 6}
    analysis = analyze(longer, parse_instance({**POCKET, "horizon_soft": True}))
    assert analysis.horizon == 7


def test_movingai_import_without_a_horizon_is_soft():
    files = (MOVINGAI_DIR / "empty-8-8.map", MOVINGAI_DIR / "empty-8-8-random-1.scen")
    assert load_movingai(*files, 4).horizon_soft is True
    assert load_movingai(*files, 4, horizon=30).horizon_soft is False


def test_the_repair_of_a_soft_horizon_returns_the_longer_plan_that_solves_it():
    hard = parse_instance(POCKET)
    soft = parse_instance({**POCKET, "horizon_soft": True})
    stuck = repair(hard, STRAIGHT, strategy="lacam", time_limit=5)
    assert not stuck.report.solved and all(len(row) == 4 for row in stuck.plans.values())
    assert stuck.report.fits_horizon
    assert "seeds" in stuck.report.message  # a hard horizon: other seeds were tried to fit within it
    outcome = repair(soft, STRAIGHT, strategy="lacam", time_limit=5)
    assert outcome.report.solved and not outcome.report.fits_horizon
    assert "seeds" not in outcome.report.message  # a soft one: LaCAM's first solution is kept as it is
    steps = {len(row) for row in outcome.plans.values()}
    assert len(steps) == 1 and steps.pop() > 4
    assert outcome.plans["a"][-1] != "wait" or outcome.plans["b"][-1] != "wait"  # no waits after the last action
    assert simulate(soft, outcome.plans).success


def test_a_soft_horizon_fits_when_the_plan_does():
    soft = parse_instance({**POCKET, "horizon": 10, "horizon_soft": True})
    outcome = repair(soft, STRAIGHT, strategy="lacam", time_limit=5)
    assert outcome.report.solved and outcome.report.fits_horizon
    assert {len(row) for row in outcome.plans.values()} == {10}


async def test_a_solve_with_a_soft_horizon_is_judged_at_the_plans_length():
    soft = parse_instance({**POCKET, "horizon_soft": True})
    config = SolveConfig(max_iterations=1, repair="lacam", repair_time_limit=5)
    result = await solve(soft, config)
    assert result.success and result.repair.solved and not result.repair.fits_horizon
    assert result.final_analysis.horizon == len(result.final_plans["a"]) > 4
    hard = await solve(parse_instance(POCKET), config)
    assert not hard.success and hard.final_analysis.horizon == 4
