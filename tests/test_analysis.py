"""analyze(): one typed result from the plan tensor and the exact simulator."""

import numpy as np
import pytest

from app.core.analysis import Analysis, analyze, detector_metrics, roc_auc
from app.core.domain import parse_instance, parse_joint_plan

INSTANCE = {
    "name": "crossing",
    "grid": {"width": 5, "height": 5, "obstacles": [[2, 2]]},
    "horizon": 8,
    "agents": [
        {"id": "r0", "start": [0, 0], "goal": [4, 0]},
        {"id": "r1", "start": [4, 0], "goal": [0, 0]},
        {"id": "r2", "start": [0, 4], "pickups": [[1, 4]], "goal": [2, 4]},
    ],
}
PLANS = {
    "r0": ["move-E"] * 4,
    "r1": ["move-W"] * 4,
    "r2": ["move-E", "pick-up", "move-E", "put-down"],
}

FIRST_KEYS = ["cc", "cp_rank", "relative_error", "rank_curve"]
ALWAYS = FIRST_KEYS + ["n_agents", "horizon", "params", "cp", "rho", "conflict_scores", "residual_conflicts",
                       "tucker", "padded", "agent_ids", "actions"]
WITH_INSTANCE = ["conflicts", "vertex_conflicts", "swap_conflicts", "success", "conflict_free",
                 "invalid_actions", "sum_of_costs", "makespan", "positions", "occupancy_vertex_conflicts",
                 "detector"]


def test_analyze_with_instance_has_documented_keys():
    out = analyze(PLANS, INSTANCE).model_dump(mode="json")
    keys = list(out)
    assert keys[:4] == FIRST_KEYS
    assert keys == ALWAYS + WITH_INSTANCE
    assert out["n_agents"] == 3 and out["horizon"] == 8
    assert out["padded"] == {"r0": 4, "r1": 4, "r2": 4}
    assert out["cc"] == pytest.approx((out["cp_rank"] - 3) / 3)
    assert out["relative_error"] <= 0.1
    assert out["params"] == {"gamma": 0.8, "epsilon": 0.1, "tau": 0.15, "seed": 0}
    assert {p["rank"] for p in out["rank_curve"]} >= {out["cp_rank"]}
    assert len(out["rho"]) == 3 and len(out["rho"][0]) == 8
    assert [p["agents"] for p in out["conflict_scores"]] == [["r0", "r1"], ["r0", "r2"], ["r1", "r2"]]
    assert len(out["cp"]["U"]) == 3 and len(out["cp"]["W"]) == 7 and len(out["cp"]["weights"]) == out["cp_rank"]
    # r0 and r1 meet at [2, 0] at t = 2; r2 does its task alone
    assert out["conflicts"] == [{"kind": "vertex", "agents": ["r0", "r1"], "t": 2, "cell": [2, 0]}]
    assert out["vertex_conflicts"] == 1 and out["swap_conflicts"] == 0
    assert out["occupancy_vertex_conflicts"] == out["vertex_conflicts"]
    assert out["success"] == {"joint": False, "agents": {"r0": True, "r1": True, "r2": True}}
    assert out["conflict_free"] is False and out["invalid_actions"] == []
    assert len(out["positions"]) == 3 and len(out["positions"][0]) == 9
    assert out["detector"]["actual"] == 1
    tucker = out["tucker"]
    assert tucker["ranks"] == [3, 4, 3]
    assert tucker["squared_error"] <= tucker["error_bound"] + 1e-9
    assert tucker["phases"][0]["start"] == 1 and tucker["phases"][-1]["end"] == 8


def test_analyze_without_instance_is_the_same_shape_with_nulls():
    out = analyze([["move-E", "move-E"], ["move-N"]]).model_dump(mode="json")
    assert list(out) == ALWAYS + WITH_INSTANCE
    assert all(out[k] is None for k in WITH_INSTANCE)
    assert out["agent_ids"] == ["a0", "a1"] and out["padded"] == {"a1": 1}


def test_analyze_accepts_models_and_is_deterministic():
    inst = parse_instance(INSTANCE)
    plan = parse_joint_plan(PLANS, inst)
    a = analyze(plan, inst, seed=3)
    b = analyze(PLANS, INSTANCE, seed=3)
    assert isinstance(a, Analysis)
    assert a.model_dump(mode="json") == b.model_dump(mode="json")


def test_analyze_validates_gamma():
    with pytest.raises(ValueError, match="gamma"):
        analyze(PLANS, INSTANCE, gamma=0.1)


def test_swap_counts_at_the_next_timestep():
    inst = {"grid": {"width": 2, "height": 1}, "horizon": 1,
            "agents": [{"id": "a", "start": [0, 0], "goal": [1, 0]}, {"id": "b", "start": [1, 0], "goal": [0, 0]}]}
    out = analyze({"a": ["move-E"], "b": ["move-W"]}, inst, tau=0.0).model_dump(mode="json")
    assert out["swap_conflicts"] == 1 and out["conflicts"][0]["t"] == 0
    # the swap (step 0 -> 1) is made by the first actions, timestep 1: a residual hit there is a true positive
    hits = {(tuple(c["agents"]), c["t"]) for c in out["residual_conflicts"]}
    assert out["detector"]["actual"] == 1
    assert out["detector"]["true_positives"] == int((("a", "b"), 1) in hits)


def test_detector_metrics_hand_made():
    cs = np.zeros((3, 3, 4))
    cs[0, 1] = [0.9, 0.1, 0.0, 0.0]
    cs[0, 2] = [0.0, 0.8, 0.2, 0.0]
    cs[1, 2] = [0.0, 0.0, 0.0, 0.7]
    detected = {(0, 1, 1), (0, 2, 2), (1, 2, 4)}
    actual = {(0, 1, 1), (0, 2, 3)}
    vertex = {(0, 1, 1), (0, 2, 3)}
    m = detector_metrics(detected, actual, cs, vertex)
    assert (m.true_positives, m.detected, m.actual) == (1, 3, 2)
    assert m.precision == pytest.approx(1 / 3) and m.recall == pytest.approx(1 / 2)
    assert m.f1 == pytest.approx(2 * (1 / 3) * (1 / 2) / (1 / 3 + 1 / 2))
    # 12 (pair, t) cells; positives score 0.9 and 0.2; negatives: 0.1, 0.8, 0.7 and seven zeros
    # 0.9 beats all 10 negatives; 0.2 beats the seven zeros and 0.1, and loses to 0.8 and 0.7
    assert m.roc_auc == pytest.approx((10 + 8) / 20)


def test_detector_metrics_undefined_cases():
    cs = np.zeros((2, 2, 3))
    m = detector_metrics(set(), set(), cs, set())
    assert m.precision is None and m.recall is None and m.f1 is None and m.roc_auc is None
    m = detector_metrics({(0, 1, 1)}, {(0, 1, 2)}, cs, {(0, 1, 2)})
    assert m.precision == 0.0 and m.recall == 0.0 and m.f1 == 0.0
    assert m.roc_auc == 0.5  # all scores tie


def test_roc_auc_matches_pairwise_definition():
    rng = np.random.default_rng(0)
    scores = rng.integers(0, 5, 40).astype(float)
    labels = rng.random(40) < 0.3
    pos, neg = scores[labels], scores[~labels]
    expected = np.mean([(p > q) + 0.5 * (p == q) for p in pos for q in neg])
    assert roc_auc(scores, labels) == pytest.approx(expected)
