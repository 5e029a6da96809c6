"""analyze(): one typed result from the plan tensor and the exact simulator."""

import itertools
import random

import numpy as np
import pytest
from conftest import thousand_agent_crowd
from hypothesis import given, settings
from hypothesis import strategies as st

from app.cli import format_analysis
from app.core.domain import ACTIONS, parse_instance, parse_joint_plan
from app.core.models import MAX_SCORED_PAIRS
from app.core.tensor.analysis import (
    Analysis,
    SearchBudget,
    analyze,
    detector_metrics,
    pooled_pair_auc,
    roc_auc,
    warm_start_from,
)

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
ALWAYS = FIRST_KEYS + [
    "cp_search",
    "cp_rank_exact",
    "budget_exhausted",
    "cp_rank_message",
    "warm_started",
    "n_agents",
    "horizon",
    "params",
    "cp",
    "rho",
    "conflict_scores",
    "conflict_scores_omitted",
    "residual_conflicts",
    "residual_conflicts_omitted",
    "tucker",
    "padded",
    "agent_ids",
    "actions",
]
WITH_INSTANCE = [
    "conflicts",
    "vertex_conflicts",
    "swap_conflicts",
    "success",
    "conflict_free",
    "invalid_actions",
    "sum_of_costs",
    "makespan",
    "positions",
    "occupancy_vertex_conflicts",
    "detector",
]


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
    assert out["cp_rank_exact"] is True and out["budget_exhausted"] is False and out["cp_rank_message"] is None
    rho = np.array(out["rho"])
    # conflict_scores: the pairs with a residual detection, highest peak first, each with its peak and its
    # timestep, and the number of timesteps above tau; the series itself is rho_i * rho_j
    detected_pairs = sorted({tuple(r["agents"]) for r in out["residual_conflicts"]})
    assert sorted(tuple(p["agents"]) for p in out["conflict_scores"]) == detected_pairs
    assert out["conflict_scores_omitted"] == 0
    peaks = [p["peak"] for p in out["conflict_scores"]]
    assert peaks == sorted(peaks, reverse=True)
    index = {"r0": 0, "r1": 1, "r2": 2}
    for pair in out["conflict_scores"]:
        series = rho[index[pair["agents"][0]]] * rho[index[pair["agents"][1]]]
        assert pair["peak"] == series.max() > 0.15 and pair["t"] == int(series.argmax()) + 1
        assert pair["above"] == int((series > 0.15).sum())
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


def test_analyze_without_the_cp_search_keeps_the_exact_part_and_tucker_and_says_why():
    full = analyze(PLANS, INSTANCE)
    out = analyze(PLANS, INSTANCE, skip_cp="left for later")
    assert list(out.model_dump()) == ALWAYS + WITH_INSTANCE
    assert out.cp_search == "skipped" and out.cp_rank_message == "left for later" and not out.cp_rank_exact
    assert out.cc is None and out.cp_rank is None and out.relative_error is None and out.cp is None
    assert out.rank_curve == [] and out.rho == [] and out.residual_conflicts == [] and out.detector is None
    assert out.conflicts == full.conflicts and out.positions == full.positions and out.success == full.success
    assert out.tucker == full.tucker and full.cp_search == "done"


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
    inst = {
        "grid": {"width": 2, "height": 1},
        "horizon": 1,
        "agents": [{"id": "a", "start": [0, 0], "goal": [1, 0]}, {"id": "b", "start": [1, 0], "goal": [0, 0]}],
    }
    out = analyze({"a": ["move-E"], "b": ["move-W"]}, inst, tau=0.0).model_dump(mode="json")
    assert out["swap_conflicts"] == 1 and out["conflicts"][0]["t"] == 0
    # the swap (step 0 -> 1) is made by the first actions, timestep 1: a residual hit there is a true positive
    hits = {(tuple(c["agents"]), c["t"]) for c in out["residual_conflicts"]}
    assert out["detector"]["actual"] == 1
    assert out["detector"]["true_positives"] == int((("a", "b"), 1) in hits)


def test_detector_metrics_hand_made():
    # CS = rho_i rho_j: (0,1) = [0.9, 0.1, 0, 0], (0,2) = [0, 0.8, 0.2, 0], (1,2) = [0, 0, 0, 0.7]
    rho = np.array([[0.9, 0.8, 0.2, 0.0], [1.0, 0.125, 0.0, 0.7], [0.0, 1.0, 1.0, 1.0]])
    detected = {(0, 1, 1), (0, 2, 2), (1, 2, 4)}
    actual = {(0, 1, 1), (0, 2, 3)}
    vertex = {(0, 1, 1), (0, 2, 3)}
    m = detector_metrics(detected, actual, rho, vertex)
    assert (m.true_positives, m.detected, m.actual) == (1, 3, 2)
    assert m.precision == pytest.approx(1 / 3) and m.recall == pytest.approx(1 / 2)
    assert m.f1 == pytest.approx(2 * (1 / 3) * (1 / 2) / (1 / 3 + 1 / 2))
    # 12 (pair, t) cells; positives score 0.9 and 0.2; negatives: 0.1, 0.8, 0.7 and seven zeros
    # 0.9 beats all 10 negatives; 0.2 beats the seven zeros and 0.1, and loses to 0.8 and 0.7
    assert m.roc_auc == pytest.approx((10 + 8) / 20)


def test_detector_metrics_undefined_cases():
    rho = np.zeros((2, 3))
    m = detector_metrics(set(), set(), rho, set())
    assert m.precision is None and m.recall is None and m.f1 is None and m.roc_auc is None
    m = detector_metrics({(0, 1, 1)}, {(0, 1, 2)}, rho, {(0, 1, 2)})
    assert m.precision == 0.0 and m.recall == 0.0 and m.f1 == 0.0
    assert m.roc_auc == 0.5  # all scores tie


def test_roc_auc_matches_pairwise_definition():
    rng = np.random.default_rng(0)
    scores = rng.integers(0, 5, 40).astype(float)
    labels = rng.random(40) < 0.3
    pos, neg = scores[labels], scores[~labels]
    expected = np.mean([(p > q) + 0.5 * (p == q) for p in pos for q in neg])
    assert roc_auc(scores, labels) == pytest.approx(expected)


@given(st.integers(2, 9), st.integers(1, 5), st.integers(0, 10_000), st.integers(1, 6), st.booleans())
@settings(max_examples=60, deadline=None)
def test_pooled_pair_auc_equals_the_dense_auc(n, horizon, seed, n_positives, coarse):
    rng = np.random.default_rng(seed)
    rho = rng.random((n, horizon))
    if coarse:  # few distinct values: many ties, among positives and negatives
        rho = np.round(rho * 3) / 3
    cells = [(i, j, t) for i in range(n) for j in range(i + 1, n) for t in range(horizon)]
    positives = {cells[k] for k in rng.choice(len(cells), size=min(n_positives, len(cells)), replace=False)}
    scores = np.array([rho[i, t] * rho[j, t] for i, j, t in cells])
    labels = np.array([c in positives for c in cells])
    expected = roc_auc(scores, labels)
    got, exact = pooled_pair_auc(rho, positives)
    assert exact and (got is None) == (expected is None)
    if expected is not None:
        assert got == pytest.approx(expected, abs=1e-12)


def test_pooled_pair_auc_of_many_pairs_is_a_seeded_estimate():
    rng = np.random.default_rng(4)
    n, horizon = 120, 30
    rho = rng.random((n, horizon))
    pairs = [(i, j, t) for i in range(0, n, 7) for j in range(i + 1, n, 11) for t in range(0, horizon, 9)]
    # positives with higher scores than most: the detector works
    positives = {p for k, p in enumerate(pairs) if k % 3 == 0}
    for i, j, t in positives:
        rho[i, t] = rho[j, t] = 0.6 + 0.4 * rho[i, t]
    exact, is_exact = pooled_pair_auc(rho, positives)
    estimate, estimate_exact = pooled_pair_auc(rho, positives, exact_limit=0, sample=100_000, seed=1)
    assert is_exact and not estimate_exact
    assert estimate == pytest.approx(exact, abs=0.01)
    assert pooled_pair_auc(rho, positives, exact_limit=0, sample=100_000, seed=1)[0] == estimate


def test_warm_start_from_the_previous_analysis():
    first = analyze(PLANS, INSTANCE)
    warm = warm_start_from(first)
    rank = first.cp_rank
    assert warm.rank == rank and [f.shape for f in warm.factors] == [(3, rank), (8, rank), (7, rank)]
    again = analyze(PLANS, INSTANCE, warm_start=warm)
    assert not again.warm_started and again == first  # R* > N: the search is the cold one
    # a plan that needs only N components: the next iteration starts from it
    straight = {"r0": ["move-E"] * 4 + ["wait"] * 4, "r1": ["wait"] * 8, "r2": ["wait"] * 8}
    first = analyze(straight, INSTANCE)
    assert first.cp_rank == 3
    delayed = dict(straight, r0=["wait"] + ["move-E"] * 4 + ["wait"] * 3)
    warm = analyze(delayed, INSTANCE, warm_start=warm_start_from(first))
    assert warm.warm_started and warm.cp_rank == analyze(delayed, INSTANCE).cp_rank == 3 and warm.cp_rank_exact


def test_a_spent_budget_gives_a_flagged_bound_and_the_analysis_completes():
    out = analyze(PLANS, INSTANCE, budget=SearchBudget(max_sweeps=0))
    assert out.budget_exhausted and not out.cp_rank_exact
    assert f"R* <= {out.cp_rank}" in out.cp_rank_message
    assert out.relative_error <= 0.1 and out.detector is not None and out.conflicts
    data = out.model_dump(mode="json")
    assert data["cp_rank_exact"] is False and data["budget_exhausted"] is True
    assert f"R* {out.cp_rank} is an upper bound" in format_analysis(data)
    assert "upper bound" not in format_analysis(analyze(PLANS, INSTANCE).model_dump(mode="json"))


def test_a_thousand_agents_are_analysed_end_to_end():
    side = 40
    agents = [
        {"id": f"a{k}", "start": [k % side, k // side], "goal": [k % side, k // side + (1 if k < 500 else 0)]}
        for k in range(1000)
    ]
    instance = {"name": "thousand", "grid": {"width": side, "height": side}, "horizon": 3, "agents": agents}
    # the first 500 agents each step north into the cell the agent above them leaves: a dense moving crowd
    plans = {a["id"]: (["move-N", "wait", "wait"] if k < 500 else ["wait"] * 3) for k, a in enumerate(agents)}
    out = analyze(plans, instance)
    assert out.n_agents == 1000 and out.horizon == 3 and len(out.rho) == 1000
    assert out.cp_rank >= 1000 and out.relative_error <= 0.1
    # agent k (k < 500) moves onto the start of agent k + 40 at t = 1: a vertex conflict when that one waits
    # (k = 460 to 499, 40 agents), and both stay for t = 2 and 3
    assert out.vertex_conflicts == out.occupancy_vertex_conflicts == 120
    assert out.detector is not None and out.detector.actual == 120
    pairs = {tuple(r.agents) for r in out.residual_conflicts}
    assert len(out.conflict_scores) == min(len(pairs), MAX_SCORED_PAIRS)
    assert out.conflict_scores_omitted == len(pairs) - len(out.conflict_scores)
    assert {tuple(p.agents) for p in out.conflict_scores} <= pairs


def test_a_thousand_agents_past_the_time_budget_get_a_flagged_bound():
    """Where the rank search would pass its time limit (a clock that jumps a second per reading: already past
    it at the first ALS sweep), the analysis returns the best bound found and says so, and completes."""
    instance, plans = thousand_agent_crowd()
    clock = itertools.count(step=1.0).__next__
    out = analyze(plans, instance, budget=SearchBudget(seconds=1.0, clock=clock), cp_factors=False, tau=0.5)
    assert out.n_agents == 1000 and out.budget_exhausted and not out.cp_rank_exact
    assert out.cp_rank > 1000 and out.relative_error <= 0.1 and out.cp is None
    assert f"R* <= {out.cp_rank}" in out.cp_rank_message and "1 s" in out.cp_rank_message
    assert out.conflict_free and out.success.joint and out.detector is not None


def test_the_analysis_runs_blas_on_one_thread(monkeypatch):
    """Small matrices: more BLAS threads only wait on each other (and on busy cores, for seconds)."""
    from threadpoolctl import threadpool_info

    from app.core.tensor import analysis

    seen = []
    search = analysis.cp_rank_search

    def recording(*args, **kwargs):
        seen.append({pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"})
        return search(*args, **kwargs)

    monkeypatch.setattr(analysis, "cp_rank_search", recording)
    analyze(PLANS, INSTANCE)
    assert seen == [{1}]


def test_residual_detections_are_listed_up_to_the_cap_highest_scores_first(monkeypatch):
    """They grow with pairs of agents (over a hundred thousand, 6.5 MB, at 400 agents on a 64x64 maze with
    T = 1024): at most MAX_RESIDUAL_DETECTIONS are listed, the rest counted; the metrics see them all."""
    import app.core.tensor.analysis as analysis_module

    instance = parse_instance(
        {
            "grid": {"width": 6, "height": 6},
            "horizon": 8,
            "agents": [{"id": f"r{k}", "start": [k, 0], "goal": [5 - k, 5]} for k in range(6)],
        }
    )
    rng = random.Random(3)
    plans = {a.id: [rng.choice(ACTIONS) for _ in range(8)] for a in instance.agents}  # R* > N: a residual
    complete = analyze(plans, instance, tau=0.0, seed=0)
    monkeypatch.setattr(analysis_module, "MAX_RESIDUAL_DETECTIONS", 7)
    capped = analyze(plans, instance, tau=0.0, seed=0)

    everything = [(r.score, (r.agents, r.t)) for r in complete.residual_conflicts]
    assert len(everything) > 7 and complete.residual_conflicts_omitted == 0
    highest = sorted(s for s, _ in everything)[-7:]
    assert sorted(r.score for r in capped.residual_conflicts) == highest
    assert capped.residual_conflicts_omitted == len(everything) - 7
    order = [(r.t, r.agents) for r in capped.residual_conflicts]
    assert order == sorted(order, key=lambda o: (o[0], int(o[1][0][1:]), int(o[1][1][1:])))
    assert capped.detector == complete.detector
