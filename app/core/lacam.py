"""LaCAM*: a complete, anytime configuration-space search for hundreds of agents (Okumura 2023).

Three parts, as in the papers:

- **PIBT** (Okumura et al., AIJ 2022) is the one-step successor: agents in priority order each take the
  neighbouring cell closest to their current target, pushing lower-priority agents out of the way (priority
  inheritance), so one call moves every agent at once without vertex or swap conflicts.
- **LaCAM** (AAAI 2023) searches configurations (one cell per agent) depth-first; each high-level node
  carries a lazily grown tree of low-level constraints ("agent i goes to cell v next") that PIBT must
  respect, so every successor of a configuration is eventually tried: the search is complete.
- **LaCAM*** (IJCAI 2023) keeps searching after the first solution: configurations met again are linked,
  better costs are propagated along the links (Dijkstra), and nodes whose cost plus lower bound cannot beat
  the best solution are pruned. The sum of costs only improves while time is left.

This product's domain: each agent visits its pickups in order (the step after arriving at a pickup cell,
it stays there: the ``pick-up`` action), then its goal, where an agent with pickups stays one more step
(``put-down``) and then remains. A configuration is therefore (cell, stage) per agent, where the stage
counts the pick-ups and put-down done. Plans are exactly ``horizon`` actions: a solution that needs more
steps is cut at the horizon (a prefix of a conflict-free sequence is conflict-free) and ``fits_horizon``
says it does not finish; it is never stretched or squeezed into conflicts.

Speed: cells are integer ids, distance tables are the grid index's cached BFS maps (shared with the
space-time A*, so plans already made have paid for them), a node stores its configuration as one ``bytes`` key
(hashable, compact) and its priorities as a small numpy array; PIBT works on plain lists.
"""

from __future__ import annotations

import random
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from .domain import Instance
from .search import UNREACHABLE, grid_index

_NO_AGENT = -1
_BYTES_PER_NODE = 12  # per agent: cell (int32) and stage (int16) in the key, priority (float32), order (int16)
_BOUNDED_SHARE = 0.5  # of the time limit, for the search of a solution within the horizon
DEFAULT_MEMORY = 400_000_000  # bytes of high-level nodes a search may hold (the node limit follows from it)


@dataclass(frozen=True)
class LacamResult:
    """What a LaCAM* run found.

    ``solved``: every agent finished its task (``steps`` configurations after the start); ``fits_horizon``:
    ``steps <= horizon``, so ``actions`` (always exactly ``horizon`` per agent) carries the whole solution.
    ``cells[i]`` is agent i's cell id (``y * width + x``) at t = 0..horizon of those actions.
    ``sum_of_costs`` counts as :func:`app.core.simulate.simulate` does, on the returned actions.
    """

    actions: list[list[str]]
    cells: np.ndarray
    solved: bool
    fits_horizon: bool
    steps: int
    sum_of_costs: int
    lower_bound: int
    nodes: int
    first_solution_seconds: float | None
    seconds: float
    message: str


class _Node:
    __slots__ = ("key", "parent", "g", "h", "depth", "last", "priorities", "order", "tree", "neighbors")

    def __init__(self, key: bytes, parent: "_Node | None", g: int, h: tuple[int, int], priorities: np.ndarray):
        self.key = key
        self.parent = parent
        self.g = g
        self.h, self.last = h  # lower bounds: on the steps left summed over agents, and of the slowest agent
        self.depth = 0 if parent is None else parent.depth + 1
        self.priorities = priorities
        self.order: np.ndarray = np.argsort(-priorities, kind="stable").astype(np.int16)
        self.tree: deque = deque([(None, -1, -1, 0)])  # low-level constraints: (parent, agent, cell, depth)
        self.neighbors: dict["_Node", int] = {}  # successor -> transition cost


class LacamProblem:
    """An instance compiled for the search: neighbour lists, waypoints and distance tables per agent.

    Agent i's waypoints are its pickups, then its goal (twice when it has pickups: arriving, then the
    put-down). Stage s means waypoints 0..s-1 are done; the final stage ``final[i]`` targets the goal.
    """

    def __init__(self, instance: Instance):
        self.instance = instance
        index = grid_index(instance.grid)
        self.index = index
        self.width = instance.grid.width
        self.ncells = index.ncells
        self.n = len(instance.agents)
        self.horizon = instance.horizon
        self.adjacent: list[tuple[int, ...]] = index.neighbors
        self.neighbors: list[tuple[int, ...]] = [(c,) + index.neighbors[c] for c in range(self.ncells)]
        self.dead_end = [len(index.neighbors[c]) == 1 for c in range(self.ncells)]
        self.waypoints: list[list[int]] = []
        for agent in instance.agents:
            points = [index.cell_id(p) for p in agent.pickups] + [index.cell_id(agent.goal)]
            if agent.pickups:
                points.append(points[-1])
            self.waypoints.append(points)
        self.npickups = [len(a.pickups) for a in instance.agents]
        self.final = [len(w) - 1 for w in self.waypoints]
        lists = {c: index.distances(c) for c in sorted({c for w in self.waypoints for c in w})}  # shared with A*
        # per agent and stage: the distance list to the stage's target, and the steps left after reaching it
        self.dist: list[list[list[int]]] = [[lists[c] for c in w] for w in self.waypoints]
        self.rest: list[list[int]] = []
        for w in self.waypoints:
            rest = [0] * len(w)
            for s in range(len(w) - 2, -1, -1):
                rest[s] = 1 + lists[w[s + 1]][w[s]] + rest[s + 1]
            self.rest.append(rest)
        self.starts = [index.cell_id(a.start) for a in instance.agents]
        self.goals = [w[-1] for w in self.waypoints]
        self.has_stages = any(self.npickups)

    def steps_left(self, i: int, stage: int, cell: int) -> int:
        """A lower bound on the steps agent i needs from ``cell`` at ``stage`` (``UNREACHABLE`` when cut off)."""
        return min(self.dist[i][stage][cell] + self.rest[i][stage], UNREACHABLE)

    def needed(self, i: int) -> int:
        """Steps agent i needs alone, its put-down included (``UNREACHABLE`` when cut off)."""
        return self.steps_left(i, 0, self.starts[i])

    def too_long(self) -> list[int]:
        """The agents whose task alone needs more steps than the horizon: no plan finishes it."""
        return [i for i in range(self.n) if self.horizon < self.needed(i) < UNREACHABLE]

    def lower_bound(self) -> int:
        """The sum over agents of the cost each would have alone (as simulate() counts costs: the last
        arrival at the goal; the put-down done there afterwards is free)."""
        return sum(self.needed(i) - (1 if self.npickups[i] else 0) for i in range(self.n))

    def unsolvable_reason(self) -> str | None:
        """Why no joint plan can finish every task (an agent cut off from its task, or a shared goal)."""
        for i, agent in enumerate(self.instance.agents):
            if self.needed(i) >= UNREACHABLE:
                return f"agent {agent.id} cannot reach its pickups and goal at all"
        seen: dict[int, str] = {}
        for i, agent in enumerate(self.instance.agents):
            if self.goals[i] in seen:
                x, y = agent.goal
                return f"agents {seen[self.goals[i]]} and {agent.id} share the goal [{x}, {y}]; both cannot stay there"
            seen[self.goals[i]] = agent.id
        return None

    # ---------------------------------------------------------------- configurations

    def key(self, cells: list[int], stages: list[int] | None) -> bytes:
        key = np.asarray(cells, dtype=np.int32).tobytes()
        if self.has_stages:
            key += np.asarray(stages, dtype=np.int16).tobytes()
        return key

    def decode(self, key: bytes) -> tuple[list[int], list[int]]:
        cells = np.frombuffer(key, dtype=np.int32, count=self.n)
        if not self.has_stages:
            return cells.tolist(), [0] * self.n
        return cells.tolist(), np.frombuffer(key, dtype=np.int16, offset=4 * self.n).tolist()

    def decode_arrays(self, key: bytes) -> tuple[np.ndarray, np.ndarray]:
        cells = np.frombuffer(key, dtype=np.int32, count=self.n)
        if not self.has_stages:
            return cells, np.zeros(self.n, dtype=np.int16)
        return cells, np.frombuffer(key, dtype=np.int16, offset=4 * self.n)

    def advance(self, before: list[int], after: list[int], stages: list[int]) -> list[int]:
        """Stages after a step: staying on the current waypoint does its pick-up or put-down."""
        if not self.has_stages:
            return stages
        final, waypoints = self.final, self.waypoints
        return [s + 1 if a == b and s < final[i] and a == waypoints[i][s] else s
                for i, (a, b, s) in enumerate(zip(before, after, stages))]

    def heuristic(self, key: bytes) -> tuple[int, int]:
        """Lower bounds on the steps left: summed over the agents, and of the slowest one."""
        cells, stages = self.decode(key)
        left = [min(d[s][c] + r[s], UNREACHABLE) for d, r, s, c in zip(self.dist, self.rest, stages, cells)]
        return sum(left), max(left)

    def done_mask(self, key: bytes) -> np.ndarray:
        cells, stages = self.decode_arrays(key)
        return (cells == np.asarray(self.goals)) & (stages == np.asarray(self.final))

    def transition_cost(self, a: bytes, b: bytes) -> int:
        """Agents that are not resting on their finished goal in both configurations pay one step."""
        return int(self.n - np.count_nonzero(self.done_mask(a) & self.done_mask(b)))


class _PIBT:
    """PIBT with LaCAM's constraints, on plain lists (reused buffers, reset after every call)."""

    def __init__(self, problem: LacamProblem, rng: random.Random):
        self.p = problem
        self.rng = rng
        self.occupied_now = [_NO_AGENT] * problem.ncells
        self.occupied_next = [_NO_AGENT] * problem.ncells

    def step(self, cells: list[int], stages: list[int], order: list[int],
             pinned: list[tuple[int, int]]) -> list[int] | None:
        """The next cells of all agents, with each (agent, cell) of ``pinned`` forced; None if impossible."""
        n = self.p.n
        now, nxt = self.occupied_now, self.occupied_next
        to = [_NO_AGENT] * n
        for i, c in enumerate(cells):
            now[c] = i
        try:
            for i, v in pinned:
                if nxt[v] != _NO_AGENT:
                    return None
                j = now[v]
                if j != _NO_AGENT and j != i and to[j] == cells[i]:
                    return None  # swap with another pinned agent
                to[i] = v
                nxt[v] = i
            push = self._pusher(cells, stages, to)
            for i in order:
                if to[i] == _NO_AGENT and not push(i):
                    return None
            return to
        finally:
            for c in cells:
                now[c] = _NO_AGENT
            for c in to:
                if c != _NO_AGENT:
                    nxt[c] = _NO_AGENT

    def _pusher(self, cells: list[int], stages: list[int], to: list[int]):
        """PIBT's recursive step with lacam3's swap: when the agent ahead must come through this agent's cell
        (a corridor), the two trade places instead of pushing each other back and forth."""
        now, nxt = self.occupied_now, self.occupied_next
        neighbors, dist = self.p.neighbors, self.p.dist
        rnd = self.rng.random
        swapper = _Swap(self.p, cells, stages, now)

        def push(i: int) -> bool:
            here = cells[i]
            table = dist[i][stages[i]]
            options = sorted(neighbors[here], key=lambda v: table[v] + rnd())
            partner = swapper.partner(i, options[0])
            if partner != _NO_AGENT:
                options.reverse()
            for k, v in enumerate(options):
                if nxt[v] != _NO_AGENT:
                    continue
                j = now[v]
                if j != _NO_AGENT and to[j] == here:
                    continue  # j is coming here: that would be a swap
                to[i] = v
                nxt[v] = i
                if j != _NO_AGENT and j != i and to[j] == _NO_AGENT and not push(j):
                    continue  # j could not make room (it stays on v: v is now j's)
                if k == 0 and partner != _NO_AGENT and to[partner] == _NO_AGENT and nxt[here] == _NO_AGENT:
                    nxt[here] = partner  # pull the partner into the cell just left
                    to[partner] = here
                return True
            to[i] = here  # nowhere to go: it stays (the caller, who wanted this cell, tries its next one)
            nxt[here] = i
            return False

        return push


class _Swap:
    """lacam3's test of when two agents must swap through a dead end or corridor, and whether they can."""

    def __init__(self, p: LacamProblem, cells: list[int], stages: list[int], now: list[int]):
        self.cells, self.stages, self.now = cells, stages, now
        self.adjacent, self.dist, self.goals = p.adjacent, p.dist, p.goals
        self.dead_end = p.dead_end

    def partner(self, i: int, best: int) -> int:
        cells, now = self.cells, self.now
        here = cells[i]
        j = now[best]
        if j != _NO_AGENT and j != i and self._required(i, j, here, cells[j]) and self._possible(cells[j], here):
            return j
        if best != here:  # clear the way: an agent behind pulls this one out of a dead end
            for u in self.adjacent[here]:
                k = now[u]
                if (k != _NO_AGENT and best != cells[k] and self._required(k, i, here, best)
                        and self._possible(best, here)):
                    return k
        return _NO_AGENT

    def _pull_options(self, puller: int, pusher: int) -> tuple[int, int]:
        """How many cells around ``puller`` it could be pulled to (not back to the pusher, not onto a
        dead-end goal an agent rests on), and one of them."""
        now, goals, dead_end = self.now, self.goals, self.dead_end
        count, last = 0, -1
        for u in self.adjacent[puller]:
            if u == pusher or (dead_end[u] and now[u] != _NO_AGENT and goals[now[u]] == u):
                continue
            count += 1
            last = u
        return count, last

    def _required(self, pusher: int, puller: int, v_pusher: int, v_puller: int) -> bool:
        to_pusher = self.dist[pusher][self.stages[pusher]]  # the pusher's distances to its target
        while to_pusher[v_puller] < to_pusher[v_pusher]:
            count, onward = self._pull_options(v_puller, v_pusher)
            if count >= 2:
                return False  # there is room to pass
            if count == 0:
                break
            v_pusher, v_puller = v_puller, onward
        to_puller = self.dist[puller][self.stages[puller]]
        return to_puller[v_pusher] < to_puller[v_puller] and (
            to_pusher[v_pusher] == 0 or to_pusher[v_puller] < to_pusher[v_pusher])

    def _possible(self, v_pusher: int, v_puller: int) -> bool:
        origin = v_pusher
        while v_puller != origin:
            count, onward = self._pull_options(v_puller, v_pusher)
            if count >= 2:
                return True
            if count == 0:
                return False
            v_pusher, v_puller = v_puller, onward
        return False


class LacamSearch:
    """One LaCAM* search on a compiled problem; :meth:`run` returns the best configuration sequence."""

    def __init__(self, problem: LacamProblem, *, seed: int = 0, memory: int = DEFAULT_MEMORY):
        self.p = problem
        self.rng = random.Random(seed)
        self.pibt = _PIBT(problem, self.rng)
        self.node_limit = max(1000, memory // (_BYTES_PER_NODE * max(problem.n, 1) + 300))
        self.nodes = 0
        # the node with the most agents done, then the fewest steps left (summed over agents), so far
        self.closest: _Node | None = None
        self._closest_progress = (0, 0)

    def run(self, deadline: float, *, anytime: bool = True, horizon: int | None = None) -> list[bytes] | None:
        """The configurations from the start to the goal (None if none found before the deadline).

        With ``horizon``, only solutions of at most that many steps are searched for (nodes that cannot
        finish in time are not expanded), without LaCAM*'s refinement.
        """
        p = self.p
        if horizon is not None:
            anytime = False
        start_key = p.key(p.starts, [0] * p.n)
        goal_key = p.key(p.goals, p.final)
        distances = np.array([p.needed(i) for i in range(p.n)], dtype=np.float64)
        root = _Node(start_key, None, 0, p.heuristic(start_key),
                     (distances / (distances.max() + 1)).astype(np.float32))
        explored: dict[bytes, _Node] = {start_key: root}
        stack = [root]
        goal: _Node | None = None
        self.nodes = 1
        self.closest, self._closest_progress = root, (int(p.done_mask(start_key).sum()), -root.h)
        while stack and time.perf_counter() < deadline:
            node = stack[-1]
            if goal is None and node.key == goal_key:
                goal = node
                if not anytime:
                    break
            if goal is not None and node.g + node.h >= goal.g:
                stack.pop()  # LaCAM*: cannot lead to a cheaper solution
                continue
            if not node.tree or (horizon is not None and node.depth + node.last > horizon):
                stack.pop()
                continue
            constraint = node.tree.popleft()
            cells, stages = p.decode(node.key)
            self._grow(node, constraint, cells)
            following = self.pibt.step(cells, stages, node.order.tolist(), _pinned(constraint))
            if following is None:
                continue
            key = p.key(following, p.advance(cells, following, stages))
            known = explored.get(key)
            if known is not None:
                node.neighbors[known] = p.transition_cost(node.key, key)
                if horizon is None:
                    self._rewire(node, goal, stack)
                elif node.depth + 1 < known.depth:
                    known.depth, known.parent = node.depth + 1, node  # reached sooner: more time left
                stack.append(known)
                continue
            if self.nodes >= self.node_limit:
                continue  # memory is full: keep searching among the nodes already held
            cost = p.transition_cost(node.key, key)
            done = p.done_mask(key)
            child = _Node(key, node, node.g + cost, p.heuristic(key), self._priorities(node, done))
            node.neighbors[child] = cost
            explored[key] = child
            stack.append(child)
            self.nodes += 1
            progress = (int(done.sum()), -child.h)
            if progress > self._closest_progress:
                self.closest, self._closest_progress = child, progress
        return None if goal is None else _backtrack(goal)

    def _grow(self, node: _Node, constraint: tuple, cells: list[int]) -> None:
        """Add the children of a low-level constraint: the next agent in order pinned to each of its moves."""
        depth = constraint[3]
        if depth >= self.p.n:
            return
        agent = int(node.order[depth])
        options = list(self.p.neighbors[cells[agent]])
        self.rng.shuffle(options)
        for v in options:
            node.tree.append((constraint, agent, v, depth + 1))

    def _priorities(self, parent: _Node, done: np.ndarray) -> np.ndarray:
        """PIBT's dynamic priorities: +1 per step away from the task's end, reset (to the fraction) when done."""
        prio = parent.priorities
        return np.where(done, prio - np.floor(prio), prio + 1).astype(np.float32)

    def _rewire(self, start: _Node, goal: _Node | None, stack: list[_Node]) -> None:
        """LaCAM*: propagate a cheaper cost found through a new link to everything reachable from it."""
        queue = deque([start])
        while queue:
            here = queue.popleft()
            for there, cost in here.neighbors.items():
                g = here.g + cost
                if g < there.g:
                    there.g = g
                    there.parent = here
                    queue.append(there)
                    if goal is not None and there.g + there.h < goal.g:
                        stack.append(there)


def _pinned(constraint: tuple) -> list[tuple[int, int]]:
    out = []
    while constraint is not None and constraint[1] != -1:
        out.append((constraint[1], constraint[2]))
        constraint = constraint[0]
    return out


def _backtrack(node: _Node) -> list[bytes]:
    keys = []
    seen = set()
    while node is not None and id(node) not in seen:
        seen.add(id(node))
        keys.append(node.key)
        node = node.parent
    keys.reverse()
    return keys


def solve_lacam(instance: Instance, *, time_limit: float = 10.0, seed: int = 0, anytime: bool = True,
                memory: int = DEFAULT_MEMORY, problem: LacamProblem | None = None) -> LacamResult:
    """Solve the whole instance with LaCAM* within ``time_limit`` seconds (see the module docstring).

    ``anytime=False`` stops at the first solution. Without any solution in time (or when the instance
    cannot be solved at all) the result has ``solved=False`` and every agent waits.
    """
    started = time.perf_counter()
    deadline = started + time_limit
    p = problem or LacamProblem(instance)
    problem_text = p.unsolvable_reason()
    keys, first, nodes = None, None, 0
    if not problem_text:
        # within the horizon first (half the time); else any solution, to be cut at the horizon
        search = LacamSearch(p, seed=seed, memory=memory)
        keys = search.run(started + time_limit * _BOUNDED_SHARE, horizon=p.horizon)
        nodes += search.nodes
        if keys is None:
            search = LacamSearch(p, seed=seed, memory=memory)
            keys = search.run(deadline, anytime=False)
            nodes += search.nodes
        first = None if keys is None else time.perf_counter() - started
        if keys is not None and len(keys) <= p.horizon + 1 and anytime and time.perf_counter() < deadline:
            search = LacamSearch(p, seed=seed, memory=memory)
            refined = search.run(deadline, anytime=True)  # LaCAM*, for the rest of the time
            nodes += search.nodes
            if refined is not None and len(refined) <= p.horizon + 1 and _cost(p, refined) < _cost(p, keys):
                keys = refined
    seconds = time.perf_counter() - started
    if keys is None:
        message = problem_text or f"no solution within {time_limit:g} s ({nodes} nodes)"
        return _result(p, [p.key(p.starts, [0] * p.n)], False, nodes, first, seconds, message)
    steps = len(keys) - 1
    if steps > p.horizon:
        message = (f"the solution needs {steps} steps, more than the horizon {p.horizon}: "
                   f"cut at the horizon: the agents not done by then do not finish")
    else:
        message = f"solved in {steps} steps after {nodes} nodes"
    return _result(p, keys, True, nodes, first, seconds, message)


@dataclass(frozen=True)
class Configurations:
    """A conflict-free sequence of configurations from the start: agent i's cell ids ``cells[i]`` (N, L+1), its
    actions (N x L) and when its task counts as done (``done``, (N, L+1), as the simulator's success: delivered,
    or at the goal for an agent without pickups). ``complete``: the sequence ends with every task done (a
    solution, whatever its length L, perhaps more than the horizon); otherwise it is the prefix up to the
    configuration with the most agents done (then the fewest steps left) that the search reached before its
    deadline."""

    cells: np.ndarray
    actions: list[list[str]]
    done: np.ndarray
    complete: bool

    @property
    def steps(self) -> int:
        return self.cells.shape[1] - 1

    def done_at(self, t: int) -> np.ndarray:
        """Which agents have their task done at step t (they wait after the last configuration)."""
        return self.done[:, min(t, self.steps)]


def first_solution(problem: LacamProblem, deadline: float, *, seed: int = 0,
                   memory: int = DEFAULT_MEMORY) -> Configurations:
    """LaCAM's first solution whatever its length (it may be longer than the horizon); when none is found
    before the deadline, the conflict-free prefix to the configuration with the most agents done (then the
    fewest steps left) that the search reached (``complete`` False: the agents not done there wait, which
    keeps it conflict-free)."""
    search = LacamSearch(problem, seed=seed, memory=memory)
    keys = search.run(deadline, anytime=False) or _backtrack(search.closest)
    decoded = [problem.decode(k) for k in keys]
    cells = np.array([c for c, _ in decoded], dtype=np.int64).T
    stages = np.array([s for _, s in decoded], dtype=np.int64).T
    done = tasks_done(problem, cells, stages)
    actions = configurations_to_actions(problem, cells, stages, len(keys) - 1)
    return Configurations(cells, actions, done, complete=bool(done[:, -1].all()))


def tasks_done(p: LacamProblem, cells: np.ndarray, stages: np.ndarray) -> np.ndarray:
    """Per agent and step (cells and stages (N, L+1)): its task counts as done as the simulator counts success,
    delivered (the put-down done) for an agent with pickups, else at its goal."""
    at_goal = (cells == np.asarray(p.goals)[:, None]) | (np.asarray(p.npickups) > 0)[:, None]
    return at_goal & (stages == np.asarray(p.final)[:, None])


def _cost(p: LacamProblem, keys: list[bytes]) -> int:
    return sum(p.transition_cost(a, b) for a, b in zip(keys, keys[1:]))


def _result(p: LacamProblem, keys: list[bytes], solved: bool, nodes: int, first: float | None, seconds: float,
            message: str) -> LacamResult:
    steps = len(keys) - 1
    kept = keys[: p.horizon + 1]
    cells = np.array([p.decode(k)[0] for k in kept], dtype=np.int64).T  # (N, len)
    stages = np.array([p.decode(k)[1] for k in kept], dtype=np.int64).T
    actions = configurations_to_actions(p, cells, stages)
    full = np.concatenate([cells, np.repeat(cells[:, -1:], p.horizon + 1 - cells.shape[1], axis=1)], axis=1)
    # solved: every task done at the horizon (also when the solution goes on after it: an agent with pickups
    # that has delivered may still be pushed about)
    done_at_horizon = bool(tasks_done(p, cells, stages)[:, -1].all())
    return LacamResult(actions=actions, cells=full, solved=solved and done_at_horizon,
                       fits_horizon=steps <= p.horizon, steps=steps, sum_of_costs=path_costs(full),
                       lower_bound=p.lower_bound(), nodes=nodes, first_solution_seconds=first, seconds=seconds,
                       message=message)


def configurations_to_actions(p: LacamProblem, cells: np.ndarray, stages: np.ndarray,
                              length: int | None = None) -> list[list[str]]:
    """Action lists of exactly ``length`` steps (default: the horizon) from per-agent cells and stages at
    t = 0..L (L <= length)."""
    length = p.horizon if length is None else length
    width = p.width
    move = {width: "move-N", -width: "move-S", 1: "move-E", -1: "move-W"}
    out = []
    for i in range(p.n):
        row = []
        for t in range(cells.shape[1] - 1):
            delta = int(cells[i, t + 1] - cells[i, t])
            if delta:
                row.append(move[delta])
            elif stages[i, t + 1] > stages[i, t]:
                row.append("pick-up" if stages[i, t] < p.npickups[i] else "put-down")
            else:
                row.append("wait")
        row += ["wait"] * (length - len(row))
        out.append(row)
    return out


def path_costs(cells: np.ndarray) -> int:
    """Sum over agents of the last arrival at the final cell (as simulate() counts it)."""
    away = cells != cells[:, -1:]
    steps = cells.shape[1]
    last = np.where(away.any(axis=1), steps - 1 - np.argmax(away[:, ::-1], axis=1), -1)
    return int((last + 1).sum())
