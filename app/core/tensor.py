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

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
import scipy.sparse
from scipy.linalg.lapack import dposv as _posv

from .domain import ACTIONS

K_ACTIONS = len(ACTIONS)

__all__ = [
    "CPResult",
    "CPRankResult",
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
    "conflict_scores",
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
    indicator of action k. Cost O(N T R) per mode instead of O(N T K R).
    """

    def __init__(self, actions: np.ndarray, low: float, high: float, k: int):
        n, horizon = actions.shape
        self.n, self.t, self.k = n, horizon, k
        self.low, self.scale = low, high - low
        ones = np.ones(n * horizon)
        rows_i = (actions * n + np.arange(n)[:, None]).ravel()
        rows_t = (actions * horizon + np.arange(horizon)[None, :]).ravel()
        cols_t = np.tile(np.arange(horizon), n)
        cols_i = np.repeat(np.arange(n), horizon)
        self.hs = scipy.sparse.csr_matrix((ones, (rows_i, cols_t)), shape=(k * n, horizon))
        self.ht = scipy.sparse.csr_matrix((ones, (rows_t, cols_i)), shape=(k * horizon, n))

    def m1(self, v, w):
        y = (self.hs @ v).reshape(self.k, self.n, -1)
        return self.low * (v.sum(0) * w.sum(0)) + self.scale * np.einsum("kir,kr->ir", y, w)

    def m2(self, u, w):
        y = (self.ht @ u).reshape(self.k, self.t, -1)
        return self.low * (u.sum(0) * w.sum(0)) + self.scale * np.einsum("ktr,kr->tr", y, w)

    def m3(self, u, v):
        y = (self.hs @ v).reshape(self.k, self.n, -1)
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
    u, v, w = cp.factors
    return np.einsum("r,ir,tr,kr->itk", cp.weights, u, v, w)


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
         patience: tuple[int, int] = _PATIENCE):
    """ALS from (u, v, w). Returns (weights, (U, V, W), relative error, sweeps).

    Stops after ``max_iter`` sweeps, when the relative error falls by less than ``tol`` in a sweep, or, with a
    ``target``, once the error reaches it or cannot reach it at its current pace (:func:`_hopeless` with
    ``patience`` = (window, warmup)).
    """
    # No per-sweep normalisation: each factor is the least-squares solution given the other two, so the
    # column scales cannot drift (u scales as 1 / (|v| |w|), and v and w come back to their own scale).
    norm_x = np.sqrt(norm_x2)
    v = _unit_columns(v)
    gv, gw = v.T @ v, w.T @ w
    history = [np.inf]
    it = 0
    for it in range(1, max_iter + 1):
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
    u, v, w = factors
    approx = np.einsum("r,ir,tr,kr->itk", weights, u, v, w)
    return float(np.linalg.norm(x - approx) / np.linalg.norm(x))


def _slice_svds(x: np.ndarray) -> list[tuple[int, float, np.ndarray, np.ndarray]]:
    """All (agent, sigma, left, right) singular triples of the agent slices ``T(i, :, :)``, largest first."""
    triples = []
    for i in range(x.shape[0]):
        left, sig, right = np.linalg.svd(x[i], full_matrices=False)
        triples.extend((i, float(s), left[:, j], right[j]) for j, s in enumerate(sig))
    triples.sort(key=lambda tr: (-tr[1], tr[0]))
    return triples


_INIT_NOISE = 1e-2


def _structured_init(x: np.ndarray, rank: int, triples, rng: np.random.Generator):
    """Agent-separable start: the best rank-``rank`` approximation among sums of per-agent SVD terms.

    Component r is ``e_i o sigma u o v`` for the r-th largest singular triple over all agent slices, plus a
    1% seeded perturbation; ranks beyond the number of triples get small random columns.
    """
    n, horizon, k = x.shape
    u = np.zeros((n, rank))
    v = np.zeros((horizon, rank))
    w = np.zeros((k, rank))
    for r, (i, s, left, right) in enumerate(triples[:rank]):
        u[i, r] = 1.0
        v[:, r] = s * left
        w[:, r] = right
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
class CPRankResult:
    """Outcome of :func:`cp_rank_search`.

    ``rank_curve`` lists every ``(R, error)`` actually evaluated, sorted by R; the error of an R is the best
    over its ALS runs. ``separable_bound`` is the rank at which the agent-separable SVD start alone already
    reaches ``epsilon`` (an upper bound on ``rank`` when it is >= the lower bound N).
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
    sig2 = np.array(sorted((s * s for _, s, _, _ in _slice_svds(x)), reverse=True))
    tail = np.append(np.cumsum(sig2[::-1])[::-1], 0.0)  # tail[R] = sum of the dropped sigma^2
    errors = np.sqrt(tail / float(np.sum(x * x)))
    hits = np.flatnonzero(errors <= epsilon)
    return int(hits[0]) if hits.size else len(sig2), errors.tolist()


class _RankProbe:
    """Runs ALS at given ranks and keeps, per rank, the best run and its error (the rank curve)."""

    def __init__(self, x, *, epsilon, random_state, n_restarts, max_iter, tol):
        self.x = x
        self.op = _operator(x)
        self.norm_x2 = float(np.sum(x * x))
        self.triples = _slice_svds(x)
        self.eps, self.seed = epsilon, random_state
        self.n_restarts, self.max_iter, self.tol = n_restarts, max_iter, tol
        self.curve: dict[int, float] = {}
        self.best: dict[int, tuple] = {}
        self.runs = 0

    def run(self, rank: int, start, screening: bool = False) -> bool:
        """One ALS run at ``rank`` from ``start``; True when it reaches epsilon. A ``screening`` run gives up
        sooner (:data:`_SCREENING_PATIENCE`)."""
        self.runs += 1
        patience = _SCREENING_PATIENCE if screening else _PATIENCE
        result = _als(self.op, self.norm_x2, *start, max_iter=self.max_iter, tol=self.tol, target=self.eps,
                      patience=patience)
        if rank not in self.curve or result[2] < self.curve[rank]:
            self.curve[rank] = result[2]
            self.best[rank] = result
        return result[2] <= self.eps

    def structured(self, rank: int, screening: bool = False) -> bool:
        start = _structured_init(self.x, rank, self.triples, _rng(self.seed, rank, 0))
        return self.run(rank, start, screening)

    def deflated(self, source: int, rank: int, screening: bool = False) -> bool:
        """Warm start at ``rank`` from the best run at ``source`` minus its smallest-weight components."""
        weights, (u, v, w), _, _ = self.best[source]
        keep = np.sort(np.argsort(-weights, kind="stable")[:rank])
        return self.run(rank, (u[:, keep], v[:, keep], w[:, keep] * weights[keep]), screening)

    def grown(self, source: int, rank: int) -> bool:
        """Warm start at ``rank`` from the best run at ``source`` plus the leading agent-slice singular
        triples of its residual (the structured start of what it leaves unexplained)."""
        weights, (u, v, w), _, _ = self.best[source]
        w = w * weights
        res = self.x - np.einsum("ir,tr,kr->itk", u, v, w)
        extra = _structured_init(res, rank - source, _slice_svds(res), _rng(self.seed, rank, source))
        return self.run(rank, tuple(np.hstack((a, b)) for a, b in zip((u, v, w), extra)), screening=True)

    def restarts(self, rank: int) -> bool:
        """Up to ``n_restarts`` more starts at ``rank`` until one reaches epsilon: the HOSVD start, then seeded
        random ones."""
        for restart in range(1, self.n_restarts + 1):
            rng = _rng(self.seed, rank, restart)
            start = _svd_init(self.x, rank, rng) if restart == 1 else _random_init(self.x.shape, rank, rng)
            if self.run(rank, start):
                return True
        return False


_POLISH_SWEEPS = 20  # the decomposition kept at R* is refined by up to this many more sweeps


def cp_rank_search(
    tensor: np.ndarray,
    *,
    epsilon: float = 0.1,
    random_state: int = 0,
    n_restarts: int = 2,
    max_iter: int = 200,
    tol: float = 1e-7,
    lower_bound: int | None = None,
) -> CPRankResult:
    r"""Minimal CP rank within relative error ``epsilon`` (paper section 4.1).

    .. math:: R^* = \min\{R \ge N : \|\mathcal{T} - [\![\Lambda; U, V, W]\!]\|_F / \|\mathcal{T}\|_F \le \varepsilon\}

    The paper increments R from N (the number of agents) upward, so R* is never below N: the search keeps
    that lower bound (``lower_bound`` defaults to N; pass 1 for the plain minimal rank). Instead of the linear
    scan it gallops: up from N by 1, 2, 4, ... components (warm starts that add the residual's leading
    agent-slice singular triples) until a rank reaches epsilon, capped by the agent-separable bound ``R_sep``
    (:func:`separable_rank_bound`, reached by the structured start), then down again by deflation (drop the
    smallest-weight components and re-run warm). The answer is verified, not assumed monotone:
    ``err(R*) <= epsilon`` and, unless ``R*`` is the lower bound, ``err(R* - 1) > epsilon`` are both evaluated
    and appear in ``rank_curve``.

    ``err(R)`` in ``rank_curve`` is the best error of the ALS runs made at R: warm starts (grown or
    deflated), the structured start (at N and at ``R_sep``) and, for the rank just below a success,
    ``n_restarts`` more starts (the HOSVD start of tensorly's ``init="svd"``, then seeded random ones; stopped
    once one reaches epsilon). Each run stops after ``max_iter`` sweeps, when its error falls by less than
    ``tol`` in a sweep, once it reaches epsilon, or when at its recent pace it cannot reach epsilon within
    ``max_iter``. Runs that only look for the bracket (growing from N, and descent steps of more than one
    rank) judge that pace sooner; every rank the answer rests on (R* - 1) is judged with full patience
    and all its starts. ALS is a local method, so R* is the smallest rank at which some run reached epsilon:
    an upper bound on the mathematical minimum, checked by an exact reconstruction. The decomposition kept
    at R* is refined from its best run by up to 20 more sweeps.

    Parameters
    ----------
    tensor : ndarray, shape (N, T, K)
    epsilon : float
        Relative Frobenius error threshold, in (0, 1).
    random_state : int
        Seed; the same tensor and seed give bit-identical results.
    n_restarts : int
        Further starts at the rank just below a success (the HOSVD start, then seeded random ones).
    max_iter, tol : ALS stopping rules.
    lower_bound : int, optional
        Smallest rank considered; defaults to N as in the paper.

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
    r_sep, _ = separable_rank_bound(x, epsilon)
    probe = _RankProbe(x, epsilon=epsilon, random_state=random_state, n_restarts=n_restarts,
                       max_iter=max_iter, tol=tol)
    rank = _search(probe, lo, max(lo, r_sep))
    weights, factors, _, _ = probe.best[rank]
    u, v, w = factors
    polished = _als(probe.op, probe.norm_x2, u, v, w * weights, max_iter=_POLISH_SWEEPS, tol=tol, target=None)
    sweeps = 0
    if polished[2] <= probe.curve[rank]:
        weights, factors, sweeps = polished[0], polished[1], polished[3]
    err = _exact_error(x, weights, factors)
    cp = CPResult(weights, factors, err, sweeps)
    curve = sorted(probe.curve.items())
    curve = [(r, err if r == rank else e) for r, e in curve]
    return CPRankResult(rank, err, curve, weights, factors, probe.runs, float(epsilon), lo, r_sep, cp)


def _bracket(probe: _RankProbe, lo: int, hi: int) -> tuple[int, int]:
    """(fail, ok): a rank that failed (``lo - 1`` if ``lo`` succeeds) and one that reaches epsilon.

    Grows from ``lo`` by 1, 2, 4, ... components, each time warm from the last failure plus the leading
    triples of its residual; the separable bound ``hi`` always succeeds from the structured start.
    """
    if probe.structured(lo, screening=True):
        return lo - 1, lo
    fail, step = lo, 1
    while True:
        cand = min(fail + step, hi)
        if probe.grown(fail, cand) or (cand == hi and probe.structured(cand)):
            return fail, cand
        if cand == hi:  # the structured start reaches epsilon at R_sep up to rounding
            hi += 1
        fail, step = cand, 2 * step


def _search(probe: _RankProbe, lo: int, hi: int) -> int:
    """Smallest rank >= ``lo`` that reaches epsilon, given the separable bound ``hi``.

    After :func:`_bracket`, descend from the successful rank: drop 1, 2, 4, ... of the smallest-weight
    components of the current solution and re-run ALS warm, halving the step after a failure. A rank just
    below a success is also tried from seeded random starts before it is declared failed (so R* - 1 always
    gets the full set of starts); a success there continues the descent.
    """
    fail, hi = _bracket(probe, lo, hi)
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


def conflict_scores(rho: np.ndarray) -> np.ndarray:
    """``CS(i, j, t) = rho(i, t) rho(j, t)``, shape (N, N, T); only ``i < j`` is meaningful."""
    return rho[:, None, :] * rho[None, :, :]


def residual_detections(cs: np.ndarray, tau: float = 0.15) -> list[tuple[int, int, int]]:
    """Residual conflicts ``(i, j, t)`` with ``i < j`` and ``CS(i, j, t) > tau``, sorted by (t, i, j).

    ``t`` is the tensor index (0-based); the paper's timestep is ``t + 1``.
    """
    n = cs.shape[0]
    upper = np.triu(np.ones((n, n), dtype=bool), k=1)[:, :, None]
    i, j, t = np.nonzero((cs > tau) & upper)
    order = np.lexsort((j, i, t))
    return [(int(i[o]), int(j[o]), int(t[o])) for o in order]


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
        left, sig, _ = np.linalg.svd(_unfold(x, mode), full_matrices=False)
        factors.append(_fix_signs(left[:, :r]))
        sigmas.append(sig)
        bound += float(np.sum(sig[r:] ** 2))
    u, v, w = factors
    core = np.einsum("itk,ip,tq,ks->pqs", x, u, v, w)
    approx = np.einsum("pqs,ip,tq,ks->itk", core, u, v, w)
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
