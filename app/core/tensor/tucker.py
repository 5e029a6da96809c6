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


# ---------------------------------------------------------------- Tucker of a large soft tensor

# Above this many agent-steps the soft tensor is not made: its HOSVD goes through the tensor's structure (below).
# At 10,000 agents and T = 958 the dense route's Gram matrix of the agent unfolding (6706 x 6706 from 10,000 x
# 6706) alone takes minutes, and the tensor half a gigabyte; at 1000 agents and T = 129, 0.5 s against 0.11 s.
LARGE_TUCKER_STEPS = 100_000
_OVERSAMPLE = 10  # extra columns of the randomized range finder
_POWER_STEPS = 4  # its power iterations: the leading singular values of plan unfoldings are well separated


def soft_tucker(
    actions: np.ndarray,
    gamma: float,
    ranks: tuple[int, int, int] | None = None,
    *,
    seed: int = 0,
    action_names: tuple[str, ...] = ACTIONS,
) -> TuckerResult:
    r""":func:`tucker_hosvd` of the soft tensor of ``actions`` (N, T), without making it when it is large.

    Up to :data:`LARGE_TUCKER_STEPS` agent-steps this is ``tucker_hosvd(soft_tensor(actions, gamma), ranks)``.
    Above, the soft tensor is ``low + (gamma - low) H`` with ``H`` one-hot (``N T`` nonzeros), so every unfolding
    times a matrix costs a sparse product: each factor is found by a seeded randomized range finder (Halko et
    al. 2011) with power iterations, the core by contracting ``H``'s nonzeros, and the squared error is
    ``||T||^2 - ||G||^2`` (orthonormal factors). ``singular_values`` then holds the leading ``r_n + 10`` values
    of each unfolding (estimates from below), and the bound ``||T||^2 - sum_{j <= r_n} sigma_j^2`` per mode,
    which is then at least the true bound: still an upper bound on the squared error.
    """
    from scipy.sparse import csr_matrix

    from app.core.tensor.encoding import K_ACTIONS, soft_tensor

    a = np.asarray(actions, dtype=np.int64)
    n, horizon = a.shape
    if n * horizon <= LARGE_TUCKER_STEPS:
        return tucker_hosvd(soft_tensor(a, gamma), ranks, action_names=action_names)
    k = K_ACTIONS
    shape = (n, horizon, k)
    ranks = default_tucker_ranks(shape) if ranks is None else ranks
    problem = tucker_rank_problem(ranks, shape)
    if problem:
        raise ValueError(problem)
    ranks = (int(ranks[0]), int(ranks[1]), int(ranks[2]))
    low = (1.0 - gamma) / (k - 1)
    high = gamma - low
    i, t = np.divmod(np.arange(n * horizon), horizon)
    kk = a.ravel()
    ones = np.ones(n * horizon)
    # the agent and timestep unfoldings' one-hot parts (the action unfolding's Gram matrix is made directly)
    unfoldings = [
        csr_matrix((ones, (i, t * k + kk)), shape=(n, horizon * k)),
        csr_matrix((ones, (t, i * k + kk)), shape=(horizon, n * k)),
    ]
    norm_sq = n * horizon * (gamma**2 + (k - 1) * low**2)
    rng = np.random.default_rng(seed)
    factors, sigmas, bound = [], [], 0.0
    for mode, r in enumerate(ranks):
        if mode == 2:  # K rows: the Gram matrix exactly, from the actions' counts
            counts = np.bincount(kk, minlength=k).astype(float)
            gram = n * horizon * low**2 + low * high * (counts[:, None] + counts[None, :]) + high**2 * np.diag(counts)
            values, vectors = np.linalg.eigh(gram)
            order = np.argsort(values, kind="stable")[::-1]
            left, sig = vectors[:, order[:r]], np.sqrt(np.clip(values[order], 0.0, None))
        else:
            left, sig = _randomized_left(unfoldings[mode], low, high, r, rng)
        factors.append(_fix_signs(left))
        sigmas.append(sig)
        bound += max(0.0, norm_sq - float(np.sum(sig[:r] ** 2)))
    u, v, w = factors
    # G = low (U^T 1) o (V^T 1) o (W^T 1) + high sum_{i,t} U[i] o V[t] o W[a_it]
    core = low * np.einsum("p,q,s->pqs", u.sum(axis=0), v.sum(axis=0), w.sum(axis=0))
    for s in range(ranks[2]):
        core[:, :, s] += high * (u.T @ (w[a, s] @ v))
    sq = max(0.0, norm_sq - float(np.sum(core**2)))
    names = action_names if len(action_names) == k else tuple(str(j) for j in range(k))
    phases = _segments(np.argmax(np.abs(v), axis=1))
    return TuckerResult(
        core=core,
        factors=(u, v, w),
        ranks=ranks,
        relative_error=float(np.sqrt(sq / norm_sq)),
        squared_error=sq,
        error_bound=bound,
        singular_values=(sigmas[0], sigmas[1], sigmas[2]),
        roles=_groups_by_argmax(u),
        phases=phases,
        phase_boundaries=[p.start for p in phases[1:]],
        action_types=[[names[j] for j in g] for g in _groups_by_argmax(w)],
    )


def _randomized_left(h, low: float, high: float, r: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The ``r`` leading left singular vectors of ``A = low J + high h`` (``J`` all ones, ``h`` sparse) and its
    leading singular values, by a randomized range finder with power iterations, products through ``h`` only."""
    m, cols = h.shape
    width = min(r + _OVERSAMPLE, m, cols)

    def times(x: np.ndarray) -> np.ndarray:  # A x
        return low * np.broadcast_to(x.sum(axis=0), (m, x.shape[1])) + high * (h @ x)

    def transposed_times(y: np.ndarray) -> np.ndarray:  # A^T y
        return low * np.broadcast_to(y.sum(axis=0), (cols, y.shape[1])) + high * (h.T @ y)

    q, _ = np.linalg.qr(times(rng.standard_normal((cols, width))))
    for _ in range(_POWER_STEPS):
        z, _ = np.linalg.qr(transposed_times(q))
        q, _ = np.linalg.qr(times(z))
    left, sigma, _ = np.linalg.svd(transposed_times(q).T, full_matrices=False)
    return (q @ left)[:, :r], sigma
