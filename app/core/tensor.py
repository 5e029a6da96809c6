"""Joint-plan tensors and their algebra (DESIGN section 5, paper sections 3.4 and 4).

Conventions
-----------
* A joint plan is an int array ``actions`` of shape (N, T) of indices into ``ACTIONS`` (K = 7).
* Tensors are (N, T, K): agents x timesteps x actions. Tensor index ``t`` (0-based) holds the action
  that takes an agent from position ``pos(t)`` to ``pos(t + 1)``; it is the paper's timestep ``t + 1``.
* Every function returns one typed result; everything random takes a seed, and the same input with the
  same seed gives bit-identical output.

Pure numerics: numpy, scipy and (for checks) tensorly; no web, database or HTTP code.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import scipy.linalg
import scipy.sparse
from scipy.linalg.lapack import dposv as _posv

from .domain import ACTIONS

K_ACTIONS = len(ACTIONS)

__all__ = [
    "CPResult",
    "CPRankResult",
    "SearchBudget",
    "WarmStart",
    "TuckerResult",
    "PhaseSegment",
    "hard_tensor",
    "soft_tensor",
    "cp_als",
    "cp_to_tensor",
    "cp_rank_search",
    "separable_rank_bound",
    "residual",
    "residual_norms",
    "pair_scores_above",
    "pair_scores_by_step",
    "residual_detections",
    "coordination_complexity",
    "tucker_hosvd",
    "cell_indices",
    "occupancy_matrix",
    "occupancy_vertex_conflicts",
]


# ---------------------------------------------------------------- encodings


def _check_actions(actions: np.ndarray, n_actions: int) -> np.ndarray:
    a = np.asarray(actions)
    if a.ndim != 2 or a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError(f"actions must be a non-empty (N, T) array, got shape {a.shape}")
    if not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"actions must be integers, got dtype {a.dtype}")
    if a.min() < 0 or a.max() >= n_actions:
        raise ValueError(f"actions must lie in [0, {n_actions}), got values in [{a.min()}, {a.max()}]")
    return a.astype(np.int64, copy=False)


def hard_tensor(actions: np.ndarray, n_actions: int = K_ACTIONS) -> np.ndarray:
    """One-hot plan tensor ``T^H(i, t, k) = 1[a_i^t = a_k]`` of shape (N, T, K)."""
    a = _check_actions(actions, n_actions)
    n, horizon = a.shape
    out = np.zeros((n, horizon, n_actions))
    out[np.arange(n)[:, None], np.arange(horizon)[None, :], a] = 1.0
    return out


def soft_tensor(actions: np.ndarray, gamma: float = 0.8, n_actions: int = K_ACTIONS) -> np.ndarray:
    r"""Soft plan tensor (paper Def. 6).

    .. math:: \mathcal{T}(i,t,k) = \gamma \, 1[a_i^t = a_k] + \frac{1-\gamma}{K-1} \, 1[a_i^t \ne a_k]

    Every fibre ``T(i, t, :)`` sums to 1.

    Raises
    ------
    ValueError
        If ``gamma`` is not in the open interval ``(1/K, 1)``.
    """
    gamma = float(gamma)
    if not (1.0 / n_actions < gamma < 1.0):
        raise ValueError(f"gamma must be in (1/K, 1) = ({1.0 / n_actions:.4f}, 1), got gamma={gamma}")
    low = (1.0 - gamma) / (n_actions - 1)
    return low + (gamma - low) * hard_tensor(actions, n_actions)


# ---------------------------------------------------------------- MTTKRP operators


class _Dense:
    """MTTKRPs of a general dense 3-way tensor through its unfoldings."""

    def __init__(self, x: np.ndarray):
        n, horizon, k = x.shape
        self.x1 = x.reshape(n, horizon * k)
        self.x2 = x.transpose(1, 0, 2).reshape(horizon, n * k)
        self.x3 = x.transpose(2, 0, 1).reshape(k, n * horizon)

    @staticmethod
    def _kr(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return (a[:, None, :] * b[None, :, :]).reshape(-1, a.shape[1])

    def m1(self, v, w):
        return self.x1 @ self._kr(v, w)

    def m2(self, u, w):
        return self.x2 @ self._kr(u, w)

    def m3(self, u, v):
        return self.x3 @ self._kr(u, v)


class _OneHot:
    r"""MTTKRPs of ``T = c + (h - c) H`` with ``H`` one-hot along the action mode.

    The constant part is rank 1, so its MTTKRP is the outer product of column sums; the one-hot part is a
    sparse gather: ``sum_{t,k} H(i,t,k) V(t,r) W(k,r) = sum_k W(k,r) (H_k V)(i,r)`` with ``H_k`` the N x T
    indicator of action k. Cost O(N T R) per mode instead of O(N T K R). The most frequent action (waiting
    at the goal, in long plans) is left out of the sparse matrices: every (i, t) has exactly one action, so
    its block is the column sum minus the others' (``H_c V = 1 1^T V - sum_{k != c} H_k V``).
    """

    def __init__(self, actions: np.ndarray, low: float, high: float, k: int):
        n, horizon = actions.shape
        self.n, self.t, self.k = n, horizon, k
        self.low, self.scale = low, high - low
        self.common = int(np.bincount(actions.ravel(), minlength=k).argmax())
        rest = actions != self.common
        i_idx, t_idx = np.nonzero(rest)
        a = actions[rest]
        ones = np.ones(a.size)
        self.hs = scipy.sparse.csr_matrix((ones, (a * n + i_idx, t_idx)), shape=(k * n, horizon))
        self.ht = scipy.sparse.csr_matrix((ones, (a * horizon + t_idx, i_idx)), shape=(k * horizon, n))

    def _blocks(self, sparse, factor, rows: int) -> np.ndarray:
        """``(H_k F)`` for every action k, shape (K, rows, R); the common action's block from the column sum."""
        y = (sparse @ factor).reshape(self.k, rows, -1)
        y[self.common] = factor.sum(0) - y.sum(axis=0)
        return y

    def m1(self, v, w):
        y = self._blocks(self.hs, v, self.n)
        return self.low * (v.sum(0) * w.sum(0)) + self.scale * np.einsum("kir,kr->ir", y, w)

    def m2(self, u, w):
        y = self._blocks(self.ht, u, self.t)
        return self.low * (u.sum(0) * w.sum(0)) + self.scale * np.einsum("ktr,kr->tr", y, w)

    def m3(self, u, v):
        y = self._blocks(self.hs, v, self.n)
        return self.low * (u.sum(0) * v.sum(0)) + self.scale * np.einsum("kir,ir->kr", y, u)


_ONEHOT_MIN_FIBRES = 2000  # below this many (i, t) fibres the dense BLAS path is faster


def _operator(x: np.ndarray) -> _Dense | _OneHot:
    """The one-hot operator when ``x = low + (high - low) * onehot(argmax)`` exactly, else the dense one."""
    k = x.shape[2]
    if k >= 2:
        a = x.argmax(axis=2)
        high = float(x[0, 0, a[0, 0]])
        low = float(x[0, 0, (int(a[0, 0]) + 1) % k])
        if high > low and x.shape[0] * x.shape[1] >= _ONEHOT_MIN_FIBRES:
            rebuilt = low + (high - low) * hard_tensor(a, k)
            if np.array_equal(rebuilt, x):
                return _OneHot(a, low, high, k)
    return _Dense(x)


# ---------------------------------------------------------------- CP-ALS


@dataclass(frozen=True)
class CPResult:
    """A CP decomposition ``T ~ sum_r weights[r] U[:, r] o V[:, r] o W[:, r]`` with unit-norm columns."""

    weights: np.ndarray  # (R,)
    factors: tuple[np.ndarray, np.ndarray, np.ndarray]  # U (N, R), V (T, R), W (K, R)
    relative_error: float
    n_iter: int

    @property
    def rank(self) -> int:
        return int(self.weights.shape[0])


def cp_to_tensor(cp: CPResult) -> np.ndarray:
    """The full tensor ``sum_r lambda_r u_r o v_r o w_r``."""
    return _reconstruct(cp.weights, cp.factors)


def _reconstruct(weights: np.ndarray, factors) -> np.ndarray:
    """``sum_r weights[r] U[:, r] o V[:, r] o W[:, r]`` as one matrix product: ``(U diag(w)) (V . W)^T``."""
    u, v, w = factors
    n, horizon, k = u.shape[0], v.shape[0], w.shape[0]
    khatri_rao = (v[:, None, :] * w[None, :, :]).reshape(horizon * k, -1)
    return ((u * weights) @ khatri_rao.T).reshape(n, horizon, k)


def _normalize(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    norms = np.sqrt(np.einsum("ir,ir->r", a, a))
    return a / np.where(norms > 0, norms, 1.0), norms


def _solve(gram: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``m @ inv(gram)`` for a symmetric PSD gram, with a tiny ridge (the paper's eps_reg) for stability.

    ``gram`` is a scratch array: the ridge is added to its diagonal in place.
    """
    r = gram.shape[0]
    diagonal = gram.reshape(-1)[:: r + 1]
    diagonal += 1e-12 * max(float(diagonal.sum()) / r, 1e-300)
    _, sol, info = _posv(gram, m.T)
    if info == 0:
        return sol.T
    return np.linalg.lstsq(gram, m.T, rcond=None)[0].T


def _unit_columns(a: np.ndarray) -> np.ndarray:
    norms = np.sqrt((a * a).sum(axis=0))
    norms[norms == 0] = 1.0
    return a / norms


def _hopeless(history: list[float], target: float, remaining: int, window: int, warmup: int) -> bool:
    """True when even the recent per-sweep decrease, kept up for all remaining sweeps, misses ``target``.

    Only judged after ``warmup`` sweeps (ALS often sits on a plateau before it drops), on the average
    decrease over the last ``window`` sweeps; ALS decreases slow down over time, so the linear
    extrapolation is optimistic and only gives up on runs that would not reach the target at their pace.
    """
    if len(history) <= max(window, warmup):
        return False
    pace = (history[-window - 1] - history[-1]) / window
    return history[-1] - target > pace * remaining


_PATIENCE = (10, 30)  # (window, warmup) of :func:`_hopeless` for runs that decide R*
_SCREENING_PATIENCE = (5, 10)  # for runs that only look for a bracket; a rank they fail is checked again


def _als(op, norm_x2: float, u, v, w, *, max_iter: int, tol: float, target: float | None,
         patience: tuple[int, int] = _PATIENCE, meter: _Meter | None = None):
    """ALS from (u, v, w). Returns (weights, (U, V, W), relative error, sweeps).

    Stops after ``max_iter`` sweeps, when the relative error falls by less than ``tol`` in a sweep, with a
    ``target`` once the error reaches it or cannot reach it at its current pace (:func:`_hopeless` with
    ``patience`` = (window, warmup)), and when ``meter`` refuses another sweep (before any sweep the error is
    reported as infinite).
    """
    # No per-sweep normalisation: each factor is the least-squares solution given the other two, so the
    # column scales cannot drift (u scales as 1 / (|v| |w|), and v and w come back to their own scale).
    norm_x = np.sqrt(norm_x2)
    v = _unit_columns(v)
    gv, gw = v.T @ v, w.T @ w
    history = [np.inf]
    it = 0
    for sweep in range(1, max_iter + 1):
        if meter is not None and not meter.take():
            break
        it = sweep
        u = _solve(gv * gw, op.m1(v, w))
        gu = u.T @ u
        v = _solve(gu * gw, op.m2(u, w))
        gv = v.T @ v
        m3 = op.m3(u, v)
        w = _solve(gu * gv, m3)
        gw = w.T @ w
        sq = norm_x2 - 2.0 * float(np.vdot(w, m3)) + float(np.vdot(gu * gv, gw))
        history.append(np.sqrt(max(sq, 0.0)) / norm_x)
        if history[-2] - history[-1] < tol:
            break
        if target is not None and (history[-1] <= target or _hopeless(history, target, max_iter - it, *patience)):
            break
    (u, nu), (v, nv), (w, nw) = _normalize(u), _normalize(v), _normalize(w)
    return nu * nv * nw, (u, v, w), float(history[-1]), it


def _exact_error(x: np.ndarray, weights, factors) -> float:
    return float(np.linalg.norm(x - _reconstruct(weights, factors)) / np.linalg.norm(x))


@dataclass(frozen=True)
class _Triples:
    """The singular triples of all agent slices ``T(i, :, :)``, largest sigma first (ties: lower agent first).

    Triple m is ``sigma[m] * left[m] o right[m]`` in the slice of agent ``agent[m]``.
    """

    agent: np.ndarray  # (M,)
    sigma: np.ndarray  # (M,)
    left: np.ndarray  # (M, T)
    right: np.ndarray  # (M, K)

    def __len__(self) -> int:
        return int(self.sigma.shape[0])


def _slice_svds(x: np.ndarray) -> _Triples:
    """All singular triples of the agent slices, by one batched SVD."""
    left, sig, right = np.linalg.svd(x, full_matrices=False)  # (N, T, m), (N, m), (N, m, K)
    n, m = sig.shape
    agent = np.repeat(np.arange(n), m)
    flat = sig.ravel()
    order = np.lexsort((agent, -flat))  # stable: equal (sigma, agent) keep their singular-value order
    return _Triples(agent[order], flat[order], left.transpose(0, 2, 1).reshape(n * m, -1)[order],
                    right.reshape(n * m, -1)[order])


_INIT_NOISE = 1e-2


def _structured_init(x: np.ndarray, rank: int, triples, rng: np.random.Generator):
    """Agent-separable start: the best rank-``rank`` approximation among sums of per-agent SVD terms.

    Component r is ``e_i o sigma u o v`` for the r-th largest singular triple over all agent slices, plus a
    1% seeded perturbation; ranks beyond the number of triples get small random columns.
    """
    u, v, w = _separable_factors(x.shape, rank, triples)
    # a small seeded perturbation keeps ALS off the saddle points of exactly separable starts
    u += _INIT_NOISE * rng.standard_normal(u.shape)
    w += _INIT_NOISE * rng.standard_normal(w.shape) * np.linalg.norm(w, axis=0).clip(1e-12)
    extra = rank - min(rank, len(triples))
    if extra:
        scale = 1e-3 * np.linalg.norm(x) / np.sqrt(x.size)
        u[:, -extra:] = rng.random((n, extra))
        v[:, -extra:] = scale * rng.random((horizon, extra))
        w[:, -extra:] = rng.random((k, extra))
    return u, v, w


def _separable_factors(shape, rank: int, triples: _Triples):
    """Component r = ``e_i o sigma left o right`` of the r-th largest triple; zero columns beyond them."""
    n, horizon, k = shape
    u = np.zeros((n, rank))
    v = np.zeros((horizon, rank))
    w = np.zeros((k, rank))
    used = min(rank, len(triples))
    columns = np.arange(used)
    u[triples.agent[:used], columns] = 1.0
    v[:, :used] = (triples.sigma[:used, None] * triples.left[:used]).T
    w[:, :used] = triples.right[:used].T
    return u, v, w


def _svd_init(x: np.ndarray, rank: int, rng: np.random.Generator):
    """The HOSVD start (tensorly's ``init="svd"``): the leading left singular vectors of every unfolding, the
    first scaled by its singular values; columns beyond a mode's size are uniform [0, 1) from ``rng``."""
    factors = []
    for mode in range(3):
        left, sig, _ = np.linalg.svd(_unfold(x, mode), full_matrices=False)
        k = min(rank, left.shape[1])
        factor = left[:, :k] * sig[:k] if mode == 0 else left[:, :k]
        if k < rank:
            factor = np.hstack((factor, rng.random((x.shape[mode], rank - k))))
        factors.append(factor)
    return tuple(factors)


def _random_init(shape, rank: int, rng: np.random.Generator):
    n, horizon, k = shape
    return rng.random((n, rank)), rng.random((horizon, rank)), rng.random((k, rank))


def _rng(random_state: int, *key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(random_state), *map(int, key)]))


def cp_als(
    tensor: np.ndarray,
    rank: int,
    *,
    init: str = "structured",
    random_state: int = 0,
    max_iter: int = 200,
    tol: float = 1e-7,
) -> CPResult:
    r"""Rank-``rank`` CP decomposition by alternating least squares.

    Each sweep solves, for the agent factor (and likewise for V and W),

    .. math:: U \leftarrow \mathcal{T}_{(1)} (W \odot V) \left( W^\top W * V^\top V + \epsilon_{reg} I \right)^{-1}

    with a tiny ridge ``eps_reg``. When the tensor is a soft or hard plan tensor (``c + (h - c) H`` with ``H``
    one-hot) the MTTKRP ``T_(1) (W . V)`` is computed as a sparse gather plus a rank-1 term, O(N T R) per mode.

    Parameters
    ----------
    tensor : ndarray, shape (N, T, K)
    rank : int
        Number of components R >= 1.
    init : {"structured", "random"}
        ``structured``: the agent-separable truncated-SVD start (see :func:`separable_rank_bound`);
        ``random``: uniform [0, 1) factors drawn from ``random_state``.
    random_state : int
        Seed for every random draw.
    max_iter : int
        Maximum number of ALS sweeps.
    tol : float
        Stop when the relative error decreases by less than ``tol`` in one sweep.

    Returns
    -------
    CPResult
        Unit-norm factor columns, weights and the exact relative error ``||T - T_R||_F / ||T||_F``.
    """
    x = np.asarray(tensor, dtype=float)
    if x.ndim != 3:
        raise ValueError(f"tensor must be 3-way, got shape {x.shape}")
    if rank < 1:
        raise ValueError(f"rank must be >= 1, got rank={rank}")
    rng = _rng(random_state, rank, 0)
    if init == "structured":
        start = _structured_init(x, rank, _slice_svds(x), rng)
    elif init == "random":
        start = _random_init(x.shape, rank, rng)
    else:
        raise ValueError(f"init must be 'structured' or 'random', got init={init!r}")
    weights, factors, _, n_iter = _als(
        _operator(x), float(np.sum(x * x)), *start, max_iter=max_iter, tol=tol, target=None
    )
    return CPResult(weights, factors, _exact_error(x, weights, factors), n_iter)


# ---------------------------------------------------------------- rank search


@dataclass(frozen=True)
class SearchBudget:
    """How much work one rank search may do; ``None`` means unlimited.

    ``max_sweeps`` counts ALS sweeps over all runs of the search (deterministic); ``seconds`` is wall time read
    from ``clock`` (a function returning seconds, injectable for tests). Both are checked before every sweep.
    """

    max_sweeps: int | None = None
    seconds: float | None = None
    clock: Callable[[], float] = time.monotonic

    def __post_init__(self):
        if self.max_sweeps is not None and self.max_sweeps < 0:
            raise ValueError(f"max_sweeps must be >= 0, got max_sweeps={self.max_sweeps}")
        if self.seconds is not None and not self.seconds > 0:
            raise ValueError(f"seconds must be > 0, got seconds={self.seconds}")

    def describe(self) -> str:
        parts = ([f"{self.max_sweeps} ALS sweeps"] if self.max_sweeps is not None else []) + (
            [f"{self.seconds:g} s"] if self.seconds is not None else [])
        return " or ".join(parts) or "unlimited"


class _Meter:
    """Hands out ALS sweeps until the budget is spent."""

    def __init__(self, budget: SearchBudget | None):
        self.budget = budget
        self.sweeps = 0
        self.exhausted = False
        seconds = None if budget is None else budget.seconds
        self.deadline = None if seconds is None else budget.clock() + seconds

    def take(self) -> bool:
        if self.exhausted:
            return False
        b = self.budget
        if b is not None and ((b.max_sweeps is not None and self.sweeps >= b.max_sweeps)
                              or (self.deadline is not None and b.clock() >= self.deadline)):
            self.exhausted = True
            return False
        self.sweeps += 1
        return True


class _BudgetExhausted(Exception):
    """Raised inside the search once its budget is spent; the search then returns its best bound."""


@dataclass(frozen=True)
class WarmStart:
    """Where a rank search on a similar tensor ended (the previous iteration's plan of the same agents):
    its rank, weights and unit-norm factors, as in :class:`CPRankResult` (see :func:`cp_rank_search`)."""

    rank: int
    weights: np.ndarray
    factors: tuple[np.ndarray, np.ndarray, np.ndarray]

    def __post_init__(self):
        columns = {len(self.weights)} | {f.shape[1] for f in self.factors}
        if self.rank < 1 or columns != {self.rank}:
            raise ValueError(f"a warm start of rank {self.rank} needs that many weights and factor columns, got "
                             f"{sorted(columns)}")


@dataclass(frozen=True)
class CPRankResult:
    """Outcome of :func:`cp_rank_search`.

    ``rank_curve`` lists every ``(R, error)`` actually evaluated, sorted by R; the error of an R is the best
    over its runs. ``separable_bound`` is the rank at which the agent-separable SVD start alone already
    reaches ``epsilon`` (an upper bound on ``rank`` when it is >= the lower bound N).

    ``exact`` is True when the search finished: ``err(rank) <= epsilon`` and, unless ``rank`` is the lower
    bound, ``rank - 1`` failed from every start. When the budget stopped the search first, ``exact`` is
    False, ``budget_exhausted`` True, and ``rank`` is the smallest rank found within epsilon: an upper bound
    on R*; ``message`` says so. ``sweeps`` counts the ALS sweeps of the whole search (polish included).
    """

    rank: int
    relative_error: float
    rank_curve: list[tuple[int, float]]
    weights: np.ndarray
    factors: tuple[np.ndarray, np.ndarray, np.ndarray]
    n_als_runs: int
    epsilon: float
    lower_bound: int
    separable_bound: int
    cp: CPResult = field(repr=False)
    exact: bool = True
    budget_exhausted: bool = False
    message: str = ""
    sweeps: int = 0
    warm_started: bool = False

    def warm_start(self) -> WarmStart:
        """This result as the start of the next search."""
        return WarmStart(self.rank, self.weights, self.factors)


def _separable_errors(triples: _Triples, norm_x2: float) -> np.ndarray:
    """``errors[R]`` of the best agent-separable rank-R approximation, R = 0..len(triples)."""
    sig2 = triples.sigma ** 2
    tail = np.append(np.cumsum(sig2[::-1])[::-1], 0.0)  # tail[R] = sum of the dropped sigma^2
    return np.sqrt(tail / norm_x2)


def separable_rank_bound(tensor: np.ndarray, epsilon: float = 0.1) -> tuple[int, list[float]]:
    r"""Smallest R reached by agent-separable decompositions, and their error curve.

    Restricting every component to one agent (``u_r = e_i``), the best rank-R approximation keeps the R
    largest singular values over all agent slices ``T(i, :, :)`` (Eckart-Young per slice), so

    .. math:: \mathrm{err}_{sep}(R)^2 = \frac{\sum_{\text{dropped}} \sigma^2}{\|\mathcal{T}\|_F^2}.

    A one-hot or soft plan slice has rank equal to the agent's number of distinct actions, so the exact
    bound is ``sum_i #distinct actions of agent i``. Returns ``(R_sep, errors)`` with ``errors[R]`` for
    R = 0..(number of triples).
    """
    x = np.asarray(tensor, dtype=float)
    errors = _separable_errors(_slice_svds(x), float(np.sum(x * x)))
    return _first_within(errors, epsilon), errors.tolist()


def _first_within(errors: np.ndarray, epsilon: float) -> int:
    hits = np.flatnonzero(errors <= epsilon)
    return int(hits[0]) if hits.size else len(errors) - 1


class _RankProbe:
    """Runs ALS at given ranks and keeps, per rank, the best run and its error (the rank curve)."""

    def __init__(self, x, *, epsilon, random_state, n_restarts, max_iter, tol, budget=None):
        self.x = x
        self.op = _operator(x)
        self.norm_x2 = float(np.sum(x * x))
        self.triples = _slice_svds(x)
        self.separable_errors = _separable_errors(self.triples, self.norm_x2)
        self.eps, self.seed = epsilon, random_state
        self.n_restarts, self.max_iter, self.tol = n_restarts, max_iter, tol
        self.meter = _Meter(budget)
        self.curve: dict[int, float] = {}
        self.best: dict[int, tuple] = {}
        self.runs = 0
        self.warm_started = False

    def _record(self, rank: int, result) -> bool:
        if rank not in self.curve or result[2] < self.curve[rank]:
            self.curve[rank] = result[2]
            self.best[rank] = result
        return result[2] <= self.eps

    def run(self, rank: int, start, screening: bool = False) -> bool:
        """One ALS run at ``rank`` from ``start``; True when it reaches epsilon. A ``screening`` run gives up
        sooner (:data:`_SCREENING_PATIENCE`). Raises :class:`_BudgetExhausted` once the budget is spent."""
        self.runs += 1
        patience = _SCREENING_PATIENCE if screening else _PATIENCE
        result = _als(self.op, self.norm_x2, *start, max_iter=self.max_iter, tol=self.tol, target=self.eps,
                      patience=patience, meter=self.meter)
        reached = self._record(rank, result)
        if self.meter.exhausted:
            raise _BudgetExhausted
        return reached

    def separable(self, rank: int) -> bool:
        """The best agent-separable rank-``rank`` decomposition itself (no ALS); its error is exact by
        Eckart-Young, so when it is within epsilon (with a margin for rounding) the rank is reached."""
        u, v, w = _separable_factors(self.x.shape, rank, self.triples)
        used = min(rank, len(self.triples))
        weights = np.zeros(rank)
        weights[:used] = self.triples.sigma[:used]
        v[:, :used] = self.triples.left[:used].T  # unit columns: the scale is in the weights
        error = float(self.separable_errors[used])
        self._record(rank, (weights, (u, v, w), error, 0))
        return error <= self.eps * (1.0 - 1e-9)

    def slabs(self, rank: int) -> bool:
        """When ``T K <= rank``: the exact decomposition ``sum_{t,k} T(:, t, k) o e_t o e_k``, padded with
        zero-weight components (no ALS). Error 0 up to rounding."""
        n, horizon, k = self.x.shape
        if horizon * k > rank:
            return False
        fibres = self.x.reshape(n, horizon * k)
        weights = np.zeros(rank)
        weights[: horizon * k] = np.linalg.norm(fibres, axis=0)
        u, v, w = np.zeros((n, rank)), np.zeros((horizon, rank)), np.zeros((k, rank))
        u[0], v[0], w[0] = 1.0, 1.0, 1.0  # unit columns for the zero-weight padding
        u[:, : horizon * k] = fibres / np.where(weights[: horizon * k] > 0, weights[: horizon * k], 1.0)
        v[:, : horizon * k] = np.repeat(np.eye(horizon), k, axis=1)
        w[:, : horizon * k] = np.tile(np.eye(k), horizon)
        return self._record(rank, (weights, (u, v, w), _exact_error(self.x, weights, (u, v, w)), 0))

    def structured(self, rank: int, screening: bool = False) -> bool:
        start = _structured_init(self.x, rank, self.triples, _rng(self.seed, rank, 0))
        return self.run(rank, start, screening)

    def deflated(self, source: int, rank: int, screening: bool = False) -> bool:
        """Warm start at ``rank`` from the best run at ``source`` minus its smallest-weight components."""
        return self.run(rank, _deflate(*self.best[source][:2], rank), screening)

    def grown(self, source: int, rank: int) -> bool:
        """Warm start at ``rank`` from the best run at ``source`` plus the leading agent-slice singular
        triples of its residual (the structured start of what it leaves unexplained)."""
        weights, (u, v, w) = self.best[source][:2]
        w = w * weights
        res = self.x - _reconstruct(np.ones(source), (u, v, w))
        extra = _structured_init(res, rank - source, _slice_svds(res), _rng(self.seed, rank, source))
        return self.run(rank, tuple(np.hstack((a, b)) for a, b in zip((u, v, w), extra)), screening=True)

    def warm(self, rank: int, warm: WarmStart) -> bool:
        """ALS at the warm start's rank from its factors. Kept only when it reaches epsilon, so that after a
        failure the search goes on exactly as a cold one."""
        self.runs += 1
        self.warm_started = True
        u, v, w = warm.factors
        result = _als(self.op, self.norm_x2, u, v, w * warm.weights, max_iter=self.max_iter, tol=self.tol,
                      target=self.eps, meter=self.meter)
        if result[2] <= self.eps:
            self._record(rank, result)
        if self.meter.exhausted:
            raise _BudgetExhausted
        return result[2] <= self.eps

    def restarts(self, rank: int) -> bool:
        """Up to ``n_restarts`` more starts at ``rank`` until one reaches epsilon: the HOSVD start, then seeded
        random ones."""
        for restart in range(1, self.n_restarts + 1):
            rng = _rng(self.seed, rank, restart)
            start = _svd_init(self.x, rank, rng) if restart == 1 else _random_init(self.x.shape, rank, rng)
            if self.run(rank, start):
                return True
        return False

    def smallest_reached(self) -> int | None:
        reached = [r for r, e in self.curve.items() if e <= self.eps]
        return min(reached) if reached else None


def _deflate(weights: np.ndarray, factors, rank: int):
    """The ``rank`` largest-weight components (in their original order), weights folded into W."""
    u, v, w = factors
    keep = np.sort(np.argsort(-weights, kind="stable")[:rank])
    return u[:, keep], v[:, keep], w[:, keep] * weights[keep]


def _usable(warm: WarmStart | None, shape) -> bool:
    if warm is None:
        return False
    u, v, w = warm.factors
    return (u.shape[0], v.shape[0], w.shape[0]) == tuple(shape)


_POLISH_SWEEPS = 20  # the decomposition kept at R* is refined by up to this many more sweeps,
_POLISH_TOL = 1e-4  # while each lowers the relative error by at least this much (warm starts arrive polished)


def cp_rank_search(
    tensor: np.ndarray,
    *,
    epsilon: float = 0.1,
    random_state: int = 0,
    n_restarts: int = 2,
    max_iter: int = 200,
    tol: float = 1e-7,
    lower_bound: int | None = None,
    warm_start: WarmStart | None = None,
    budget: SearchBudget | None = None,
) -> CPRankResult:
    r"""Minimal CP rank within relative error ``epsilon`` (paper section 4.1).

    .. math:: R^* = \min\{R \ge N : \|\mathcal{T} - [\![\Lambda; U, V, W]\!]\|_F / \|\mathcal{T}\|_F \le \varepsilon\}

    The paper increments R from N (the number of agents) upward, so R* is never below N: the search keeps
    that lower bound (``lower_bound`` defaults to N; pass 1 for the plain minimal rank). Instead of the linear
    scan it gallops: up from N by 1, 2, 4, ... components (warm starts that add the residual's leading
    agent-slice singular triples) until a rank reaches epsilon, capped by the agent-separable bound ``R_sep``
    (:func:`separable_rank_bound`, reached by the structured start), then down again by deflation (drop the
    smallest-weight components and re-run warm). At N two decompositions without ALS are tried first: when
    ``T K <= N`` the exact one by (t, k) fibres, and the best agent-separable one (exact error by Eckart-Young;
    plans of agents that mostly repeat one action reach epsilon there).
    The answer is verified, not assumed monotone: ``err(R*) <= epsilon`` and, unless ``R*`` is the lower
    bound, ``err(R* - 1) > epsilon`` are both evaluated and appear in ``rank_curve``.

    With a ``warm_start`` (the previous iteration's :meth:`CPRankResult.warm_start`) whose rank is the lower
    bound N and whose factors fit the tensor, ALS first runs from those factors at N; when that reaches
    epsilon, R* = N (usually after one sweep, and the polish below starts from a polished decomposition).
    Otherwise the search is the cold one, run for run, so a warm search never ends above the cold search's
    R* and gives the same R* whenever the cold one finds N. (Warm starts above N were tried and left out:
    on the loop iterations of the paper's presets they ended above the cold R* as often as a change of
    seed, and the converged reference sided with the cold search every time.)

    ``err(R)`` in ``rank_curve`` is the best error of the runs made at R: warm starts (grown or
    deflated), the structured start (at N and at ``R_sep``) and, for the rank just below a success,
    ``n_restarts`` more starts (the HOSVD start of tensorly's ``init="svd"``, then seeded random ones; stopped
    once one reaches epsilon). Each run stops after ``max_iter`` sweeps, when its error falls by less than
    ``tol`` in a sweep, once it reaches epsilon, or when at its recent pace it cannot reach epsilon within
    ``max_iter``. Runs that only look for the bracket (growing from N, and descent steps of more than one
    rank) judge that pace sooner; every rank the answer rests on (R* - 1) is judged with full patience
    and all its starts. ALS is a local method, so R* is the smallest rank at which some run reached epsilon:
    an upper bound on the mathematical minimum, checked by an exact reconstruction. The decomposition kept
    at R* is refined from its best run by up to 20 more sweeps, while a sweep lowers the error by 1e-4 or more
    (not when its error is already below ``tol``).

    A ``budget`` (:class:`SearchBudget`) bounds the ALS sweeps or the wall time. When it runs out the search
    stops and returns the smallest rank found within epsilon (or, before any, the separable bound with its
    exact separable decomposition): ``exact`` is then False and ``message`` says what is known. The search
    never fails for lack of budget.

    Parameters
    ----------
    tensor : ndarray, shape (N, T, K)
    epsilon : float
        Relative Frobenius error threshold, in (0, 1).
    random_state : int
        Seed; the same tensor, seed and warm start give bit-identical results (unless a time budget stops it).
    n_restarts : int
        Further starts at the rank just below a success (the HOSVD start, then seeded random ones).
    max_iter, tol : ALS stopping rules.
    lower_bound : int, optional
        Smallest rank considered; defaults to N as in the paper.
    warm_start : WarmStart, optional
        Where a search on a similar tensor ended.
    budget : SearchBudget, optional
        Limit on the work; unlimited by default.

    Returns
    -------
    CPRankResult
    """
    x = np.asarray(tensor, dtype=float)
    if x.ndim != 3:
        raise ValueError(f"tensor must be 3-way, got shape {x.shape}")
    if not (0.0 < epsilon < 1.0):
        raise ValueError(f"epsilon must be in (0, 1), got epsilon={epsilon}")
    if not np.any(x):
        raise ValueError("tensor is all zeros")
    lo = max(1, x.shape[0] if lower_bound is None else int(lower_bound))
    probe = _RankProbe(x, epsilon=epsilon, random_state=random_state, n_restarts=n_restarts,
                       max_iter=max_iter, tol=tol, budget=budget)
    r_sep = _first_within(probe.separable_errors, epsilon)
    hi = max(lo, r_sep)
    message = ""
    try:
        rank = _search(probe, lo, hi, warm_start)
    except _BudgetExhausted:
        rank = probe.smallest_reached()
        if rank is None:
            probe.separable(hi)
            rank = hi
        message = (f"the rank search used up its budget ({budget.describe()}): rank {rank} reaches epsilon, "
                   f"so R* <= {rank}; smaller ranks were not all tried")
    exact = not message
    weights, factors, _, _ = probe.best[rank]
    u, v, w = factors
    sweeps = 0
    if exact and probe.curve[rank] > tol:
        polished = _als(probe.op, probe.norm_x2, u, v, w * weights, max_iter=_POLISH_SWEEPS,
                        tol=max(tol, _POLISH_TOL), target=None, meter=probe.meter)
        if polished[2] <= probe.curve[rank]:
            weights, factors, sweeps = polished[0], polished[1], polished[3]
    err = _exact_error(x, weights, factors)
    cp = CPResult(weights, factors, err, sweeps)
    curve = sorted(probe.curve.items())
    curve = [(r, err if r == rank else e) for r, e in curve]
    return CPRankResult(rank, err, curve, weights, factors, probe.runs, float(epsilon), lo, r_sep, cp,
                        exact=exact, budget_exhausted=not exact, message=message, sweeps=probe.meter.sweeps,
                        warm_started=probe.warm_started)


def _gallop_up(probe: _RankProbe, fail: int, hi: int) -> tuple[int, int]:
    """(fail, ok) from a failed rank ``fail``: grow by 1, 2, 4, ... components, each time warm from the last
    failure plus the leading triples of its residual; the separable bound ``hi`` always succeeds from the
    structured start."""
    step = 1
    while True:
        cand = min(fail + step, hi)
        if probe.grown(fail, cand) or (cand == hi and probe.structured(cand)):
            return fail, cand
        if cand == hi:  # the structured start reaches epsilon at R_sep up to rounding
            hi += 1
        fail, step = cand, 2 * step


def _at_lower_bound(probe: _RankProbe, lo: int) -> bool:
    """The cold starts at the lower bound: the exact slab decomposition when T K <= N (short plans of many
    agents), the separable decomposition, then ALS from the structured start."""
    return probe.slabs(lo) or probe.separable(lo) or probe.structured(lo, screening=True)


def _bracket(probe: _RankProbe, lo: int, hi: int, warm: WarmStart | None) -> tuple[int, int]:
    """(fail, ok): a rank that failed (``lo - 1`` if none is known) and one that reaches epsilon.

    A warm start at the lower bound is tried first; everything after is the cold search's.
    """
    if warm is not None and warm.rank == lo and _usable(warm, probe.x.shape) and probe.warm(lo, warm):
        return lo - 1, lo
    if _at_lower_bound(probe, lo):
        return lo - 1, lo
    return _gallop_up(probe, lo, hi)


def _search(probe: _RankProbe, lo: int, hi: int, warm: WarmStart | None = None) -> int:
    """Smallest rank >= ``lo`` that reaches epsilon, given the separable bound ``hi``.

    After :func:`_bracket`, descend from the successful rank: drop 1, 2, 4, ... of the smallest-weight
    components of the current solution and re-run ALS warm, halving the step after a failure. A rank just
    below a success is also tried from seeded random starts before it is declared failed (so R* - 1 always
    gets the full set of starts); a success there continues the descent.
    """
    fail, hi = _bracket(probe, lo, hi, warm)
    step = 1
    while hi > lo:
        if step > 1 and hi - step <= fail:
            step = 1
        cand = hi - step
        if probe.deflated(hi, cand, screening=step > 1) or (step == 1 and probe.restarts(cand)):
            hi, step = cand, 2 * step
        elif step == 1:
            break
        else:
            fail, step = max(fail, cand), step // 2
    return hi


# ---------------------------------------------------------------- residual and conflict scores


def residual(tensor: np.ndarray, cp: CPResult | CPRankResult) -> np.ndarray:
    """Residual ``E = T - T_R`` (N, T, K) of a CP decomposition."""
    cp = cp.cp if isinstance(cp, CPRankResult) else cp
    return np.asarray(tensor, dtype=float) - cp_to_tensor(cp)


def residual_norms(res: np.ndarray) -> np.ndarray:
    """``rho(i, t) = ||E(i, t, :)||_2``, shape (N, T)."""
    return np.linalg.norm(res, axis=2)


def pair_scores_by_step(rho: np.ndarray, threshold: float, strict: bool = True):
    """Per step t, the pairs i < j whose ``CS = rho(i, t) rho(j, t)`` is above ``threshold`` (at least it when
    not ``strict``): yields ``(t, i, j, scores)`` with (i, j) in row-major order.

    Never builds the N x N x T array: at step t only agents with ``rho(i, t) * max_j rho(j, t)`` past the
    threshold can be in such a pair (the product is monotone), so the work is the square of their number.
    """
    passes = np.greater if strict else np.greater_equal
    for t in range(rho.shape[1]):
        column = rho[:, t]
        candidates = np.flatnonzero(passes(column * column.max(), threshold))
        if candidates.size < 2:
            continue
        sub = column[candidates]
        scores = sub[:, None] * sub[None, :]
        a, b = np.nonzero(np.triu(passes(scores, threshold), k=1))
        if a.size:
            yield t, candidates[a], candidates[b], scores[a, b]


def pair_scores_above(rho: np.ndarray, threshold: float, *, strict: bool = True):
    """Sparse conflict scores: arrays ``(i, j, t, score)`` of every pair i < j and step t with
    ``CS(i, j, t) = rho(i, t) rho(j, t)`` above ``threshold`` (or equal to it when not ``strict``), sorted by
    (t, i, j). Memory grows with the number of such entries, not with N^2 T."""
    parts = [(np.full(i.size, t), i, j, s) for t, i, j, s in pair_scores_by_step(np.asarray(rho, dtype=float), threshold,
                                                                          strict)]
    if not parts:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, empty, np.zeros(0)
    t, i, j, s = (np.concatenate(p) for p in zip(*parts))
    return i, j, t, s


def residual_detections(rho: np.ndarray, tau: float = 0.15) -> list[tuple[int, int, int]]:
    """Residual conflicts ``(i, j, t)`` with ``i < j`` and ``CS(i, j, t) = rho(i, t) rho(j, t) > tau``, sorted
    by (t, i, j).

    ``t`` is the tensor index (0-based); the paper's timestep is ``t + 1``.
    """
    i, j, t, _ = pair_scores_above(rho, tau)
    return list(zip(i.tolist(), j.tolist(), t.tolist()))


def coordination_complexity(rank: int, n_agents: int) -> float:
    """``CC = (R* - N) / N`` (paper section 4.1)."""
    return (rank - n_agents) / n_agents


# ---------------------------------------------------------------- Tucker / HOSVD


@dataclass(frozen=True)
class PhaseSegment:
    """A maximal run of timesteps (tensor indices ``start..end`` inclusive) with the same dominant phase."""

    phase: int
    start: int
    end: int


@dataclass(frozen=True)
class TuckerResult:
    """Tucker decomposition ``T ~ G x_1 U x_2 V x_3 W`` by HOSVD, with derived structure.

    ``error_bound`` is ``sum_n sum_{j > r_n} sigma_j^(n)^2``, an upper bound on ``||T - T_hat||_F^2``
    (absolute, squared). ``roles[p]`` lists the agents whose row of U has its largest |entry| in column p;
    ``phases`` are the contiguous runs of ``argmax_q |V(t, q)|``; ``phase_boundaries`` are the start indices
    of every phase segment but the first; ``action_types[s]`` lists the action names whose row of W peaks in
    column s. Empty groups are kept as empty lists, so group index = factor column.
    """

    core: np.ndarray
    factors: tuple[np.ndarray, np.ndarray, np.ndarray]
    ranks: tuple[int, int, int]
    relative_error: float
    squared_error: float
    error_bound: float
    singular_values: tuple[np.ndarray, np.ndarray, np.ndarray]
    roles: list[list[int]]
    phases: list[PhaseSegment]
    phase_boundaries: list[int]
    action_types: list[list[str]]


def _unfold(x: np.ndarray, mode: int) -> np.ndarray:
    return np.moveaxis(x, mode, 0).reshape(x.shape[mode], -1)


def _left_singular(a: np.ndarray, r: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``r`` leading left singular vectors of ``a`` and all its ``min(a.shape)`` singular values, largest
    first. A short wide ``a`` (the unfoldings of plan tensors: N x TK, T x NK, K x NT) goes through the
    eigendecomposition of ``a a^T``, several times faster than its SVD (0.12 against 0.83 s for the three
    unfoldings of 400 agents x 406 steps; eigenvalues a rounding error below zero count as zero); a tall one,
    cheap either way, through the SVD."""
    if a.shape[0] > a.shape[1]:
        left, sigma, _ = np.linalg.svd(a, full_matrices=False)
        return left[:, :r], sigma
    values, vectors = np.linalg.eigh(a @ a.T)
    order = np.argsort(values, kind="stable")[::-1]
    return vectors[:, order[:r]], np.sqrt(np.clip(values[order], 0.0, None))


def _mode_products(x: np.ndarray, matrices) -> np.ndarray:
    """``x x_1 A x_2 B x_3 C`` (each mode-n product multiplies mode n by a matrix), by matrix products."""
    for mode, m in enumerate(matrices):
        x = np.moveaxis(np.tensordot(m, x, axes=(1, mode)), 0, mode)
    return x


def _fix_signs(u: np.ndarray) -> np.ndarray:
    """Flip each column so that its largest-|.| entry (first one on ties) is positive."""
    idx = np.argmax(np.abs(u), axis=0)
    signs = np.sign(u[idx, np.arange(u.shape[1])])
    return u * np.where(signs == 0, 1.0, signs)


def _groups_by_argmax(factor: np.ndarray) -> list[list[int]]:
    best = np.argmax(np.abs(factor), axis=1)
    return [[int(i) for i in np.flatnonzero(best == c)] for c in range(factor.shape[1])]


def _segments(labels: np.ndarray) -> list[PhaseSegment]:
    cuts = np.flatnonzero(labels[1:] != labels[:-1]) + 1
    starts = np.concatenate(([0], cuts))
    ends = np.concatenate((cuts - 1, [len(labels) - 1]))
    return [PhaseSegment(int(labels[s]), int(s), int(e)) for s, e in zip(starts, ends)]


def default_tucker_ranks(shape: tuple[int, int, int]) -> tuple[int, int, int]:
    """``(min(N, 3), min(T, 4), min(K, 3))``, each also capped by the number of columns of its unfolding."""
    n, horizon, k = shape
    return (min(n, 3, horizon * k), min(horizon, 4, n * k), min(k, 3, n * horizon))


def tucker_rank_problem(ranks, shape: tuple[int, int, int] | None = None) -> str | None:
    """What is wrong with Tucker ranks (P, Q, S) for a tensor of ``shape`` (N, T, K), or None when they fit.

    Each rank is a positive integer; with a shape, ``r_n <= min(I_n, prod_{m != n} I_m)`` (the rank of the
    mode-n unfolding). Without a shape only positivity is checked.
    """
    if ranks is None:
        return None
    if len(ranks) != 3 or any(int(r) != r or r < 1 for r in ranks):
        return f"tucker_ranks must be three positive integers, got {tuple(ranks)}"
    if shape is None:
        return None
    total = int(np.prod(shape))
    for rank, dim, mode in zip(ranks, shape, ("agents", "timesteps", "actions")):
        limit = min(dim, total // dim) if dim else 0
        if rank > limit:
            return (f"tucker_ranks {tuple(ranks)}: the {mode} rank {rank} exceeds {limit}, the most a tensor of "
                    f"shape {tuple(shape)} allows")
    return None


def tucker_hosvd(
    tensor: np.ndarray,
    ranks: tuple[int, int, int] | None = None,
    *,
    action_names: tuple[str, ...] = ACTIONS,
) -> TuckerResult:
    r"""Truncated higher-order SVD (paper section 4.3).

    For each mode n the factor is the leading ``r_n`` left singular vectors of the unfolding
    ``T_(n)``; the core is ``G = T x_1 U^T x_2 V^T x_3 W^T``. The reconstruction satisfies

    .. math:: \|\mathcal{T} - \hat{\mathcal{T}}\|_F^2 \le \sum_n \sum_{j > r_n} (\sigma_j^{(n)})^2.

    Signs are fixed (largest-|.| entry of every factor column positive), so the output is deterministic.

    Parameters
    ----------
    tensor : ndarray, shape (N, T, K)
    ranks : (P, Q, S), optional
        Defaults to ``(min(N, 3), min(T, 4), min(K, 3))``, each also capped by the number of columns of its
        unfolding (e.g. S <= N T for a one-step plan). Each must be in ``[1, min(I_n, prod_{m != n} I_m)]``.
    action_names : names of the action mode for ``action_types`` (indices as text when K differs).
    """
    x = np.asarray(tensor, dtype=float)
    if x.ndim != 3:
        raise ValueError(f"tensor must be 3-way, got shape {x.shape}")
    if ranks is None:
        ranks = default_tucker_ranks(x.shape)
    problem = tucker_rank_problem(ranks, x.shape)
    if problem:
        raise ValueError(problem)
    ranks = tuple(int(r) for r in ranks)
    factors, sigmas, bound = [], [], 0.0
    for mode, r in enumerate(ranks):
        left, sig = _left_singular(_unfold(x, mode), r)
        factors.append(_fix_signs(left))
        sigmas.append(sig)
        bound += float(np.sum(sig[r:] ** 2))
    u, v, w = factors
    core = _mode_products(x, (u.T, v.T, w.T))
    approx = _mode_products(core, (u, v, w))
    sq = float(np.sum((x - approx) ** 2))
    k = x.shape[2]
    names = action_names if len(action_names) == k else tuple(str(i) for i in range(k))
    phases = _segments(np.argmax(np.abs(v), axis=1))
    return TuckerResult(
        core=core,
        factors=(u, v, w),
        ranks=ranks,
        relative_error=float(np.sqrt(sq) / np.linalg.norm(x)),
        squared_error=sq,
        error_bound=bound,
        singular_values=tuple(sigmas),
        roles=_groups_by_argmax(u),
        phases=phases,
        phase_boundaries=[p.start for p in phases[1:]],
        action_types=[[names[i] for i in g] for g in _groups_by_argmax(w)],
    )


# ---------------------------------------------------------------- occupancy encoding


def cell_indices(positions: np.ndarray, width: int, height: int) -> np.ndarray:
    """Cell index ``c = y * width + x`` of every agent at every time, shape (N, T+1)."""
    p = np.asarray(positions)
    if p.ndim != 3 or p.shape[2] != 2:
        raise ValueError(f"positions must have shape (N, T+1, 2), got {p.shape}")
    x, y = p[..., 0].astype(np.int64), p[..., 1].astype(np.int64)
    if x.min() < 0 or y.min() < 0 or x.max() >= width or y.max() >= height:
        raise ValueError(f"positions must lie inside the {width}x{height} grid")
    return y * width + x


def occupancy_matrix(positions: np.ndarray, width: int, height: int) -> scipy.sparse.csr_matrix:
    """Occupancy tensor ``O(i, t, c) = 1[pos_i(t) = c]`` as a sparse ((T+1) * N) x cells matrix.

    Row ``t * N + i``; the dense N x (T+1) x cells array is never built.
    """
    cells = cell_indices(positions, width, height)
    n, steps = cells.shape
    rows = np.arange(steps * n)
    return scipy.sparse.csr_matrix(
        (np.ones(steps * n), (rows, cells.T.ravel())), shape=(steps * n, width * height)
    )


def occupancy_vertex_conflicts(positions: np.ndarray, width: int, height: int) -> list[tuple[int, int, int]]:
    r"""Vertex conflicts as the nonzeros of the occupancy contraction (DESIGN section 5).

    .. math:: C(i, j, t) = \sum_c O(i, t, c) \, O(j, t, c), \qquad i < j,

    computed as one sparse product: :func:`occupancy_matrix` with each row's cell moved to the column block
    of its time (``t * cells + c``) is block diagonal in t, so its Gram matrix holds exactly ``C(i, j, t)``
    at (``t N + i``, ``t N + j``). Time ``t`` runs over positions ``0..T``. Only nonzeros are stored: O(N T)
    for O and O(N T + conflicts) for the product. Returns ``(i, j, t)`` sorted by (t, i, j), one per pair and
    time (two agents in one cell meet once).
    """
    occupancy = occupancy_matrix(positions, width, height)
    n = np.asarray(positions).shape[0]
    rows = occupancy.shape[0]
    row_of_entry = np.repeat(np.arange(rows), np.diff(occupancy.indptr))
    cells = width * height
    by_time = scipy.sparse.csr_matrix(
        (occupancy.data, (row_of_entry, occupancy.indices + (row_of_entry // n) * cells)),
        shape=(rows, (rows // n) * cells),
    )
    contraction = scipy.sparse.triu(by_time @ by_time.T, k=1).tocoo()
    t, i, j = contraction.row // n, contraction.row % n, contraction.col % n
    order = np.lexsort((j, i, t))
    return [(int(a), int(b), int(c)) for a, b, c in zip(i[order], j[order], t[order])]
