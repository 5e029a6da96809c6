"""Tucker decomposition by HOSVD (paper section 4.4): agents x roles, timesteps x phases, actions x types, the
core, the reconstruction error and its bound, and the groups, phase segments and clusters derived from them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.core.domain import ACTIONS
from app.core.models import tucker_rank_problem
from app.core.tensor.encoding import _unfold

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


_SVD_MAX_COLUMNS = 1000  # a tall unfolding wider than this goes through a^T a (10,000 x 3500: minutes by the SVD)


def _left_singular(a: np.ndarray, r: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``r`` leading left singular vectors of ``a`` and all its ``min(a.shape)`` singular values, largest
    first. A short wide ``a`` (the unfoldings of plan tensors: N x TK, T x NK, K x NT) goes through the
    eigendecomposition of ``a a^T``, several times faster than its SVD (0.12 against 0.83 s for the three
    unfoldings of 400 agents x 406 steps; eigenvalues a rounding error below zero count as zero); a tall one
    (many agents, N > TK) through that of ``a^T a``, its left vectors ``a v / sigma`` (the SVD of a 10,000 x
    1,400 unfolding took minutes), unless a leading singular value is zero, then through the SVD."""
    if a.shape[0] > a.shape[1]:
        values, vectors = np.linalg.eigh(a.T @ a)
        order = np.argsort(values, kind="stable")[::-1]
        sigma = np.sqrt(np.clip(values[order], 0.0, None))
        if sigma[r - 1] > 1e-9 * max(sigma[0], 1.0):
            return (a @ vectors[:, order[:r]]) / sigma[:r], sigma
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
    return [PhaseSegment(int(labels[s]), int(s), int(e)) for s, e in zip(starts, ends, strict=True)]


def default_tucker_ranks(shape: tuple[int, int, int]) -> tuple[int, int, int]:
    """``(min(N, 3), min(T, 4), min(K, 3))``, each also capped by the number of columns of its unfolding."""
    n, horizon, k = shape
    return (min(n, 3, horizon * k), min(horizon, 4, n * k), min(k, 3, n * horizon))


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
    ranks = (int(ranks[0]), int(ranks[1]), int(ranks[2]))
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
        singular_values=(sigmas[0], sigmas[1], sigmas[2]),
        roles=_groups_by_argmax(u),
        phases=phases,
        phase_boundaries=[p.start for p in phases[1:]],
        action_types=[[names[i] for i in g] for g in _groups_by_argmax(w)],
    )
