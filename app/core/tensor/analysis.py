"""One call that scores a joint plan: tensor algebra (paper) plus exact ground truth (simulator).

Timesteps: everywhere in :class:`Analysis`, timestep ``t`` (1..T) is the t-th action of a plan, the one
that moves an agent from ``pos(t-1)`` to ``pos(t)``; it is the paper's timestep and column ``t - 1`` of the
``rho`` array and of every conflict-score series. Exact vertex conflicts at ``t`` are collisions at
``pos(t)``, so they line up with the residual detector's ``t``.
"""

from __future__ import annotations

import gc
from contextlib import contextmanager
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from app.core.domain import Instance, JointPlan, parse_instance, parse_joint_plan
from app.core.models import (
    MAX_RESIDUAL_DETECTIONS,
    MAX_SCORED_PAIRS,
    ActionType,
    Analysis,
    AnalysisParams,
    CPFactors,
    DetectorMetrics,
    PairScores,
    Phase,
    RankPoint,
    ResidualConflict,
    Role,
    Success,
    TuckerSummary,
)
from app.core.simulate import SimulationResult, action_indices, simulate
from app.core.tensor.cp import SearchBudget
from app.core.tensor.encoding import soft_tensor
from app.core.tensor.occupancy import occupancy_vertex_conflicts
from app.core.tensor.rank_search import WarmStart, cp_rank_search
from app.core.tensor.scores import (
    coordination_complexity,
    pair_scores_above,
    pair_scores_by_step,
    residual,
    residual_norms,
)
from app.core.tensor.tucker import soft_tucker, tucker_hosvd

__all__ = [
    "Analysis",
    "DetectorMetrics",
    "SearchBudget",
    "WarmStart",
    "analyze",
    "analyze_with_warm_start",
    "detector_metrics",
    "pooled_pair_auc",
    "precision_recall",
    "roc_auc",
    "warm_start_from",
]

RHO_DECIMALS = 6  # rho is given to 6 decimals (absolute error <= 5e-7; its entries are at most about 1)


def warm_start_from(analysis: Analysis) -> WarmStart:
    """An analysis's CP decomposition as the warm start of the next analysis of the same agents."""
    rank = analysis.cp_rank
    cp = analysis.cp
    if rank is None or cp is None:
        raise ValueError("an analysis without its CP rank and factors (detail=full) gives no warm start")
    u, v, w = (np.asarray(f, dtype=float).reshape(-1, rank) for f in (cp.U, cp.V, cp.W))
    return WarmStart(rank, np.asarray(cp.weights, dtype=float), (u, v, w))


# ---------------------------------------------------------------- detector scoring


def roc_auc(scores: np.ndarray, labels: np.ndarray) -> float | None:
    """Area under the ROC curve (the Mann-Whitney U statistic over n_pos n_neg, ties count one half);
    None without both classes."""
    s = np.asarray(scores, dtype=float).ravel()
    y = np.asarray(labels, dtype=bool).ravel()
    if y.all() or not y.any():
        return None
    negatives = np.sort(s[~y])
    positives = s[y]
    below = np.searchsorted(negatives, positives, side="left")
    equal = np.searchsorted(negatives, positives, side="right") - below
    return float(np.sum(below + 0.5 * equal) / (positives.size * negatives.size))


def precision_recall(true_positives: int, detected: int, actual: int) -> tuple[float | None, float | None]:
    """Precision ``tp / detected`` (None when nothing was detected) and recall ``tp / actual`` (None when
    nothing is actual)."""
    return (true_positives / detected if detected else None, true_positives / actual if actual else None)


AUC_EXACT_ENTRIES = 4_000_000  # pooled (pair, step) entries up to which the ROC AUC is exact
# beyond: the negatives it is estimated against; the sampling error is at most 1 / sqrt(4 AUC_SAMPLE), about 0.001
# (the variance of a mean of values in [0, 1]), for a fifth of the time and memory of a million
AUC_SAMPLE = 200_000


def pooled_pair_auc(
    rho: np.ndarray,
    positives: set[tuple[int, int, int]],
    *,
    seed: int = 0,
    exact_limit: int = AUC_EXACT_ENTRIES,
    sample: int = AUC_SAMPLE,
) -> tuple[float | None, bool]:
    """ROC AUC of ``CS(i, j, t) = rho(i, t) rho(j, t)`` over every pair i < j and tensor step t, with the
    ``positives`` (i, j, t) as one class and every other (pair, t) as the other; None without both.
    Returns ``(auc, exact)``.

    Up to ``exact_limit`` entries (N(N-1)/2 x T) it equals :func:`roc_auc` on the dense scores, without
    building them: every entry below the lowest positive score ranks below all positives, so only the
    entries at or above it are enumerated, step by step (:func:`~app.core.tensor.scores.pair_scores_by_step`); each
    step's are sorted and every positive is located among them. Beyond, the positives are ranked against
    ``sample`` (pair, step) entries drawn uniformly with ``seed`` (positives among them left out), and
    ``exact`` is False.
    """
    rho = np.asarray(rho, dtype=float)
    n, steps = rho.shape
    total = n * (n - 1) // 2 * steps
    n_pos = len(positives)
    n_neg = total - n_pos
    if n_pos == 0 or n_neg <= 0:
        return None, True
    i, j, t = (np.array(c) for c in zip(*sorted(positives)))
    pos = rho[i, t] * rho[j, t]
    if total > exact_limit:
        return _sampled_auc(rho, (i, j, t), pos, seed, sample), False
    # for each positive: the entries below it and equal to it; entries below the lowest positive are below all
    below, equal, counted = np.zeros(n_pos), np.zeros(n_pos), 0
    for _, _, _, scores in pair_scores_by_step(rho, float(pos.min()), strict=False):
        scores.sort()
        left = np.searchsorted(scores, pos, side="left")
        below += left
        equal += np.searchsorted(scores, pos, side="right") - left
        counted += scores.size
    pooled = float(np.sum(below + 0.5 * equal)) + n_pos * (total - counted)
    # the positives are among the entries: compared with each other they account for n_pos^2 / 2
    return float((pooled - n_pos * n_pos / 2.0) / (n_pos * n_neg)), True


def _sampled_auc(rho: np.ndarray, positives, pos_scores: np.ndarray, seed: int, sample: int) -> float | None:
    n, steps = rho.shape
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), n, steps]))
    a = rng.integers(0, n, sample)
    b = rng.integers(0, n - 1, sample)
    b += b >= a  # a uniform pair a != b
    t = rng.integers(0, steps, sample)
    first, second = np.minimum(a, b), np.maximum(a, b)
    i, j, tp = positives
    negative = ~np.isin((first * n + second) * steps + t, (i * n + j) * steps + tp)
    neg_scores = rho[a[negative], t[negative]] * rho[b[negative], t[negative]]
    labels = np.concatenate((np.ones(pos_scores.size, dtype=bool), np.zeros(neg_scores.size, dtype=bool)))
    return roc_auc(np.concatenate((pos_scores, neg_scores)), labels)


def detector_metrics(
    detected: set[tuple[int, int, int]],
    actual: set[tuple[int, int, int]],
    rho: np.ndarray,
    vertex: set[tuple[int, int, int]],
    *,
    seed: int = 0,
) -> DetectorMetrics:
    """Precision, recall and F1 of ``detected`` against ``actual``, and the ROC AUC of CS.

    Parameters
    ----------
    detected, actual : sets of (i, j, t) with i < j and t a 1-based timestep. Matching is on (pair, t).
    rho : ndarray (N, T), ``rho[i, t - 1]`` is the residual norm of agent i at timestep t; the score of pair
        (i, j) at t is ``CS = rho[i, t - 1] * rho[j, t - 1]``.
    vertex : the exact vertex conflicts (i, j, t); the AUC ranks CS over every pair i < j and t = 1..T
        against these labels (:func:`pooled_pair_auc`; with many agents estimated on a sample drawn with
        ``seed``, and ``roc_auc_exact`` is then False).

    ``precision`` is None when nothing was detected, ``recall`` when nothing is actual, ``f1`` when either
    is None (0 when both are 0).
    """
    tp = len(detected & actual)
    precision, recall = precision_recall(tp, len(detected), len(actual))
    if precision is None or recall is None:
        f1 = None
    else:
        f1 = 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)
    horizon = rho.shape[1]
    labels = {(i, j, t - 1) for i, j, t in vertex if 1 <= t <= horizon}
    auc, exact = pooled_pair_auc(rho, labels, seed=seed)
    return DetectorMetrics(
        true_positives=tp,
        detected=len(detected),
        actual=len(actual),
        precision=precision,
        recall=recall,
        f1=f1,
        roc_auc=auc,
        roc_auc_exact=exact,
    )


# ---------------------------------------------------------------- analyze


def _tucker_summary(tucker, agent_ids: list[str]) -> TuckerSummary:
    u, v, w = tucker.factors
    return TuckerSummary(
        core=tucker.core.tolist(),
        U=u.tolist(),
        V=v.tolist(),
        W=w.tolist(),
        ranks=tucker.ranks,
        relative_error=tucker.relative_error,
        squared_error=tucker.squared_error,
        error_bound=tucker.error_bound,
        singular_values=[s.tolist() for s in tucker.singular_values],
        roles=[Role(role=p, agents=[agent_ids[i] for i in g]) for p, g in enumerate(tucker.roles)],
        phases=[Phase(phase=p.phase, start=p.start + 1, end=p.end + 1) for p in tucker.phases],
        phase_boundaries=[b + 1 for b in tucker.phase_boundaries],
        action_types=[ActionType(type=s, actions=g) for s, g in enumerate(tucker.action_types)],
    )


def _exact_part(
    instance: Instance, plan: JointPlan, rho: np.ndarray | None, detected: set, seed: int
) -> dict[str, Any]:
    """The simulator's part of an analysis; ``rho`` None: no residual detector to score (``detector`` None)."""
    sim: SimulationResult = simulate(instance, plan)
    index = {aid: k for k, aid in enumerate(plan.agent_ids)}

    def key(c) -> tuple[int, int, int]:
        i, j = sorted((index[c.agents[0]], index[c.agents[1]]))
        return (i, j, c.action_timestep)

    metrics = None
    if rho is not None:  # the residual detector's precision and recall against the exact conflicts
        vertex = {key(c) for c in sim.conflicts if c.kind == "vertex"}
        actual = {key(c) for c in sim.conflicts}
        metrics = detector_metrics(detected, actual, rho, vertex, seed=seed)
    grid = instance.grid
    occupancy = occupancy_vertex_conflicts(sim.positions, grid.width, grid.height)
    return dict(
        conflicts=list(sim.conflicts),
        vertex_conflicts=sim.vertex_conflicts,
        swap_conflicts=sim.swap_conflicts,
        success=Success(joint=sim.success, agents=dict(sim.agent_success)),
        conflict_free=sim.conflict_free,
        invalid_actions=list(sim.invalid_actions),
        sum_of_costs=sim.sum_of_costs,
        makespan=sim.makespan,
        positions=sim.positions.tolist(),
        occupancy_vertex_conflicts=len(occupancy),
        detector=metrics,
    )


def _listed_detections(detections, ids: list[str]) -> list[ResidualConflict]:
    """The ``MAX_RESIDUAL_DETECTIONS`` highest-scoring (pair, timestep) detections (the earlier first among
    equal scores), in the order of all of them: by timestep, then pair."""
    i, j, t, s = detections
    kept = np.arange(i.size)
    if i.size > MAX_RESIDUAL_DETECTIONS:
        kept = np.sort(np.lexsort((kept, -s))[:MAX_RESIDUAL_DETECTIONS])
    return [
        ResidualConflict(agents=(ids[a], ids[b]), t=step + 1, score=score)
        for a, b, step, score in zip(i[kept].tolist(), j[kept].tolist(), t[kept].tolist(), s[kept].tolist())
    ]


def _scored_pairs(detections, ids: list[str]) -> tuple[list[PairScores], int]:
    """The pairs with a detection, highest peak CS first (then in agent order), at most ``MAX_SCORED_PAIRS``,
    and how many more there are."""
    i, j, t, s = detections
    if not i.size:
        return [], 0
    pair = i * len(ids) + j
    order = np.lexsort((t, -s, pair))  # by pair, its highest score first, the earliest timestep first
    first = np.r_[True, pair[order][1:] != pair[order][:-1]]
    peaks = order[first]
    above = np.diff(np.r_[np.flatnonzero(first), order.size])
    kept = np.lexsort((pair[peaks], -s[peaks]))[:MAX_SCORED_PAIRS]
    scored = [
        PairScores(
            agents=(ids[i[peaks[k]]], ids[j[peaks[k]]]),
            peak=float(s[peaks[k]]),
            t=int(t[peaks[k]]) + 1,
            above=int(above[k]),
        )
        for k in kept.tolist()
    ]
    return scored, len(peaks) - len(scored)


def analyze(
    plans: JointPlan | dict | list,
    instance: Instance | dict | None = None,
    *,
    params: AnalysisParams | None = None,
    warm_start: WarmStart | None = None,
    budget: SearchBudget | None = None,
    cp_factors: bool = True,
    skip_cp: str | None = None,
    **overrides: Any,
) -> Analysis:
    """Analyse a joint plan: CC, CP rank curve and factors, residual scores, Tucker structure, and with an
    instance the exact conflicts, success, costs, occupancy check and the residual detector's scores.

    Parameters
    ----------
    plans : a :class:`JointPlan`, or JSON-like plans (a mapping by agent id or a list of action lists),
        parsed with ``parse_joint_plan(plans, instance)`` (with an instance, short plans are padded).
    instance : an :class:`Instance` or its JSON; optional.
    params : the :class:`~app.core.models.AnalysisParams` (gamma, epsilon, tau, seed, tucker_ranks,
        rank_time_limit; their meaning and bounds are documented there); default: their defaults.
    overrides : single parameters by name (``gamma=0.7``), applied over ``params`` and validated with them;
        equal inputs, seed and warm start give identical output (unless the time budget stops the rank
        search, which ``budget_exhausted`` says).
    warm_start : where the rank search of a similar plan of the same agents ended (the previous loop
        iteration's, :func:`warm_start_from`); the search starts there (see
        :func:`~app.core.tensor.rank_search.cp_rank_search`).
    budget : limit of the rank search; default ``SearchBudget(seconds=params.rank_time_limit)`` (10 s). When
        it runs out, ``cp_rank`` is the best upper bound found, ``cp_rank_exact`` is False, ``budget_exhausted``
        True and ``cp_rank_message`` says what is known; the analysis still completes.
    cp_factors : False leaves ``cp`` None: the factors (N x R* numbers, R* >= N) are not even written out.
    skip_cp : why the CP rank search is left out (None: it runs). When given, ``cp_search`` is ``skipped``,
        ``cc``, ``cp_rank`` and ``relative_error`` are None, ``cp_rank_message`` is this reason, ``rho``,
        ``rank_curve`` and the residual detections are empty and ``detector`` is None; the Tucker structure
        and, with an instance, the exact part are computed as always.

    Returns
    -------
    Analysis
        ``conflict_scores`` lists the pairs i < j with ``CS > tau`` at some timestep, highest peak first (then
        in agent order), at most ``MAX_SCORED_PAIRS`` of them (``conflict_scores_omitted`` counts the rest):
        each with its peak, the timestep of the peak and the number of timesteps above tau. Any pair's whole
        series is ``CS = rho_i rho_j``, from ``rho`` (rounded to ``RHO_DECIMALS`` decimals; the scores, the
        detections and the detector's metrics are computed from the rounded values). ``residual_conflicts``
        are the (pair, t) with ``CS > tau``, at most ``MAX_RESIDUAL_DETECTIONS`` of them (the highest scores;
        ``residual_conflicts_omitted`` counts the rest; the detector's metrics count them all).

        ``detector`` matches residual conflicts to exact ones on (unordered pair, timestep). Truth is every
        exact conflict: a vertex conflict at time t counts at timestep t; a swap between t and t+1 counts at
        timestep t+1 (the action that makes it). ``roc_auc`` ranks CS over all pairs and timesteps against the
        exact *vertex* conflicts only, the paper's collision definition; None when undefined (no vertex
        conflict, or no negative).

        Without an instance, ``conflicts`` through ``detector`` are all None.
    """
    return _analysis_and_end(plans, instance, params, warm_start, budget, cp_factors, overrides, skip_cp)[0]


def analyze_with_warm_start(
    plans: JointPlan | dict | list,
    instance: Instance | dict | None = None,
    *,
    params: AnalysisParams | None = None,
    warm_start: WarmStart | None = None,
    budget: SearchBudget | None = None,
    cp_factors: bool = True,
    skip_cp: str | None = None,
    **overrides: Any,
) -> tuple[Analysis, WarmStart | None]:
    """:func:`analyze` (the same arguments), and where its rank search ended: the warm start of the next
    analysis of a similar plan of the same agents (the next loop iteration's), whether or not ``cp`` is
    written out; with ``skip_cp``, the ``warm_start`` given."""
    return _analysis_and_end(plans, instance, params, warm_start, budget, cp_factors, overrides, skip_cp)


def _analysis_and_end(
    plans,
    instance,
    params: AnalysisParams | None,
    warm_start: WarmStart | None,
    budget: SearchBudget | None,
    cp_factors: bool,
    overrides: dict,
    skip_cp: str | None = None,
) -> tuple[Analysis, WarmStart | None]:
    params = AnalysisParams(**{**(params.model_dump() if params else {}), **overrides})
    # One BLAS thread: the matrices here are small (at most a few hundred columns), where more threads only
    # add synchronisation, and on a busy machine OpenBLAS's spinning threads slow the analysis down.
    with threadpool_limits(limits=1, user_api="blas"), _collector_paused():
        if skip_cp is not None:
            return _analyze_without_cp(plans, instance, params, skip_cp), warm_start
        return _analyze(plans, instance, params, warm_start, budget, cp_factors)


@contextmanager
def _collector_paused():
    """No cyclic garbage collection while an analysis runs: its positions, plans and conflicts are hundreds of
    thousands of small lists and tuples that form no cycle, and the collections their allocation set off took
    half of the analysis of 1000 agents. The collector is enabled again after (when it was on)."""
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


def _analyze_without_cp(plans, instance, params: AnalysisParams, reason: str) -> Analysis:
    """The analysis without the CP rank search: Tucker structure and the exact part (``skip_cp`` of :func:`analyze`)."""
    if isinstance(instance, dict):
        instance = parse_instance(instance)
    plan = parse_joint_plan(plans, instance)
    actions = action_indices(plan)
    n, horizon = actions.shape
    ids = list(plan.agent_ids)
    tucker = soft_tucker(actions, params.gamma, params.tucker_ranks, seed=params.seed)
    exact = _exact_part(instance, plan, None, set(), params.seed) if instance is not None else {}
    # every part is made here with its type: no validation of the N x T positions and actions (at 10,000 agents
    # tens of millions of items, seconds to check)
    return Analysis.model_construct(
        cc=None,
        cp_rank=None,
        relative_error=None,
        rank_curve=[],
        cp_search="skipped",
        cp_rank_exact=False,
        cp_rank_message=reason,
        n_agents=n,
        horizon=horizon,
        params=params.tensor_params(),
        cp=None,
        rho=[],
        conflict_scores=[],
        residual_conflicts=[],
        tucker=_tucker_summary(tucker, ids),
        padded=dict(plan.padded),
        agent_ids=ids,
        actions=[list(row) for row in plan.actions],
        **exact,
    )


def _analyze(
    plans, instance, params: AnalysisParams, warm_start: WarmStart | None, budget: SearchBudget | None, cp_factors: bool
) -> tuple[Analysis, WarmStart]:
    if isinstance(instance, dict):
        instance = parse_instance(instance)
    plan = parse_joint_plan(plans, instance)
    actions = action_indices(plan)
    n, horizon = actions.shape
    ids = list(plan.agent_ids)

    x = soft_tensor(actions, params.gamma)
    search = cp_rank_search(
        x,
        epsilon=params.epsilon,
        random_state=params.seed,
        warm_start=warm_start,
        budget=budget or SearchBudget(seconds=params.rank_time_limit),
    )
    # to 6 decimals, and every score from those: any pair's series is exactly rho_i * rho_j of the document
    rho = np.round(residual_norms(residual(x, search.cp)), RHO_DECIMALS)
    above = pair_scores_above(rho, params.tau)
    i_det, j_det, t_det, s_det = above
    detected = {(i, j, t + 1) for i, j, t in zip(i_det.tolist(), j_det.tolist(), t_det.tolist())}
    tucker = tucker_hosvd(x, params.tucker_ranks)
    u, v, w = search.factors

    exact = _exact_part(instance, plan, rho, detected, params.seed) if instance is not None else {}
    scored, omitted = _scored_pairs(above, ids)
    cp = CPFactors(weights=search.weights.tolist(), U=u.tolist(), V=v.tolist(), W=w.tolist()) if cp_factors else None
    analysis = Analysis(
        cc=coordination_complexity(search.rank, n),
        cp_rank=search.rank,
        relative_error=search.relative_error,
        rank_curve=[RankPoint(rank=r, error=e) for r, e in search.rank_curve],
        cp_rank_exact=search.exact,
        budget_exhausted=search.budget_exhausted,
        cp_rank_message=search.message or None,
        warm_started=search.warm_started,
        n_agents=n,
        horizon=horizon,
        params=params.tensor_params(),
        cp=cp,
        rho=rho.tolist(),
        conflict_scores=scored,
        conflict_scores_omitted=omitted,
        residual_conflicts=_listed_detections(above, ids),
        residual_conflicts_omitted=max(0, i_det.size - MAX_RESIDUAL_DETECTIONS),
        tucker=_tucker_summary(tucker, ids),
        padded=dict(plan.padded),
        agent_ids=ids,
        actions=[list(row) for row in plan.actions],
        **exact,
    )
    return analysis, search.warm_start()
