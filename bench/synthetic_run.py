"""A stored run of thousands of agents, built without solving: for the dashboard's benchmark and browser test.

The map is a warehouse (rows of 10 x 2 shelves between aisles, free margins), the agents start on distinct free
cells and walk seeded greedy steps towards a random cell, never into a cell that is occupied or wanted by
another agent, except for a few careless steps (the run's exact conflicts); each agent's goal is where it ends.
The analysis is the real one (the simulator's positions, conflicts and costs, the Tucker decomposition) except
for the CP part: a rank search at R >= N = 10,000 is far beyond what a fixture can afford, so ``rho`` is a seeded
stand-in (small everywhere, high for the agents of each conflict at its timestep) and the rank curve one point.
The rows are written through the repository, as a finished job's are.
"""

from __future__ import annotations

import numpy as np

from app.core.domain import ACTIONS, Instance, parse_instance, parse_joint_plan
from app.core.models import Analysis, IterationRecord, RankPoint, SolveConfig, SolveResult
from app.core.simulate import action_indices, simulate
from app.core.tensor.analysis import _exact_part, _listed_detections, _scored_pairs, _tucker_summary
from app.core.tensor.encoding import soft_tensor
from app.core.tensor.scores import coordination_complexity, pair_scores_above
from app.core.tensor.tucker import tucker_hosvd
from app.service.models import Job, JobStatus
from app.service.repository import Repository

# (dx, dy) of each action, in the order of ACTIONS (pick-up and put-down do not move)
_STEPS = {"move-N": (0, 1), "move-S": (0, -1), "move-E": (1, 0), "move-W": (-1, 0)}
_MOVES = [ACTIONS.index(a) for a in _STEPS]
_WAIT = ACTIONS.index("wait")


def warehouse_obstacles(width: int, height: int, margin: int = 8) -> list[list[int]]:
    """Shelves of 10 x 2 cells in rows, 2-cell aisles between them, ``margin`` free cells around."""
    cells = []
    for y in range(margin, height - margin - 1, 4):
        for x in range(margin, width - margin - 9, 12):
            cells += [[x + dx, y + dy] for dx in range(10) for dy in range(2)]
    return cells


def synthetic_walks(width: int, height: int, obstacles: list, agents: int, horizon: int, seed: int, careless: float):
    """Starts (N, 2) and actions (N, T) of seeded walks that keep clear of each other but for careless steps."""
    rng = np.random.default_rng(seed)
    free = np.ones((height, width), dtype=bool)
    for x, y in obstacles:
        free[y, x] = False
    cells = np.argwhere(free)[:, ::-1]  # (x, y)
    chosen = rng.choice(len(cells), size=agents + agents, replace=False)
    pos, target = cells[chosen[:agents]].copy(), cells[chosen[agents:]]
    deltas = np.array([_STEPS[ACTIONS[a]] for a in _MOVES])
    actions = np.full((agents, horizon), _WAIT, dtype=np.int64)
    for t in range(horizon):
        towards = np.where(
            np.abs(target[:, 0] - pos[:, 0]) >= np.abs(target[:, 1] - pos[:, 1]),
            np.where(target[:, 0] > pos[:, 0], 2, 3),
            np.where(target[:, 1] > pos[:, 1], 0, 1),
        )
        choice = np.where(rng.random(agents) < 0.75, towards, rng.integers(0, 4, agents))
        step = np.where((pos == target).all(axis=1)[:, None], 0, deltas[choice])
        nxt = pos + step
        inside = (nxt[:, 0] >= 0) & (nxt[:, 0] < width) & (nxt[:, 1] >= 0) & (nxt[:, 1] < height)
        nxt = np.where(inside[:, None], nxt, pos)
        occupied = np.zeros((height, width), dtype=bool)
        occupied[pos[:, 1], pos[:, 0]] = True
        moving = step.any(axis=1) & inside & free[nxt[:, 1], nxt[:, 0]]
        moving &= ~occupied[nxt[:, 1], nxt[:, 0]] | (rng.random(agents) < careless)
        keys = np.where(moving, nxt[:, 1] * width + nxt[:, 0], -1 - np.arange(agents))
        _, first = np.unique(keys, return_index=True)
        moving &= np.isin(np.arange(agents), first)  # one agent per wanted cell
        actions[moving, t] = np.array(_MOVES)[choice[moving]]
        pos = np.where(moving[:, None], nxt, pos)
    return cells[chosen[:agents]], actions, pos


def synthetic_instance_and_plans(
    agents: int, horizon: int, *, width: int = 256, height: int = 160, seed: int = 0, careless: float = 0.0005
) -> tuple[Instance, dict[str, list[str]]]:
    obstacles = warehouse_obstacles(width, height)
    starts, actions, ends = synthetic_walks(width, height, obstacles, agents, horizon, seed, careless)
    ids = [f"a{i}" for i in range(agents)]
    instance = parse_instance(
        {
            "name": f"warehouse-{width}-{height}-synthetic-{agents}",
            "grid": {"width": width, "height": height, "obstacles": obstacles},
            "horizon": horizon,
            "agents": [{"id": aid, "start": starts[i].tolist(), "goal": ends[i].tolist()} for i, aid in enumerate(ids)],
        }
    )
    return instance, {aid: [ACTIONS[a] for a in row] for aid, row in zip(ids, actions.tolist(), strict=True)}


def synthetic_analysis(instance: Instance, plans: dict[str, list[str]], config: SolveConfig, seed: int = 0) -> Analysis:
    """The analysis of the plans as :func:`app.core.tensor.analysis.analyze` makes it, with the stand-in CP part."""
    params = config.analysis_params()
    plan = parse_joint_plan(plans, instance)
    ids = list(plan.agent_ids)
    x = soft_tensor(action_indices(plan), params.gamma)
    n, horizon = x.shape[:2]
    rng = np.random.default_rng(seed)
    rho = np.round(rng.uniform(0.0, 0.25, (n, horizon)) ** 2, 6)
    index = {aid: i for i, aid in enumerate(ids)}
    for c in simulate(instance, plan).conflicts:
        for aid in c.agents:
            rho[index[aid], max(c.action_timestep, 1) - 1] = 0.5
    above = pair_scores_above(rho, params.tau)
    detected = {(i, j, t + 1) for i, j, t in zip(above[0].tolist(), above[1].tolist(), above[2].tolist(), strict=True)}
    exact = _exact_part(instance, plan, rho, detected, params.seed)
    scored, omitted = _scored_pairs(above, ids)
    rank = 3 * n
    return Analysis(
        cc=coordination_complexity(rank, n),
        cp_rank=rank,
        relative_error=0.0,
        rank_curve=[RankPoint(rank=rank, error=0.0)],
        cp_rank_exact=False,
        budget_exhausted=True,
        cp_rank_message=f"a synthetic run: R* <= {rank} stands in for a rank search",
        n_agents=n,
        horizon=horizon,
        params=params.tensor_params(),
        cp=None,
        rho=rho.tolist(),
        conflict_scores=scored,
        conflict_scores_omitted=omitted,
        residual_conflicts=_listed_detections(above, ids),
        residual_conflicts_omitted=max(0, above[0].size - 500),
        tucker=_tucker_summary(tucker_hosvd(x, params.tucker_ranks), ids),
        padded=dict(plan.padded),
        agent_ids=ids,
        actions=[list(row) for row in plan.actions],
        **exact,
    )


def one_iteration_result(
    instance: Instance, config: SolveConfig, plans: dict[str, list[str]], analysis: Analysis, **fields
) -> SolveResult:
    """A solve that stopped after its first iteration, unrepaired, with ``analysis`` as its own and the final one
    (``fields``: more of the result's fields, e.g. its planner calls or analysis status)."""
    calls = fields.pop("planner_calls", [])
    record = IterationRecord(
        index=1,
        analysis=analysis,
        detected=len(analysis.conflicts or []),
        planner_calls=calls,
        timings={},
        constraints=[],
        next_constraints=[],
    )
    return SolveResult(
        instance=instance.to_json(),
        config=config,
        final_plans=plans,
        converged=bool(analysis.conflict_free),
        repaired=False,
        best_iteration=1,
        final_analysis=analysis,
        repair=None,
        iterations=[record],
        **fields,
    )


def store_synthetic_run(repository: Repository, agents: int, horizon: int, *, seed: int = 0) -> str:
    """A succeeded job of ``agents`` agents with one iteration (its plans final), stored; its id."""
    instance, plans = synthetic_instance_and_plans(agents, horizon, seed=seed)
    config = SolveConfig(max_iterations=1, repair="none")
    analysis = synthetic_analysis(instance, plans, config, seed)
    job_id = f"synthetic-{agents}-{seed}"
    repository.add_job(
        Job(
            id=job_id,
            status=JobStatus.running.value,
            source="instance",
            instance_name=instance.name,
            n_agents=agents,
            max_iterations=1,
            instance=instance.to_json(),
            config=config.model_dump(mode="json"),
            attempts=1,
        )
    )
    result = one_iteration_result(instance, config, plans, analysis)
    if not repository.record_result(job_id, result, attempt=1):
        raise RuntimeError(f"job {job_id} was not stored")
    return job_id
