"""The residual of a CP decomposition, its fibre norms rho, the paper's pairwise conflict score
CS(i, j, t) = rho(i, t) rho(j, t) and the coordination complexity CC = (R* - N) / N (paper sections 4.3, 4.5).
"""

from __future__ import annotations

import numpy as np

from app.core.tensor.cp import CPResult, cp_to_tensor
from app.core.tensor.rank_search import CPRankResult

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
    parts = [
        (np.full(i.size, t), i, j, s)
        for t, i, j, s in pair_scores_by_step(np.asarray(rho, dtype=float), threshold, strict)
    ]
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
