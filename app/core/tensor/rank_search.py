"""The CP rank search: the smallest R whose relative error is at most epsilon (R*), within a budget, warm-started
from an earlier search (paper section 4.2). Any faster search than the paper's linear one must give the same R*:
``err(R*) <= eps`` and ``err(R*-1) > eps`` are checked.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from app.core.tensor.cp import (
    _PATIENCE,
    _SCREENING_PATIENCE,
    CPResult,
    SearchBudget,
    _als,
    _BudgetExhausted,
    _exact_error,
    _Meter,
    _operator,
    _random_init,
    _reconstruct,
    _rng,
    _separable_factors,
    _slice_svds,
    _structured_init,
    _svd_init,
    _Triples,
)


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
            raise ValueError(
                f"a warm start of rank {self.rank} needs that many weights and factor columns, got {sorted(columns)}"
            )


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
    sig2 = triples.sigma**2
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
        result = _als(
            self.op,
            self.norm_x2,
            *start,
            max_iter=self.max_iter,
            tol=self.tol,
            target=self.eps,
            patience=patience,
            meter=self.meter,
        )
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
        result = _als(
            self.op,
            self.norm_x2,
            u,
            v,
            w * warm.weights,
            max_iter=self.max_iter,
            tol=self.tol,
            target=self.eps,
            meter=self.meter,
        )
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
    probe = _RankProbe(
        x, epsilon=epsilon, random_state=random_state, n_restarts=n_restarts, max_iter=max_iter, tol=tol, budget=budget
    )
    r_sep = _first_within(probe.separable_errors, epsilon)
    hi = max(lo, r_sep)
    message = ""
    try:
        rank = _smallest_rank(probe, lo, hi, warm_start)
    except _BudgetExhausted:
        rank = probe.smallest_reached()
        if rank is None:
            probe.separable(hi)
            rank = hi
        message = (
            f"the rank search used up its budget ({budget.describe()}): rank {rank} reaches epsilon, "
            f"so R* <= {rank}; smaller ranks were not all tried"
        )
    exact = not message
    weights, factors, _, _ = probe.best[rank]
    u, v, w = factors
    sweeps = 0
    if exact and probe.curve[rank] > tol:
        polished = _als(
            probe.op,
            probe.norm_x2,
            u,
            v,
            w * weights,
            max_iter=_POLISH_SWEEPS,
            tol=max(tol, _POLISH_TOL),
            target=None,
            meter=probe.meter,
        )
        if polished[2] <= probe.curve[rank]:
            weights, factors, sweeps = polished[0], polished[1], polished[3]
    err = _exact_error(x, weights, factors)
    cp = CPResult(weights, factors, err, sweeps)
    curve = sorted(probe.curve.items())
    curve = [(r, err if r == rank else e) for r, e in curve]
    return CPRankResult(
        rank,
        err,
        curve,
        weights,
        factors,
        probe.runs,
        float(epsilon),
        lo,
        r_sep,
        cp,
        exact=exact,
        budget_exhausted=not exact,
        message=message,
        sweeps=probe.meter.sweeps,
        warm_started=probe.warm_started,
    )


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


def _smallest_rank(probe: _RankProbe, lo: int, hi: int, warm: WarmStart | None = None) -> int:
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
