"""LaCAM's search in machine code: PIBT's one-step successor and the configuration search (see
:mod:`app.core.mapf.lacam` for the algorithm and the domain).

Everything lives in arrays. A high-level node is a row of ``cells`` (int32), ``stages`` (int16), ``priorities``
(float32) and ``orders`` (int16, the agents by decreasing priority), with its numbers in ``info`` (parent, g,
the lower bounds h and last, depth, its queue of low-level constraints, its list of successors, its hash).
Configurations met are found again through an open-addressing hash table of node ids. A low-level constraint
is a row of ``constraints`` (parent, agent, cell, depth, next in its node's queue); a successor link one of
``edges`` (node, cost, next). The search runs ``budget`` iterations per call, so that the caller can watch
its deadline between calls; arrays that fill up are grown inside and returned.

Random choices (PIBT's ties, the order of the constraints' cells) come from a SplitMix64 generator whose
state is one uint64: a search is deterministic for its seed.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from app.core.mapf.scatter import guide
from app.core.mapf.spacetime import _writable_cache

_writable_cache()

NO = -1
UNREACHABLE = 1 << 30
# columns of ``info``
PARENT, G, H, LAST, DEPTH, TREE_HEAD, TREE_TAIL, EDGE_HEAD, EDGE_TAIL, HASH = range(10)
INFO_COLUMNS = 10
# columns of ``constraints``
C_PARENT, C_AGENT, C_CELL, C_DEPTH, C_NEXT = range(5)
# columns of ``edges``
E_TO, E_COST, E_NEXT = range(3)
# entries of ``state``
S_NODES, S_STACK, S_CONSTRAINTS, S_EDGES, S_GOAL = range(5)
STATE_SIZE = 5
# what a call of ``run_lacam`` ends with
RUNNING, FOUND, EXHAUSTED = 0, 1, 2


# ---------------------------------------------------------------- randomness


@njit(cache=True)
def _random(rng):
    """A float in [0, 1) from SplitMix64 (its state ``rng[0]`` advanced)."""
    x = rng[0] + np.uint64(0x9E3779B97F4A7C15)
    rng[0] = x
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    x = x ^ (x >> np.uint64(31))
    return np.float64(x >> np.uint64(11)) * (1.0 / 9007199254740992.0)


def seeded(seed: int) -> np.ndarray:
    return np.array([(seed * 0x2545F4914F6CDD1D + 0x1234567) % (1 << 64)], dtype=np.uint64)


# ---------------------------------------------------------------- distances


@njit(cache=True)
def bfs_table(neighbors, degree, targets, unreachable, out):
    """``out[k]``: the 4-connected distance of every cell to ``targets[k]`` (``unreachable`` when cut off);
    False when a distance reaches ``unreachable`` (it does not fit ``out``'s type). The cells are the free
    ones alone (compact ids, :class:`app.core.mapf.lacam.LacamProblem`): on a big map with few free cells
    (orz900d: 97k of 978k) the graph and a row stay in the cache."""
    queue = np.empty(neighbors.shape[0], dtype=np.int32)
    for k in range(targets.shape[0]):
        row = out[k]
        row[:] = unreachable
        row[targets[k]] = 0
        queue[0] = targets[k]
        head, tail = 0, 1
        while head < tail:
            c = queue[head]
            head += 1
            d = np.int64(row[c]) + 1
            if d >= unreachable:
                return False
            for a in range(1, degree[c]):
                n = neighbors[c, a]
                if row[n] == unreachable:
                    row[n] = d
                    queue[tail] = n
                    tail += 1
    return True


# ---------------------------------------------------------------- PIBT with lacam3's swap


@njit(cache=True)
def _pull_options(puller, pusher, neighbors, degree, dead_end, goals, now):
    """How many cells around ``puller`` it could be pulled to (not back to the pusher, not onto a dead-end
    goal an agent rests on), and one of them."""
    count, last = 0, NO
    for a in range(1, degree[puller]):
        u = neighbors[puller, a]
        if u == pusher:
            continue
        if dead_end[u] and now[u] != NO and goals[now[u]] == u:
            continue
        count += 1
        last = u
    return count, last


@njit(cache=True)
def _required(pusher, puller, v_pusher, v_puller, stages, neighbors, degree, dead_end, dist, rows, goals, now):
    """Whether ``pusher`` (at v_pusher) and ``puller`` (at v_puller) must swap through a corridor."""
    to_pusher = dist[rows[pusher, stages[pusher]]]
    while to_pusher[v_puller] < to_pusher[v_pusher]:
        count, onward = _pull_options(v_puller, v_pusher, neighbors, degree, dead_end, goals, now)
        if count >= 2:
            return False  # there is room to pass
        if count == 0:
            break
        v_pusher, v_puller = v_puller, onward
    to_puller = dist[rows[puller, stages[puller]]]
    return to_puller[v_pusher] < to_puller[v_puller] and (
        to_pusher[v_pusher] == 0 or to_pusher[v_puller] < to_pusher[v_pusher]
    )


@njit(cache=True)
def _possible(v_pusher, v_puller, neighbors, degree, dead_end, goals, now):
    origin = v_pusher
    while v_puller != origin:
        count, onward = _pull_options(v_puller, v_pusher, neighbors, degree, dead_end, goals, now)
        if count >= 2:
            return True
        if count == 0:
            return False
        v_pusher, v_puller = v_puller, onward
    return False


@njit(cache=True)
def _partner(i, best, cells, stages, neighbors, degree, dead_end, dist, rows, goals, now, to):
    """lacam3's swap partner of agent i, whose best cell is ``best`` (NO when none): the agent there when it has
    not moved yet (one that has cannot be pulled), else one behind i to clear the way for."""
    here = np.int64(cells[i])
    j = np.int64(now[best])
    if (
        j != NO
        and j != i
        and to[j] == NO
        and _required(i, j, here, np.int64(cells[j]), stages, neighbors, degree, dead_end, dist, rows, goals, now)
        and _possible(np.int64(cells[j]), here, neighbors, degree, dead_end, goals, now)
    ):
        return j
    if best != here:  # clear the way: an agent behind pulls this one out of a dead end
        for a in range(1, degree[here]):
            k = np.int64(now[neighbors[here, a]])
            if (
                k != NO
                and best != cells[k]
                and _required(k, i, here, best, stages, neighbors, degree, dead_end, dist, rows, goals, now)
                and _possible(best, here, neighbors, degree, dead_end, goals, now)
            ):
                return k
    return NO


@njit(cache=True)
def _prepare(
    i,
    cells,
    stages,
    neighbors,
    degree,
    dead_end,
    dist,
    rows,
    goals,
    now,
    to,
    options,
    keys,
    partners,
    cursors,
    guide_keys,
    guide_cells,
    rng,
):
    """Agent i's options in PIBT's order: the next cell of its scatter path first when it stands on it, then by
    distance to its target, ties broken at random (an insertion sort of at most 5), reversed when it has a swap
    partner."""
    here = cells[i]
    table = dist[rows[i, stages[i]]]
    count = degree[here]
    mine, weights = options[i], keys[i]
    preferred = guide(guide_keys, guide_cells, i, here, neighbors.shape[0])
    for a in range(count):
        v = neighbors[here, a]
        w = -1.0 if v == preferred else table[v] + _random(rng)
        b = a
        while b > 0 and weights[b - 1] > w:
            mine[b], weights[b] = mine[b - 1], weights[b - 1]
            b -= 1
        mine[b], weights[b] = v, w
    partner = _partner(i, np.int64(mine[0]), cells, stages, neighbors, degree, dead_end, dist, rows, goals, now, to)
    if partner != NO:
        for a in range(count // 2):
            mine[a], mine[count - 1 - a] = mine[count - 1 - a], mine[a]
    partners[i] = partner
    cursors[i] = 0


@njit(cache=True)
def _push(
    root,
    cells,
    stages,
    neighbors,
    degree,
    dead_end,
    dist,
    rows,
    goals,
    now,
    nxt,
    to,
    options,
    keys,
    partners,
    cursors,
    pushed,
    guide_keys,
    guide_cells,
    rng,
):
    """PIBT's recursive step for agent ``root``, on an explicit stack (``pushed``): each agent takes its first
    option whose cell is free, pushing the agent there (which tries its own options in turn; when that one
    cannot make room, the next option); with lacam3's swap, the partner pulled into the cell left. An agent
    enters at most once per step (its ``to`` is set as soon as it is on the stack), so the per-agent rows
    ``options``, ``partners`` and ``cursors`` are its own."""
    depth = 0
    pushed[0] = root
    _prepare(
        root,
        cells,
        stages,
        neighbors,
        degree,
        dead_end,
        dist,
        rows,
        goals,
        now,
        to,
        options,
        keys,
        partners,
        cursors,
        guide_keys,
        guide_cells,
        rng,
    )
    while True:
        i = pushed[depth]
        here = cells[i]
        count = degree[here]
        k = cursors[i]
        j = NO
        deeper = False
        while k < count:
            v = options[i, k]
            if nxt[v] == NO:
                j = np.int64(now[v])
                if j == NO or to[j] != here:  # else j is coming here: that would be a swap
                    to[i] = v
                    nxt[v] = i
                    deeper = j != NO and j != i and to[j] == NO
                    break
            k += 1
        cursors[i] = k
        if deeper:  # j must make room
            depth += 1
            pushed[depth] = j
            _prepare(
                j,
                cells,
                stages,
                neighbors,
                degree,
                dead_end,
                dist,
                rows,
                goals,
                now,
                to,
                options,
                keys,
                partners,
                cursors,
                guide_keys,
                guide_cells,
                rng,
            )
            continue
        moved = k < count
        while True:  # back up the stack: a success ends every push under way, a failure resumes the pusher
            i = pushed[depth]
            here = cells[i]
            if moved:
                partner = partners[i]
                if cursors[i] == 0 and partner != NO and to[partner] == NO and nxt[here] == NO:
                    nxt[here] = partner  # pull the partner into the cell just left
                    to[partner] = here
            else:
                to[i] = here  # nowhere to go: it stays (its pusher, who wanted this cell, tries its next one)
                nxt[here] = i
            if depth == 0:
                return moved
            depth -= 1
            if not moved:
                cursors[pushed[depth]] += 1
                break


@njit(cache=True)
def step(
    cells,
    stages,
    order,
    pin_agents,
    pin_cells,
    npins,
    neighbors,
    degree,
    dead_end,
    dist,
    rows,
    goals,
    now,
    nxt,
    to,
    options,
    keys,
    partners,
    cursors,
    pushed,
    guide_keys,
    guide_cells,
    rng,
):
    """PIBT's successor: ``to`` gets every agent's next cell, with agent ``pin_agents[k]`` forced to
    ``pin_cells[k]`` (k < npins); False when that is impossible. ``now`` and ``nxt`` (per cell, NO) are left
    as they came; the other arrays are work space."""
    n = cells.shape[0]
    for i in range(n):
        to[i] = NO
        now[cells[i]] = i
    ok = True
    for k in range(npins):
        i, v = pin_agents[k], pin_cells[k]
        if nxt[v] != NO:
            ok = False
            break
        j = now[v]
        if j != NO and j != i and to[j] == cells[i]:
            ok = False  # a swap with another pinned agent
            break
        to[i] = v
        nxt[v] = i
    if ok:
        for k in range(n):
            i = np.int64(order[k])
            if to[i] == NO and not _push(
                i,
                cells,
                stages,
                neighbors,
                degree,
                dead_end,
                dist,
                rows,
                goals,
                now,
                nxt,
                to,
                options,
                keys,
                partners,
                cursors,
                pushed,
                guide_keys,
                guide_cells,
                rng,
            ):
                ok = False
                break
    for i in range(n):
        now[cells[i]] = NO
        if to[i] != NO:
            nxt[to[i]] = NO
    return ok


# ---------------------------------------------------------------- configurations


@njit(cache=True)
def _left(i, stage, cell, dist, rows, rest, unreachable):
    d = dist[rows[i, stage], cell]
    if d == unreachable:
        return UNREACHABLE
    return min(np.int64(d) + rest[i, stage], UNREACHABLE)


@njit(cache=True)
def heuristic(cells, stages, dist, rows, rest, unreachable):
    """Lower bounds on the steps left: summed over the agents, and of the slowest one."""
    total, slowest = 0, 0
    for i in range(cells.shape[0]):
        left = _left(i, stages[i], cells[i], dist, rows, rest, unreachable)
        total += left
        slowest = max(slowest, left)
    return total, slowest


@njit(cache=True)
def _done(i, cells, stages, goals, final):
    return cells[i] == goals[i] and stages[i] == final[i]


@njit(cache=True)
def _transition_cost(cells_a, stages_a, cells_b, stages_b, goals, final):
    """Agents that are not resting on their finished goal in both configurations pay one step."""
    cost = 0
    for i in range(cells_a.shape[0]):
        if not (_done(i, cells_a, stages_a, goals, final) and _done(i, cells_b, stages_b, goals, final)):
            cost += 1
    return cost


@njit(cache=True)
def _hash(cells, stages):
    h = np.int64(-3750763034362895579)
    for i in range(cells.shape[0]):
        h = (h ^ (np.int64(cells[i]) * 65599 + stages[i])) * np.int64(1099511628211)
    return h ^ (h >> 29)


@njit(cache=True)
def _find(table, h, cells, stages, node_cells, node_stages):
    """The node holding this configuration, or NO."""
    mask = table.shape[0] - 1
    slot = h & mask
    while table[slot] != NO:
        k = table[slot]
        if (node_cells[k] == cells).all() and (node_stages[k] == stages).all():
            return k
        slot = (slot + 1) & mask
    return NO


@njit(cache=True)
def _insert(table, h, node):
    mask = table.shape[0] - 1
    slot = h & mask
    while table[slot] != NO:
        slot = (slot + 1) & mask
    table[slot] = node


@njit(cache=True)
def _rehashed(table, info, nodes):
    bigger = np.empty(2 * table.shape[0], dtype=table.dtype)
    bigger[:] = NO
    for k in range(nodes):
        _insert(bigger, info[k, HASH], k)
    return bigger


@njit(cache=True)
def _resized(array, size, fill):
    """A 2-d array with ``size`` rows (at least its own), the new rows ``fill``."""
    rows, columns = array.shape[0], array.shape[1]
    bigger = np.empty((max(rows, size), columns), dtype=array.dtype)
    for r in range(rows):
        for c in range(columns):
            bigger[r, c] = array[r, c]
    for r in range(rows, bigger.shape[0]):
        for c in range(columns):
            bigger[r, c] = fill
    return bigger


@njit(cache=True)
def _grown(array, size, fill):
    """A 2-d array with room for ``size`` rows, doubled at least."""
    return _resized(array, max(2 * array.shape[0], size), fill)


@njit(cache=True)
def _grown_1d(array, size, fill):
    bigger = np.empty(max(2 * array.shape[0], size), dtype=array.dtype)
    for r in range(array.shape[0]):
        bigger[r] = array[r]
    for r in range(array.shape[0], bigger.shape[0]):
        bigger[r] = fill
    return bigger


@njit(cache=True)
def _sort(keys):
    """Sort int64 keys in place (a bottom-up merge sort between two rows: plain loops, quick to compile)."""
    n = keys.shape[0]
    rows = np.empty((2, n), dtype=np.int64)
    for k in range(n):
        rows[0, k] = keys[k]
    source = 0
    width = 1
    while width < n:
        target = 1 - source
        for low in range(0, n, 2 * width):
            middle, high = min(low + width, n), min(low + 2 * width, n)
            a, b = low, middle
            for k in range(low, high):
                take_a = a < middle
                if take_a and b < high:
                    take_a = rows[source, a] <= rows[source, b]
                if take_a:
                    rows[target, k] = rows[source, a]
                    a += 1
                else:
                    rows[target, k] = rows[source, b]
                    b += 1
        source = target
        width *= 2
    for k in range(n):
        keys[k] = rows[source, k]


# ---------------------------------------------------------------- the search


@njit(cache=True)
def _new_constraint(constraints, state, parent, agent, cell, depth):
    k = state[S_CONSTRAINTS]
    state[S_CONSTRAINTS] = k + 1
    constraints[k, C_PARENT] = parent
    constraints[k, C_AGENT] = agent
    constraints[k, C_CELL] = cell
    constraints[k, C_DEPTH] = depth
    constraints[k, C_NEXT] = NO
    return k


@njit(cache=True)
def _append(info, node, head, tail, rows, next_column, k):
    """Row k of ``rows`` at the end of the node's list whose ends are its ``head`` and ``tail`` columns."""
    last = info[node, tail]
    if last == NO:
        info[node, head] = k
    else:
        rows[last, next_column] = k
    info[node, tail] = k


@njit(cache=True)
def _link(info, edges, state, node, other, cost):
    """LaCAM*'s link node -> other (kept once, in the order first met)."""
    e = info[node, EDGE_HEAD]
    while e != NO:
        if edges[e, E_TO] == other:
            return
        e = edges[e, E_NEXT]
    k = state[S_EDGES]
    state[S_EDGES] = k + 1
    edges[k, E_TO] = other
    edges[k, E_COST] = cost
    edges[k, E_NEXT] = NO
    _append(info, node, EDGE_HEAD, EDGE_TAIL, edges, E_NEXT, k)


@njit(cache=True)
def _rewire(info, edges, state, stack, start):
    """LaCAM*: propagate a cheaper cost found through a new link to everything reachable from it; nodes that
    may now beat the solution found go back on the stack (the stack, perhaps grown, is returned)."""
    goal = state[S_GOAL]
    queue = np.empty(16, dtype=np.int64)
    queue[0] = start
    head, tail = 0, 1
    while head < tail:
        here = queue[head]
        head += 1
        e = info[here, EDGE_HEAD]
        while e != NO:
            there = edges[e, E_TO]
            g = info[here, G] + edges[e, E_COST]
            if g < info[there, G]:
                info[there, G] = g
                info[there, PARENT] = here
                if tail == queue.shape[0]:
                    queue = _grown_1d(queue, tail + 1, 0)
                queue[tail] = there
                tail += 1
                if goal != NO and g + info[there, H] < info[goal, G]:
                    if state[S_STACK] == stack.shape[0]:
                        stack = _grown_1d(stack, state[S_STACK] + 1, 0)
                    stack[state[S_STACK]] = there
                    state[S_STACK] += 1
            e = edges[e, E_NEXT]
    return stack


@njit(cache=True)
def _order(priorities, out):
    """The agents by decreasing priority, ties by index (a stable sort): the bits of a non-negative float32
    order as its value does, so one int64 key per agent (the bits reversed, then the index) sorts them."""
    n = priorities.shape[0]
    keys = np.empty(n, dtype=np.int64)
    bits = priorities.view(np.int32)
    for i in range(n):
        keys[i] = (np.int64(0x7FFFFFFF - bits[i]) << 16) | i
    _sort(keys)
    for a in range(n):
        out[a] = keys[a] & 0xFFFF


@njit(cache=True)
def _add_node(
    parent,
    cells,
    stages,
    g,
    h,
    last,
    priorities,
    node_cells,
    node_stages,
    node_priorities,
    node_orders,
    info,
    constraints,
    table,
    state,
):
    k = state[S_NODES]
    state[S_NODES] = k + 1
    node_cells[k] = cells
    node_stages[k] = stages
    node_priorities[k] = priorities
    _order(priorities, node_orders[k])
    info[k, PARENT] = parent
    info[k, G] = g
    info[k, H] = h
    info[k, LAST] = last
    info[k, DEPTH] = 0 if parent == NO else info[parent, DEPTH] + 1
    info[k, TREE_HEAD] = NO
    info[k, TREE_TAIL] = NO
    info[k, EDGE_HEAD] = NO
    info[k, EDGE_TAIL] = NO
    info[k, HASH] = _hash(cells, stages)
    _append(info, k, TREE_HEAD, TREE_TAIL, constraints, C_NEXT, _new_constraint(constraints, state, NO, NO, NO, 0))
    _insert(table, info[k, HASH], k)
    return k


@njit(cache=True)
def start(
    cells,
    stages,
    priorities,
    dist,
    rows,
    rest,
    unreachable,
    node_cells,
    node_stages,
    node_priorities,
    node_orders,
    info,
    constraints,
    table,
    state,
    stack,
):
    """The root node, on the stack."""
    h, last = heuristic(cells, stages, dist, rows, rest, unreachable)
    root = _add_node(
        NO,
        cells,
        stages,
        0,
        h,
        last,
        priorities,
        node_cells,
        node_stages,
        node_priorities,
        node_orders,
        info,
        constraints,
        table,
        state,
    )
    stack[0] = root
    state[S_STACK] = 1
    state[S_GOAL] = NO


@njit(cache=True)
def run_lacam(
    budget,
    anytime,
    horizon,
    node_limit,
    neighbors,
    degree,
    dead_end,
    dist,
    rows,
    rest,
    unreachable,
    goals,
    final,
    waypoints,
    node_cells,
    node_stages,
    node_priorities,
    node_orders,
    info,
    constraints,
    edges,
    table,
    state,
    stack,
    guide_keys,
    guide_cells,
    rng,
    runs,
):
    """Up to ``budget`` iterations of LaCAM (LaCAM* with ``anytime``; with ``horizon`` >= 0 only solutions of
    at most that many steps, without LaCAM*'s links), each successor the best of ``runs`` PIBT steps (by its
    transition cost plus the sum of the distances left; their random ties differ). Returns (RUNNING, FOUND or
    EXHAUSTED, then the arrays, grown where they filled up)."""
    n = goals.shape[0]
    now = np.empty(neighbors.shape[0], dtype=np.int32)
    now[:] = NO
    nxt = now.copy()
    to = np.empty(n, dtype=np.int32)
    following = np.empty(n, dtype=np.int16)
    best_to = np.empty(n, dtype=np.int32)
    best_following = np.empty(n, dtype=np.int16)
    options = np.empty((n, 5), dtype=np.int32)
    keys = np.empty((n, 5), dtype=np.float64)
    partners = np.empty(n, dtype=np.int32)
    cursors = np.empty(n, dtype=np.int32)
    pushed = np.empty(n, dtype=np.int32)
    pin_agents = np.empty(n, dtype=np.int32)
    pin_cells = np.empty(n, dtype=np.int32)
    shuffled = np.empty(5, dtype=np.int32)
    status = RUNNING
    for _ in range(budget):
        if state[S_STACK] == 0:
            status = EXHAUSTED
            break
        node = stack[state[S_STACK] - 1]
        goal = state[S_GOAL]
        if goal == NO and (node_cells[node] == goals).all() and (node_stages[node] == final).all():
            state[S_GOAL] = goal = node
            if not anytime:
                status = FOUND
                break
        if goal != NO and info[node, G] + info[node, H] >= info[goal, G]:
            state[S_STACK] -= 1  # LaCAM*: cannot lead to a cheaper solution
            continue
        if info[node, TREE_HEAD] == NO or (horizon >= 0 and info[node, DEPTH] + info[node, LAST] > horizon):
            state[S_STACK] -= 1
            continue
        # room for what this iteration may add
        if state[S_CONSTRAINTS] + 6 > constraints.shape[0]:
            constraints = _grown(constraints, state[S_CONSTRAINTS] + 6, NO)
        if state[S_EDGES] + 1 > edges.shape[0]:
            edges = _grown(edges, state[S_EDGES] + 1, NO)
        if state[S_STACK] + 1 > stack.shape[0]:
            stack = _grown_1d(stack, state[S_STACK] + 1, 0)
        constraint = info[node, TREE_HEAD]
        info[node, TREE_HEAD] = constraints[constraint, C_NEXT]
        if info[node, TREE_HEAD] == NO:
            info[node, TREE_TAIL] = NO
        cells, stages, order = node_cells[node], node_stages[node], node_orders[node]
        depth = constraints[constraint, C_DEPTH]
        if depth < n:  # the constraint's children: the next agent in order pinned to each of its moves
            agent = np.int64(order[depth])
            here = cells[agent]
            count = degree[here]
            for a in range(count):
                shuffled[a] = neighbors[here, a]
            for a in range(count - 1, 0, -1):
                b = int(_random(rng) * (a + 1))
                shuffled[a], shuffled[b] = shuffled[b], shuffled[a]
            for a in range(count):
                _append(
                    info,
                    node,
                    TREE_HEAD,
                    TREE_TAIL,
                    constraints,
                    C_NEXT,
                    _new_constraint(constraints, state, constraint, agent, np.int64(shuffled[a]), np.int64(depth + 1)),
                )
        npins = 0
        k = constraint
        while k != NO and constraints[k, C_AGENT] != NO:
            pin_agents[npins] = constraints[k, C_AGENT]
            pin_cells[npins] = constraints[k, C_CELL]
            npins += 1
            k = constraints[k, C_PARENT]
        best = -1  # Monte-Carlo configuration generation: the best of ``runs`` PIBT steps by cost plus h
        for _ in range(runs):
            if not step(
                cells,
                stages,
                order,
                pin_agents,
                pin_cells,
                npins,
                neighbors,
                degree,
                dead_end,
                dist,
                rows,
                goals,
                now,
                nxt,
                to,
                options,
                keys,
                partners,
                cursors,
                pushed,
                guide_keys,
                guide_cells,
                rng,
            ):
                continue
            for i in range(n):  # staying on the current waypoint does its pick-up or put-down
                s = stages[i]
                following[i] = s + 1 if (to[i] == cells[i] and s < final[i] and to[i] == waypoints[i, s]) else s
            if runs == 1:
                best = 0
                break
            score = _transition_cost(cells, stages, to, following, goals, final)
            score += heuristic(to, following, dist, rows, rest, unreachable)[0]
            if best < 0 or score < best:
                best = score
                best_to[:] = to
                best_following[:] = following
        if best < 0:
            continue
        if runs > 1:
            to[:] = best_to
            following[:] = best_following
        h = _hash(to, following)
        known = _find(table, h, to, following, node_cells, node_stages)
        if known != NO:
            _link(info, edges, state, node, known, _transition_cost(cells, stages, to, following, goals, final))
            if horizon < 0:
                stack = _rewire(info, edges, state, stack, node)
                if state[S_STACK] + 1 > stack.shape[0]:
                    stack = _grown_1d(stack, state[S_STACK] + 1, 0)
            elif info[node, DEPTH] + 1 < info[known, DEPTH]:
                info[known, DEPTH] = info[node, DEPTH] + 1  # reached sooner: more time left
                info[known, PARENT] = node
            stack[state[S_STACK]] = known
            state[S_STACK] += 1
            continue
        if state[S_NODES] >= node_limit:
            continue  # memory is full: keep searching among the nodes already held
        if state[S_NODES] == node_cells.shape[0]:
            size = min(2 * node_cells.shape[0], node_limit)
            node_cells = _resized(node_cells, size, 0)
            node_stages = _resized(node_stages, size, 0)
            node_priorities = _resized(node_priorities, size, 0)
            node_orders = _resized(node_orders, size, 0)
            info = _resized(info, size, NO)
        if 2 * (state[S_NODES] + 1) > table.shape[0]:
            table = _rehashed(table, info, state[S_NODES])
        cost = _transition_cost(cells, stages, to, following, goals, final)
        priorities = node_priorities[node].copy()
        for i in range(n):  # PIBT's priorities: +1 per step away from the task's end, the fraction when done
            if _done(i, to, following, goals, final):
                priorities[i] = priorities[i] - np.floor(priorities[i])
            else:
                priorities[i] = priorities[i] + 1
        left, last = heuristic(to, following, dist, rows, rest, unreachable)
        child = _add_node(
            node,
            to,
            following,
            info[node, G] + cost,
            left,
            last,
            priorities,
            node_cells,
            node_stages,
            node_priorities,
            node_orders,
            info,
            constraints,
            table,
            state,
        )
        _link(info, edges, state, node, child, cost)
        stack[state[S_STACK]] = child
        state[S_STACK] += 1
    return (status, node_cells, node_stages, node_priorities, node_orders, info, constraints, edges, table, stack)


@njit(cache=True)
def depths(info, nodes):
    """Each node's steps from the root along the parents as they are now (LaCAM*'s links may have moved a
    node's parent since it was added, so its ``DEPTH`` column may be another path's)."""
    depth = np.full(nodes, NO, dtype=np.int64)
    chain = np.empty(nodes, dtype=np.int64)
    for k in range(nodes):
        length = 0
        j = k
        while depth[j] == NO and info[j, PARENT] != NO and length < nodes:
            chain[length] = j
            length += 1
            j = info[j, PARENT]
        if depth[j] == NO:
            depth[j] = 0  # the root
        d = depth[j]
        for a in range(length - 1, -1, -1):
            d += 1
            depth[chain[a]] = d
    return depth


@njit(cache=True)
def best_within(info, node_cells, node_stages, goals, final, nodes, horizon):
    """The node at most ``horizon`` steps from the root (along the parents) with the most tasks done as the
    simulator counts them (delivered for an agent with pickups, at its goal for one without: ``final`` is 0
    exactly for those), then the fewest steps left (``H``), then the shallowest, then the first added."""
    depth = depths(info, nodes)
    best, best_done, best_left, best_depth = NO, -1, 0, 0
    for k in range(nodes):
        if depth[k] > horizon:
            continue
        done = 0
        for i in range(goals.shape[0]):
            if node_stages[k, i] == final[i] and (final[i] > 0 or node_cells[k, i] == goals[i]):
                done += 1
        left = info[k, H]
        if (
            best == NO
            or done > best_done
            or (done == best_done and (left < best_left or (left == best_left and depth[k] < best_depth)))
        ):
            best, best_done, best_left, best_depth = k, done, left, depth[k]
    return best


@njit(cache=True)
def backtrack(info, node, nodes):
    """The node ids from the root to ``node`` along the parents."""
    length = 0
    k = node
    while k != NO and length <= nodes:
        length += 1
        k = info[k, PARENT]
    out = np.empty(length, dtype=np.int64)
    k = node
    for a in range(length - 1, -1, -1):
        out[a] = k
        k = info[k, PARENT]
    return out
