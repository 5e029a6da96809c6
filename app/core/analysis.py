"""One call that scores a joint plan: tensor algebra (paper) plus exact ground truth (simulator).

Timesteps: everywhere in :class:`Analysis`, timestep ``t`` (1..T) is the t-th action of a plan, the one
that moves an agent from ``pos(t-1)`` to ``pos(t)``; it is the paper's timestep and column ``t - 1`` of the
``rho`` array and of every conflict-score series. Exact vertex conflicts at ``t`` are collisions at
``pos(t)``, so they line up with the residual detector's ``t``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.stats

from .domain import Instance, JointPlan, parse_instance, parse_joint_plan
from .models import (ActionType, Analysis, AnalysisParams, CPFactors, DetectorMetrics, PairScores, Phase, RankPoint,
                     ResidualConflict, Role, Success, TensorParams, TuckerSummary)
from .simulate import SimulationResult, simulate
from .tensor import (
    coordination_complexity,
    conflict_scores,
    cp_rank_search,
    occupancy_vertex_conflicts,
    residual,
    residual_detections,
    residual_norms,
    soft_tensor,
    tucker_hosvd,
)

__all__ = ["Analysis", "DetectorMetrics", "analyze", "detector_metrics", "precision_recall", "roc_auc"]


# ---------------------------------------------------------------- detector scoring


def roc_auc(scores: np.ndarray, labels: np.ndarray) -> float | None:
    """Area under the ROC curve (the Mann-Whitney U statistic over n_pos n_neg, ties count one half);
    None without both classes."""
    s = np.asarray(scores, dtype=float).ravel()
    y = np.asarray(labels, dtype=bool).ravel()
    if y.all() or not y.any():
        return None
    u = scipy.stats.mannwhitneyu(s[y], s[~y], alternative="two-sided", method="asymptotic").statistic
    return float(u / (y.sum() * (~y).sum()))


def precision_recall(true_positives: int, detected: int, actual: int) -> tuple[float | None, float | None]:
    """Precision ``tp / detected`` (None when nothing was detected) and recall ``tp / actual`` (None when
    nothing is actual)."""
    return (true_positives / detected if detected else None, true_positives / actual if actual else None)


def detector_metrics(
    detected: set[tuple[int, int, int]],
    actual: set[tuple[int, int, int]],
    cs: np.ndarray,
    vertex: set[tuple[int, int, int]],
) -> DetectorMetrics:
    """Precision, recall and F1 of ``detected`` against ``actual``, and the ROC AUC of CS.

    Parameters
    ----------
    detected, actual : sets of (i, j, t) with i < j and t a 1-based timestep. Matching is on (pair, t).
    cs : ndarray (N, N, T), ``cs[i, j, t - 1]`` is the score of pair (i, j) at timestep t.
    vertex : the exact vertex conflicts (i, j, t); the AUC ranks CS over every pair i < j and t = 1..T
        against these labels.

    ``precision`` is None when nothing was detected, ``recall`` when nothing is actual, ``f1`` when either
    is None (0 when both are 0).
    """
    tp = len(detected & actual)
    precision, recall = precision_recall(tp, len(detected), len(actual))
    if precision is None or recall is None:
        f1 = None
    else:
        f1 = 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)
    n, _, horizon = cs.shape
    i_idx, j_idx = np.triu_indices(n, k=1)
    labels = np.zeros((len(i_idx), horizon), dtype=bool)
    pair_row = {(int(i), int(j)): r for r, (i, j) in enumerate(zip(i_idx, j_idx))}
    for i, j, t in vertex:
        if 1 <= t <= horizon:
            labels[pair_row[(i, j)], t - 1] = True
    auc = roc_auc(cs[i_idx, j_idx, :], labels) if len(i_idx) else None
    return DetectorMetrics(true_positives=tp, detected=len(detected), actual=len(actual),
                           precision=precision, recall=recall, f1=f1, roc_auc=auc)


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


def _exact_part(instance: Instance, plan: JointPlan, cs: np.ndarray, detected: set) -> dict[str, Any]:
    sim: SimulationResult = simulate(instance, plan)
    index = {aid: k for k, aid in enumerate(plan.agent_ids)}

    def key(c) -> tuple[int, int, int]:
        i, j = sorted((index[c.agents[0]], index[c.agents[1]]))
        return (i, j, c.action_timestep)

    vertex = {key(c) for c in sim.conflicts if c.kind == "vertex"}
    actual = {key(c) for c in sim.conflicts}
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
        detector=detector_metrics(detected, actual, cs, vertex),
    )


def analyze(
    plans: JointPlan | dict | list,
    instance: Instance | dict | None = None,
    *,
    params: AnalysisParams | None = None,
    **overrides: Any,
) -> Analysis:
    """Analyse a joint plan: CC, CP rank curve and factors, residual scores, Tucker structure, and with an
    instance the exact conflicts, success, costs, occupancy check and the residual detector's scores.

    Parameters
    ----------
    plans : a :class:`JointPlan`, or JSON-like plans (a mapping by agent id or a list of action lists),
        parsed with ``parse_joint_plan(plans, instance)`` (with an instance, short plans are padded).
    instance : an :class:`Instance` or its JSON; optional.
    params : the :class:`~app.core.models.AnalysisParams` (gamma, epsilon, tau, seed, tucker_ranks; their
        meaning and bounds are documented there); default: their defaults.
    overrides : single parameters by name (``gamma=0.7``), applied over ``params`` and validated with them;
        equal inputs and seed give identical output.

    Returns
    -------
    Analysis
        ``conflict_scores`` lists every pair i < j (agent order) with its CS series over t = 1..T
        (``CS = rho_i rho_j``, so it is also derivable from ``rho``). ``residual_conflicts`` are the
        (pair, t) with ``CS > tau``.

        ``detector`` matches residual conflicts to exact ones on (unordered pair, timestep). Truth is every
        exact conflict: a vertex conflict at time t counts at timestep t; a swap between t and t+1 counts at
        timestep t+1 (the action that makes it). ``roc_auc`` ranks CS over all pairs and timesteps against the
        exact *vertex* conflicts only, the paper's collision definition; None when undefined (no vertex
        conflict, or no negative).

        Without an instance, ``conflicts`` through ``detector`` are all None.
    """
    params = AnalysisParams(**{**(params.model_dump() if params else {}), **overrides})
    if isinstance(instance, dict):
        instance = parse_instance(instance)
    plan = parse_joint_plan(plans, instance)
    actions = plan.action_indices()
    n, horizon = actions.shape
    ids = list(plan.agent_ids)

    x = soft_tensor(actions, params.gamma)
    search = cp_rank_search(x, epsilon=params.epsilon, random_state=params.seed)
    rho = residual_norms(residual(x, search.cp))
    cs = conflict_scores(rho)
    detected = {(i, j, t + 1) for i, j, t in residual_detections(cs, params.tau)}
    tucker = tucker_hosvd(x, params.tucker_ranks)
    u, v, w = search.factors

    exact = _exact_part(instance, plan, cs, detected) if instance is not None else {}
    return Analysis(
        cc=coordination_complexity(search.rank, n),
        cp_rank=search.rank,
        relative_error=search.relative_error,
        rank_curve=[RankPoint(rank=r, error=e) for r, e in search.rank_curve],
        n_agents=n,
        horizon=horizon,
        params=TensorParams(**params.model_dump(exclude={"tucker_ranks"})),
        cp=CPFactors(weights=search.weights.tolist(), U=u.tolist(), V=v.tolist(), W=w.tolist()),
        rho=rho.tolist(),
        conflict_scores=[PairScores(agents=(ids[i], ids[j]), scores=cs[i, j].tolist())
                         for i in range(n) for j in range(i + 1, n)],
        residual_conflicts=[ResidualConflict(agents=(ids[i], ids[j]), t=t, score=float(cs[i, j, t - 1]))
                            for i, j, t in sorted(detected, key=lambda d: (d[2], d[0], d[1]))],
        tucker=_tucker_summary(tucker, ids),
        padded=dict(plan.padded),
        agent_ids=ids,
        actions=[list(row) for row in plan.actions],
        **exact,
    )
