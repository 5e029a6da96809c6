"""The occupancy encoding (ours, not the paper's): O(i, t, c) = 1 where agent i is in cell c at time t. Vertex
conflicts are exactly the nonzeros of the pairwise mode-1 contraction sum_c O(i,t,c) O(j,t,c), computed as
one sparse matrix product.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
import scipy.sparse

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
    return scipy.sparse.csr_matrix((np.ones(steps * n), (rows, cells.T.ravel())), shape=(steps * n, width * height))


def occupancy_vertex_conflicts(positions: np.ndarray, width: int, height: int) -> list[tuple[int, int, int]]:
    r"""Vertex conflicts as the nonzeros of the occupancy contraction (docs/domain.md, Conflicts).

    .. math:: C(i, j, t) = \sum_c O(i, t, c) \, O(j, t, c), \qquad i < j,

    computed as one sparse product: :func:`occupancy_matrix` with each row's cell moved to the column block
    of its time (``t * cells + c``, then numbered among the columns used) is block diagonal in t, so its Gram
    matrix holds exactly ``C(i, j, t)`` at (``t N + i``, ``t N + j``). Time ``t`` runs over positions ``0..T``.
    Only nonzeros are stored: O(N T)
    for O and O(N T + conflicts) for the product. Returns ``(i, j, t)`` sorted by (t, i, j), one per pair and
    time (two agents in one cell meet once).
    """
    occupancy = occupancy_matrix(positions, width, height)
    n = np.asarray(positions).shape[0]
    rows = occupancy.shape[0]
    row_of_entry = np.repeat(np.arange(rows), np.diff(occupancy.indptr))
    # only the (t, c) columns some agent occupies: (T+1) x cells of them would not fit on the largest maps
    used, column = np.unique(occupancy.indices + (row_of_entry // n) * (width * height), return_inverse=True)
    by_time = scipy.sparse.csr_matrix((occupancy.data, (row_of_entry, column)), shape=(rows, used.size))
    contraction = scipy.sparse.triu(by_time @ by_time.T, k=1).tocoo()
    t, i, j = contraction.row // n, contraction.row % n, contraction.col % n
    order = np.lexsort((j, i, t))
    return [(int(a), int(b), int(c)) for a, b, c in zip(i[order], j[order], t[order])]
