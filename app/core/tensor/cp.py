"""CP decomposition by alternating least squares (paper section 4.2), with the MTTKRP operators it runs on
(dense BLAS for small tensors, a one-hot operator for large ones) and the budget of sweeps or seconds it spends.

Everything random takes a seed; the same input with the same seed gives bit-identical output.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse
from scipy.linalg.lapack import dposv as _posv

from app.core.tensor.encoding import _unfold, hard_tensor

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


def _als(
    op,
    norm_x2: float,
    u,
    v,
    w,
    *,
    max_iter: int,
    tol: float,
    target: float | None,
    patience: tuple[int, int] = _PATIENCE,
    meter: _Meter | None = None,
):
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
    return _Triples(
        agent[order], flat[order], left.transpose(0, 2, 1).reshape(n * m, -1)[order], right.reshape(n * m, -1)[order]
    )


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
        n, horizon, k = x.shape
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
            [f"{self.seconds:g} s"] if self.seconds is not None else []
        )
        return " or ".join(parts) or "unlimited"


class _Meter:
    """Hands out ALS sweeps until the budget is spent."""

    def __init__(self, budget: SearchBudget | None):
        self.budget = budget
        self.sweeps = 0
        self.exhausted = False
        self.deadline = None if budget is None or budget.seconds is None else budget.clock() + budget.seconds

    def take(self) -> bool:
        if self.exhausted:
            return False
        b = self.budget
        if b is not None and (
            (b.max_sweeps is not None and self.sweeps >= b.max_sweeps)
            or (self.deadline is not None and b.clock() >= self.deadline)
        ):
            self.exhausted = True
            return False
        self.sweeps += 1
        return True


class _BudgetExhausted(Exception):
    """Raised inside the search once its budget is spent; the search then returns its best bound."""
