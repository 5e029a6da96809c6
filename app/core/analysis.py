"""One call that scores a joint plan: tensor algebra (paper) plus exact ground truth (simulator).

Timesteps: everywhere in :class:`Analysis`, timestep ``t`` (1..T) is the t-th action of a plan, the one
that moves an agent from ``pos(t-1)`` to ``pos(t)``; it is the paper's timestep and column ``t - 1`` of the
``rho`` array and of every conflict-score series. Exact vertex conflicts at ``t`` are collisions at
``pos(t)``, so they line up with the residual detector's ``t``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict

from .domain import Instance, JointPlan, parse_instance, parse_joint_plan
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

__all__ = ["Analysis", "DetectorMetrics", "analyze", "detector_metrics", "roc_auc"]


class RankPoint(BaseModel):
    rank: int
    error: float


class Params(BaseModel):
    gamma: float
    epsilon: float
    tau: float
    seed: int


class CPFactors(BaseModel):
    """CP factors with unit-norm columns: U agents x R, V timesteps x R, W actions x R."""

    weights: list[float]
    U: list[list[float]]
    V: list[list[float]]
    W: list[list[float]]


class PairScores(BaseModel):
    """``CS(i, j, t) = rho(i, t) rho(j, t)`` for one pair i < j, for t = 1..T."""

    agents: tuple[str, str]
    scores: list[float]


class ResidualConflict(BaseModel):
    agents: tuple[str, str]
    t: int
    score: float


class Role(BaseModel):
    role: int
    agents: list[str]


class Phase(BaseModel):
    """Timesteps ``start..end`` (inclusive, 1-based) whose dominant Tucker phase is ``phase``."""

    phase: int
    start: int
    end: int


class ActionType(BaseModel):
    type: int
    actions: list[str]


class TuckerSummary(BaseModel):
    core: list[list[list[float]]]
    U: list[list[float]]
    V: list[list[float]]
    W: list[list[float]]
    ranks: tuple[int, int, int]
    relative_error: float
    squared_error: float
    error_bound: float
    singular_values: list[list[float]]
    roles: list[Role]
    phases: list[Phase]
    phase_boundaries: list[int]
    action_types: list[ActionType]


class ExactConflict(BaseModel):
    kind: str
    agents: tuple[str, str]
    t: int
    cell: tuple[int, int]


class Success(BaseModel):
    joint: bool
    agents: dict[str, bool]


class DetectorMetrics(BaseModel):
    """The residual detector scored against the exact conflicts (see :func:`detector_metrics`)."""

    true_positives: int
    detected: int
    actual: int
    precision: float | None
    recall: float | None
    f1: float | None
    roc_auc: float | None


class InvalidStep(BaseModel):
    agent: str
    t: int
    action: str
    reason: str


class Analysis(BaseModel):
    """Everything :func:`analyze` computes. Keys that need the instance are ``None`` without one."""

    model_config = ConfigDict(frozen=True)

    cc: float
    cp_rank: int
    relative_error: float
    rank_curve: list[RankPoint]
    n_agents: int
    horizon: int
    params: Params
    cp: CPFactors
    rho: list[list[float]]
    conflict_scores: list[PairScores]
    residual_conflicts: list[ResidualConflict]
    tucker: TuckerSummary
    padded: dict[str, int]
    agent_ids: list[str]
    actions: list[list[str]]
    conflicts: list[ExactConflict] | None = None
    vertex_conflicts: int | None = None
    swap_conflicts: int | None = None
    success: Success | None = None
    conflict_free: bool | None = None
    invalid_actions: list[InvalidStep] | None = None
    sum_of_costs: int | None = None
    makespan: int | None = None
    positions: list[list[list[int]]] | None = None
    occupancy_vertex_conflicts: int | None = None
    detector: DetectorMetrics | None = None


# ---------------------------------------------------------------- detector scoring


def roc_auc(scores: np.ndarray, labels: np.ndarray) -> float | None:
    """Area under the ROC curve (Mann-Whitney, ties count one half); None without both classes."""
    s = np.asarray(scores, dtype=float).ravel()
    y = np.asarray(labels, dtype=bool).ravel()
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        return None
    order = np.argsort(s, kind="stable")
    ranks = np.empty(len(s))
    sorted_s = s[order]
    starts = np.flatnonzero(np.concatenate(([True], sorted_s[1:] != sorted_s[:-1])))
    ends = np.append(starts[1:], len(s))
    for a, b in zip(starts, ends):
        ranks[order[a:b]] = (a + b + 1) / 2.0  # average 1-based rank of the tie block
    return float((ranks[y].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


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
    precision = tp / len(detected) if detected else None
    recall = tp / len(actual) if actual else None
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
        return (i, j, c.t if c.kind == "vertex" else c.t + 1)

    vertex = {key(c) for c in sim.conflicts if c.kind == "vertex"}
    actual = {key(c) for c in sim.conflicts}
    grid = instance.grid
    occupancy = occupancy_vertex_conflicts(sim.positions_array(), grid.width, grid.height)
    return dict(
        conflicts=[ExactConflict(kind=c.kind, agents=c.agents, t=c.t, cell=c.cell) for c in sim.conflicts],
        vertex_conflicts=sim.vertex_conflicts,
        swap_conflicts=sim.swap_conflicts,
        success=Success(joint=sim.success, agents=dict(sim.agent_success)),
        conflict_free=sim.conflict_free,
        invalid_actions=[InvalidStep(**e.model_dump()) for e in sim.invalid_actions],
        sum_of_costs=sim.sum_of_costs,
        makespan=sim.makespan,
        positions=sim.positions_array().tolist(),
        occupancy_vertex_conflicts=len(occupancy),
        detector=detector_metrics(detected, actual, cs, vertex),
    )


def analyze(
    plans: JointPlan | dict | list,
    instance: Instance | dict | None = None,
    *,
    gamma: float = 0.8,
    epsilon: float = 0.1,
    tau: float = 0.15,
    seed: int = 0,
    tucker_ranks: tuple[int, int, int] | None = None,
) -> Analysis:
    """Analyse a joint plan: CC, CP rank curve and factors, residual scores, Tucker structure, and with an
    instance the exact conflicts, success, costs, occupancy check and the residual detector's scores.

    Parameters
    ----------
    plans : a :class:`JointPlan`, or JSON-like plans (a mapping by agent id or a list of action lists),
        parsed with ``parse_joint_plan(plans, instance)`` (with an instance, short plans are padded).
    instance : an :class:`Instance` or its JSON; optional.
    gamma : soft-tensor confidence, in (1/K, 1).
    epsilon : CP relative-error threshold for R*.
    tau : residual conflict threshold on ``CS``.
    seed : seed of the rank search; equal inputs and seed give identical output.
    tucker_ranks : (P, Q, S), default ``(min(N, 3), min(T, 4), min(K, 3))``.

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
    if isinstance(instance, dict):
        instance = parse_instance(instance)
    plan = parse_joint_plan(plans, instance)
    actions = plan.action_indices()
    n, horizon = actions.shape
    ids = list(plan.agent_ids)

    x = soft_tensor(actions, gamma)
    search = cp_rank_search(x, epsilon=epsilon, random_state=seed)
    rho = residual_norms(residual(x, search.cp))
    cs = conflict_scores(rho)
    detected = {(i, j, t + 1) for i, j, t in residual_detections(cs, tau)}
    tucker = tucker_hosvd(x, tucker_ranks)
    u, v, w = search.factors

    exact = _exact_part(instance, plan, cs, detected) if instance is not None else {}
    return Analysis(
        cc=coordination_complexity(search.rank, n),
        cp_rank=search.rank,
        relative_error=search.relative_error,
        rank_curve=[RankPoint(rank=r, error=e) for r, e in search.rank_curve],
        n_agents=n,
        horizon=horizon,
        params=Params(gamma=gamma, epsilon=epsilon, tau=tau, seed=seed),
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
