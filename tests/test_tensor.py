"""Numerics of app.core.tensor: encodings, CP-ALS and rank search, residual scores, HOSVD, occupancy."""

import numpy as np
import pytest
import tensorly as tl
from hypothesis import given, settings
from hypothesis import strategies as st
from tensorly.decomposition import parafac

from app.core import tensor as tc
from app.core.domain import ACTIONS, Agent, Grid, Instance, JointPlan
from app.core.simulate import simulate
from app.core.tensor import cp, rank_search

K = len(ACTIONS)


def low_rank_tensor(shape, rank, seed):
    """A tensor of CP rank ``rank`` with standard normal factors."""
    rng = np.random.default_rng(seed)
    return np.einsum("ir,tr,kr->itk", *[rng.standard_normal((s, rank)) for s in shape])


def random_actions(n, horizon, seed):
    return np.random.default_rng(seed).integers(0, K, size=(n, horizon))


# ---------------------------------------------------------------- encodings


def test_hard_tensor_is_one_hot():
    a = random_actions(3, 6, 0)
    h = tc.hard_tensor(a)
    assert h.shape == (3, 6, K)
    assert np.array_equal(h.sum(axis=2), np.ones((3, 6)))
    assert np.array_equal(h.argmax(axis=2), a)


@given(st.floats(min_value=1 / K + 1e-6, max_value=1 - 1e-6), st.integers(0, 10_000))
@settings(max_examples=30, deadline=None)
def test_soft_tensor_rows_sum_to_one(gamma, seed):
    a = random_actions(2, 5, seed)
    x = tc.soft_tensor(a, gamma)
    np.testing.assert_allclose(x.sum(axis=2), 1.0, rtol=0, atol=1e-12)
    assert np.allclose(np.take_along_axis(x, a[..., None], axis=2), gamma)


def test_soft_tensor_paper_example():
    x = tc.soft_tensor(np.array([[0]]), 0.8)
    np.testing.assert_allclose(x[0, 0], [0.8] + [0.2 / 6] * 6)


@pytest.mark.parametrize("gamma", [1 / K, 0.1, 1.0, 1.5, -0.2])
def test_gamma_out_of_range_is_refused(gamma):
    with pytest.raises(ValueError, match="gamma"):
        tc.soft_tensor(random_actions(2, 3, 0), gamma)


def test_actions_are_validated():
    with pytest.raises(ValueError):
        tc.hard_tensor(np.array([[0, 7]]))
    with pytest.raises(ValueError):
        tc.hard_tensor(np.zeros((0, 3), dtype=int))


# ---------------------------------------------------------------- CP-ALS


def test_one_hot_mttkrp_matches_dense():
    x = tc.soft_tensor(random_actions(40, 60, 1))
    one_hot = cp._OneHot(x.argmax(axis=2), (1 - 0.8) / 6, 0.8, K)
    dense = cp._Dense(x)
    rng = np.random.default_rng(0)
    u, v, w = rng.random((40, 5)), rng.random((60, 5)), rng.random((K, 5))
    np.testing.assert_allclose(one_hot.m1(v, w), dense.m1(v, w), rtol=1e-12)
    np.testing.assert_allclose(one_hot.m2(u, w), dense.m2(u, w), rtol=1e-12)
    np.testing.assert_allclose(one_hot.m3(u, v), dense.m3(u, v), rtol=1e-12)
    assert isinstance(cp._operator(x), cp._OneHot)
    assert isinstance(cp._operator(x + 1e-9 * rng.random(x.shape)), cp._Dense)


# ALS is a local method: from some starts it swamps; these seeds converge (deterministically).
@pytest.mark.parametrize("seed", [0, 2, 3])
def test_cp_als_recovers_exact_low_rank(seed):
    x = low_rank_tensor((6, 8, 5), 3, seed)
    cp = tc.cp_als(x, 3, init="random", random_state=seed, max_iter=500, tol=1e-12)
    assert cp.relative_error < 1e-4
    np.testing.assert_allclose(tc.cp_to_tensor(cp), x, atol=1e-3 * np.abs(x).max())


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_cp_als_matches_tensorly_parafac(seed):
    x = tc.soft_tensor(random_actions(3, 12, seed))
    rank = 6
    ours = tc.cp_als(x, rank, init="random", random_state=seed, max_iter=200, tol=1e-10)
    errors = []
    for s in range(3):
        ref = parafac(x, rank, n_iter_max=200, init="random", random_state=s, tol=1e-10)
        errors.append(np.linalg.norm(x - tl.cp_to_tensor(ref)) / np.linalg.norm(x))
    # same objective, same algorithm: errors of the same size (ALS local minima differ a little)
    assert ours.relative_error <= max(errors) + 0.03
    assert ours.relative_error >= min(errors) - 0.03


@pytest.mark.parametrize(
    "shape,rank,seed",
    [
        ((6, 8, 5), 3, 0),
        ((6, 8, 5), 3, 1),
        ((7, 9, 6), 4, 0),
        ((7, 9, 6), 4, 2),
        ((10, 12, 7), 5, 0),
        ((10, 12, 7), 5, 4),
    ],
)
def test_rank_search_recovers_known_rank(shape, rank, seed):
    x = low_rank_tensor(shape, rank, seed)
    res = tc.cp_rank_search(x, epsilon=1e-3, random_state=seed, lower_bound=1, n_restarts=4)
    assert res.rank == rank
    assert res.relative_error <= 1e-3
    curve = dict(res.rank_curve)
    assert curve[rank - 1] > 1e-3  # verified: one rank less does not reach epsilon


def test_rank_search_is_verified_and_bounded_below_by_n():
    x = tc.soft_tensor(random_actions(4, 10, 3))
    res = tc.cp_rank_search(x, epsilon=0.1, random_state=0)
    curve = dict(res.rank_curve)
    assert res.rank >= 4 and res.lower_bound == 4
    assert res.relative_error <= 0.1 and curve[res.rank] <= 0.1
    if res.rank > 4:
        assert curve[res.rank - 1] > 0.1
    assert res.rank <= res.separable_bound
    u, v, w = res.factors
    assert u.shape == (4, res.rank) and v.shape == (10, res.rank) and w.shape == (K, res.rank)
    err = np.linalg.norm(x - tc.cp_to_tensor(res.cp)) / np.linalg.norm(x)
    assert err == pytest.approx(res.relative_error)
    assert [r for r, _ in res.rank_curve] == sorted(r for r, _ in res.rank_curve)


def test_svd_start_matches_tensorly_init_svd():
    from tensorly.decomposition._cp import initialize_cp

    x = tc.soft_tensor(random_actions(4, 9, 5))
    ours = cp._svd_init(x, 3, np.random.default_rng(0))
    _, ref = initialize_cp(x, 3, init="svd")
    for a, b in zip(ours, ref):  # singular vectors are defined up to sign
        np.testing.assert_allclose(np.abs(a), np.abs(b), atol=1e-10)
    wide = cp._svd_init(x, 6, np.random.default_rng(0))  # more columns than agents: padded, as tensorly does
    assert [f.shape for f in wide] == [(4, 6), (9, 6), (K, 6)]


def test_rank_search_just_below_r_star_gets_every_start():
    x = tc.soft_tensor(random_actions(3, 12, 4))
    res = tc.cp_rank_search(x, epsilon=0.1, random_state=1, n_restarts=2)
    below = res.rank - 1
    if below >= res.lower_bound:
        # R* - 1 failed from a warm start, the HOSVD start and a random start
        probe = rank_search._RankProbe(x, epsilon=0.1, random_state=1, n_restarts=2, max_iter=200, tol=1e-7)
        assert not probe.restarts(below)
        assert probe.runs == 2
        assert dict(res.rank_curve)[below] > 0.1


def test_independent_identical_agents_reach_rank_n():
    # two agents with a single repeated action each: rank-1 slices, R* = N = 2 exactly
    x = tc.soft_tensor(np.array([[0] * 6, [2] * 6]))
    res = tc.cp_rank_search(x, epsilon=0.1)
    assert res.rank == 2
    assert tc.coordination_complexity(res.rank, 2) == 0.0


def test_separable_bound_counts_distinct_actions():
    a = np.array([[0, 0, 1, 6, 6], [2, 2, 2, 6, 6]])
    r_sep, errors = tc.separable_rank_bound(tc.soft_tensor(a), epsilon=1e-9)
    assert r_sep == 3 + 2
    assert errors[r_sep] == pytest.approx(0.0, abs=1e-6)


def test_rank_search_same_seed_bit_identical():
    x = tc.soft_tensor(random_actions(3, 15, 7))
    a = tc.cp_rank_search(x, random_state=5)
    b = tc.cp_rank_search(x, random_state=5)
    assert a.rank == b.rank and a.rank_curve == b.rank_curve and a.n_als_runs == b.n_als_runs
    assert np.array_equal(a.weights, b.weights)
    for fa, fb in zip(a.factors, b.factors):
        assert np.array_equal(fa, fb)


# ---------------------------------------------------------------- warm starts and budgets


KNOWN_RANK_CASES = [((6, 8, 5), 3, 0), ((6, 8, 5), 3, 1), ((7, 9, 6), 4, 0), ((10, 12, 7), 5, 0)]


@pytest.mark.parametrize("shape,rank,seed", KNOWN_RANK_CASES)
def test_warm_start_finds_the_same_rank_as_a_cold_search(shape, rank, seed):
    x = low_rank_tensor(shape, rank, seed)
    search = dict(epsilon=1e-3, random_state=seed, lower_bound=rank, n_restarts=4)
    cold = tc.cp_rank_search(x, **search)
    # the previous iteration: one agent's factor row differs (the same rank)
    rng = np.random.default_rng(seed)
    u, v, w = [rng.standard_normal((s, rank)) for s in shape]  # the factors of low_rank_tensor
    u[0] += 0.3 * np.random.default_rng(seed + 100).standard_normal(rank)
    previous = tc.cp_rank_search(np.einsum("ir,tr,kr->itk", u, v, w), **search)
    assert previous.rank == rank
    warm = tc.cp_rank_search(x, warm_start=previous.warm_start(), **search)
    assert warm.warm_started and warm.rank == cold.rank == rank and warm.exact and warm.relative_error <= 1e-3
    # above the lower bound the search is the cold one, run for run, even when the warm run fails
    below = dict(search, lower_bound=rank - 1)
    cold_below = tc.cp_rank_search(x, **below)
    failing = tc.WarmStart(rank - 1, *_deflated(previous, rank - 1))
    for start in (previous.warm_start(), failing):
        warm = tc.cp_rank_search(x, warm_start=start, **below)
        assert warm.rank == cold_below.rank == rank and warm.rank_curve == cold_below.rank_curve
        assert np.array_equal(warm.weights, cold_below.weights)
        assert dict(warm.rank_curve)[rank - 1] > 1e-3


def _deflated(result, rank):
    keep = np.argsort(-result.weights)[:rank]
    return result.weights[keep], tuple(f[:, keep] for f in result.factors)


def test_warm_start_from_the_same_plan_is_cheaper_and_bit_identical():
    x = tc.soft_tensor(random_actions(4, 12, 3))
    cold = tc.cp_rank_search(x, random_state=2)
    a = tc.cp_rank_search(x, random_state=2, warm_start=cold.warm_start())
    b = tc.cp_rank_search(x, random_state=2, warm_start=cold.warm_start())
    assert a.rank == b.rank and a.rank_curve == b.rank_curve and np.array_equal(a.weights, b.weights)
    if cold.rank == 4:
        assert a.warm_started and a.sweeps < cold.sweeps


@st.composite
def neighbouring_plans(draw):
    """A joint plan and the previous iteration's: a few actions of one agent differ."""
    n, horizon = draw(st.integers(1, 4)), draw(st.integers(2, 10))
    style = draw(st.sampled_from(["straight", "random"]))
    if style == "straight":  # shortest-path-like: one or two move directions, then wait
        rows = []
        for _ in range(n):
            first, second = draw(st.integers(0, 3)), draw(st.integers(0, 3))
            cut, stop = sorted(draw(st.lists(st.integers(0, horizon), min_size=2, max_size=2)))
            rows.append([first] * cut + [second] * (stop - cut) + [6] * (horizon - stop))
        actions = np.array(rows)
    else:
        actions = np.array(
            draw(st.lists(st.lists(st.integers(0, K - 1), min_size=horizon, max_size=horizon), min_size=n, max_size=n))
        )
    previous = actions.copy()
    agent = draw(st.integers(0, n - 1))
    for t in draw(st.lists(st.integers(0, horizon - 1), max_size=3)):
        previous[agent, t] = draw(st.integers(0, K - 1))
    return actions, previous, draw(st.integers(0, 3))


@given(neighbouring_plans())
@settings(max_examples=40, deadline=None)
def test_warm_search_agrees_with_the_cold_one(case):
    actions, previous, seed = case
    x = tc.soft_tensor(actions)
    cold = tc.cp_rank_search(x, random_state=seed)
    warm = tc.cp_rank_search(
        x, random_state=seed, warm_start=tc.cp_rank_search(tc.soft_tensor(previous), random_state=seed).warm_start()
    )
    curve = dict(warm.rank_curve)
    assert warm.exact and not warm.budget_exhausted and warm.message == ""
    assert warm.rank >= warm.lower_bound == actions.shape[0]
    assert warm.relative_error <= 0.1 and curve[warm.rank] <= 0.1
    if warm.rank > warm.lower_bound:
        assert curve[warm.rank - 1] > 0.1
    # a warm search only adds a start at N: it never ends above the cold R*, and finds N whenever cold does
    assert warm.rank <= cold.rank
    if warm.rank > warm.lower_bound:
        assert warm.rank == cold.rank and warm.rank_curve == cold.rank_curve


def test_budget_of_no_sweep_returns_the_separable_bound():
    x = tc.soft_tensor(random_actions(4, 12, 5))
    res = tc.cp_rank_search(x, budget=tc.SearchBudget(max_sweeps=0))
    r_sep, _ = tc.separable_rank_bound(x)
    assert res.rank == max(4, r_sep) and res.sweeps == 0 and res.n_als_runs >= 1
    assert not res.exact and res.budget_exhausted
    assert f"R* <= {res.rank}" in res.message and "0 ALS sweeps" in res.message
    assert res.relative_error <= 0.1
    err = np.linalg.norm(x - tc.cp_to_tensor(res.cp)) / np.linalg.norm(x)
    assert err == pytest.approx(res.relative_error)


def test_budget_of_sweeps_returns_a_flagged_upper_bound_deterministically():
    x = tc.soft_tensor(random_actions(4, 14, 6))
    full = tc.cp_rank_search(x, random_state=1)
    assert full.exact and full.sweeps > 40
    budget = tc.SearchBudget(max_sweeps=40)
    a = tc.cp_rank_search(x, random_state=1, budget=budget)
    b = tc.cp_rank_search(x, random_state=1, budget=budget)
    assert a.budget_exhausted and not a.exact and a.sweeps == 40
    assert a.rank >= full.rank and a.relative_error <= 0.1
    assert dict(a.rank_curve)[a.rank] == a.relative_error
    assert a.rank == b.rank and a.rank_curve == b.rank_curve and np.array_equal(a.weights, b.weights)
    # a budget the search does not reach changes nothing
    roomy = tc.cp_rank_search(x, random_state=1, budget=tc.SearchBudget(max_sweeps=full.sweeps))
    assert roomy.exact and roomy.rank == full.rank and np.array_equal(roomy.weights, full.weights)


def test_time_budget_reads_the_injected_clock():
    x = tc.soft_tensor(random_actions(4, 14, 6))
    ticks = iter(range(10_000))
    res = tc.cp_rank_search(x, random_state=1, budget=tc.SearchBudget(seconds=25, clock=lambda: next(ticks)))
    # the clock is read once at the start and once before every sweep: one tick per sweep
    assert res.budget_exhausted and res.sweeps == 24 and "25 s" in res.message
    assert res.relative_error <= 0.1


def test_budget_validation():
    with pytest.raises(ValueError, match="max_sweeps"):
        tc.SearchBudget(max_sweeps=-1)
    with pytest.raises(ValueError, match="seconds"):
        tc.SearchBudget(seconds=0)
    with pytest.raises(ValueError, match="rank 2 needs"):
        tc.WarmStart(2, np.ones(3), (np.ones((4, 3)), np.ones((5, 3)), np.ones((K, 3))))


# ---------------------------------------------------------------- residual and scores


def dense_scores(rho):
    """CS(i, j, t) for every pair and step, the N x N x T way."""
    return rho[:, None, :] * rho[None, :, :]


def test_residual_scores_and_detections():
    x = tc.soft_tensor(random_actions(3, 8, 2))
    res = tc.cp_rank_search(x, epsilon=0.3)
    e = tc.residual(x, res)
    np.testing.assert_allclose(np.linalg.norm(e) / np.linalg.norm(x), res.relative_error)
    rho = tc.residual_norms(e)
    assert rho.shape == (3, 8)
    cs = dense_scores(rho)
    hits = tc.residual_detections(rho, tau=0.0)
    assert all(i < j for i, j, _ in hits)
    assert set(hits) == {(i, j, t) for i in range(3) for j in range(i + 1, 3) for t in range(8) if cs[i, j, t] > 0}


def test_residual_detections_hand_made():
    rho = np.array([[0.5, 0.1], [0.5, 0.1], [0.2, 0.9]])
    hits = tc.residual_detections(rho, tau=0.15)
    # CS: (0,1,0) = 0.25 > 0.15; (0,2,0) = (1,2,0) = 0.10, (0,2,1) = (1,2,1) = 0.09, (0,1,1) = 0.01
    assert hits == [(0, 1, 0)]


@given(
    st.integers(2, 12),
    st.integers(1, 6),
    st.integers(0, 10_000),
    st.sampled_from([0.0, 0.05, 0.15, 0.3]),
    st.booleans(),
)
@settings(max_examples=60, deadline=None)
def test_sparse_pair_scores_equal_the_dense_ones(n, horizon, seed, threshold, strict):
    rng = np.random.default_rng(seed)
    rho = rng.random((n, horizon)) * rng.random((n, 1))
    rho[rng.random((n, horizon)) < 0.2] = 0.0  # ties at zero
    if threshold > 0 and n >= 2:  # an entry exactly at the threshold
        rho[0, 0], rho[1, 0] = threshold, 1.0
    cs = dense_scores(rho)
    passes = cs > threshold if strict else cs >= threshold
    expected = sorted((t, i, j) for i in range(n) for j in range(i + 1, n) for t in range(horizon) if passes[i, j, t])
    i, j, t, scores = tc.pair_scores_above(rho, threshold, strict=strict)
    assert list(zip(t.tolist(), i.tolist(), j.tolist())) == expected
    assert np.array_equal(scores, cs[i, j, t])


# ---------------------------------------------------------------- Tucker


@given(st.integers(1, 5), st.integers(1, 9), st.integers(0, 10_000), st.data())
@settings(max_examples=40, deadline=None)
def test_tucker_error_within_hosvd_bound(n, horizon, seed, data):
    x = tc.soft_tensor(random_actions(n, horizon, seed))
    ranks = (
        data.draw(st.integers(1, n)),
        data.draw(st.integers(1, min(horizon, n * K))),
        data.draw(st.integers(1, min(K, n * horizon))),
    )
    tk = tc.tucker_hosvd(x, ranks)
    assert tk.squared_error <= tk.error_bound + 1e-9 * np.sum(x * x) + 1e-12
    assert tk.core.shape == ranks
    assert tk.relative_error == pytest.approx(np.sqrt(tk.squared_error) / np.linalg.norm(x))


def test_tucker_defaults_and_derived_structure():
    a = np.array([[2] * 5 + [0] * 5 + [6] * 5, [3] * 5 + [0] * 5 + [6] * 5, [6] * 15])
    tk = tc.tucker_hosvd(tc.soft_tensor(a))
    assert tk.ranks == (3, 4, 3)
    assert sorted(i for g in tk.roles for i in g) == [0, 1, 2]
    assert sorted(name for g in tk.action_types for name in g) == sorted(ACTIONS)
    assert tk.phases[0].start == 0 and tk.phases[-1].end == 14
    for left, right in zip(tk.phases, tk.phases[1:]):
        assert left.end + 1 == right.start and left.phase != right.phase
    assert tk.phase_boundaries == [p.start for p in tk.phases[1:]]
    for f in tk.factors:  # deterministic signs: largest-|.| entry of every column is positive
        assert np.all(f[np.argmax(np.abs(f), axis=0), np.arange(f.shape[1])] > 0)


@pytest.mark.parametrize("shape", [(30, 12, 7), (2, 40, 7), (60, 2, 7)])
def test_tucker_factors_are_the_leading_singular_vectors_of_the_unfoldings(shape):
    rng = np.random.default_rng(3)
    x = rng.random(shape)
    tk = tc.tucker_hosvd(x)
    for mode, (factor, sigma) in enumerate(zip(tk.factors, tk.singular_values)):
        unfolding = np.moveaxis(x, mode, 0).reshape(x.shape[mode], -1)
        left, expected, _ = np.linalg.svd(unfolding, full_matrices=False)
        np.testing.assert_allclose(sigma, expected, rtol=1e-7, atol=1e-9 * expected[0])
        r = factor.shape[1]
        np.testing.assert_allclose(np.abs(factor.T @ left[:, :r]), np.eye(r), atol=1e-6)  # same vectors up to sign


def test_tucker_rank_validation():
    with pytest.raises(ValueError, match="ranks"):
        tc.tucker_hosvd(tc.soft_tensor(random_actions(2, 4, 0)), (3, 2, 2))


# ---------------------------------------------------------------- occupancy


def test_occupancy_matrix_is_sparse_one_per_row():
    pos = np.array([[[0, 0], [1, 0]], [[1, 1], [1, 0]]])
    o = tc.occupancy_matrix(pos, 3, 2)
    assert o.shape == (2 * 2, 6) and o.nnz == 4
    assert o[1 * 2 + 0, 1] == 1 and o[1 * 2 + 1, 1] == 1  # both agents in cell 1 at t = 1
    assert tc.occupancy_vertex_conflicts(pos, 3, 2) == [(0, 1, 1)]


def test_occupancy_contraction_on_a_large_grid_over_many_steps():
    """orz900d's 978k cells over 6535 positions are 6.4 billion (t, c) columns: only those used are built."""
    steps, width, height = 6535, 1491, 656
    pos = np.zeros((2, steps, 2), dtype=np.int64)
    pos[0, :, 0] = np.arange(steps) % width
    pos[1, :, 0] = (np.arange(steps) + 5) % width
    pos[1, 3] = pos[0, 3]  # they meet once, at t = 3
    assert tc.occupancy_vertex_conflicts(pos, width, height) == [(0, 1, 3)]


def test_occupancy_triple_collision_gives_all_pairs():
    pos = np.zeros((3, 2, 2), dtype=int)
    pos[:, 0, 0] = [0, 1, 2]
    assert tc.occupancy_vertex_conflicts(pos, 3, 1) == [(0, 1, 1), (0, 2, 1), (1, 2, 1)]


@st.composite
def instances_and_plans(draw):
    width, height = draw(st.integers(1, 5)), draw(st.integers(1, 5))
    cells = [(x, y) for x in range(width) for y in range(height)]
    n = draw(st.integers(1, min(5, len(cells))))
    chosen = draw(st.permutations(cells))
    starts, free = chosen[:n], chosen[n:]
    obstacles = draw(st.lists(st.sampled_from(free), max_size=3, unique=True)) if free else []
    goals = [draw(st.sampled_from([c for c in cells if c not in obstacles])) for _ in range(n)]
    horizon = draw(st.integers(1, 12))
    agents = tuple(Agent(id=f"r{i}", start=starts[i], goal=goals[i]) for i in range(n))
    inst = Instance(
        name="h", grid=Grid(width=width, height=height, obstacles=tuple(obstacles)), horizon=horizon, agents=agents
    )
    rows = [tuple(draw(st.lists(st.sampled_from(ACTIONS), min_size=horizon, max_size=horizon))) for _ in range(n)]
    plan = JointPlan(agent_ids=tuple(a.id for a in agents), actions=tuple(rows))
    return inst, plan


@given(instances_and_plans())
@settings(max_examples=120, deadline=None)
def test_occupancy_contraction_equals_simulator_vertex_conflicts(case):
    inst, plan = case
    sim = simulate(inst, plan)
    index = {aid: k for k, aid in enumerate(plan.agent_ids)}
    exact = {(index[c.agents[0]], index[c.agents[1]], c.t) for c in sim.conflicts if c.kind == "vertex"}
    found = tc.occupancy_vertex_conflicts(sim.positions, inst.grid.width, inst.grid.height)
    assert len(found) == sim.vertex_conflicts
    assert set(found) == exact
    # the same contraction through the sparse occupancy matrix
    o = tc.occupancy_matrix(sim.positions, inst.grid.width, inst.grid.height)
    n, steps = len(plan.agent_ids), plan.horizon + 1
    total = 0
    for t in range(steps):
        block = o[t * n : (t + 1) * n]
        gram = (block @ block.T).toarray()
        total += int(np.triu(gram, k=1).sum())
    assert total == sim.vertex_conflicts


def test_a_tall_wide_unfolding_through_its_gram_matrix_gives_the_svd_result(monkeypatch):
    """Thousands of agents x a few thousand timestep-actions: the agents' unfolding goes through a^T a (the
    SVD took minutes at 10,000 agents); the factors, singular values and error bound are the SVD's."""
    from app.core.tensor import tucker

    x = np.random.default_rng(4).random((60, 8, 7))
    by_svd = tucker.tucker_hosvd(x)
    monkeypatch.setattr(tucker, "_SVD_MAX_COLUMNS", 10)  # the 60 x 56 unfolding counts as wide
    shapes, svd = [], np.linalg.svd
    monkeypatch.setattr(np.linalg, "svd", lambda a, **kw: shapes.append(a.shape) or svd(a, **kw))
    by_gram = tucker.tucker_hosvd(x)
    assert (60, 56) not in shapes, "the agents' unfolding went through its gram matrix"
    for a, b in zip(by_svd.factors, by_gram.factors, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-10)
    for a, b in zip(by_svd.singular_values, by_gram.singular_values, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-8)
    assert by_gram.error_bound == pytest.approx(by_svd.error_bound, rel=1e-9)
    assert by_gram.squared_error <= by_gram.error_bound + 1e-9
