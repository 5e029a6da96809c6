"""lacam3's space-utilisation optimisation ("scatter", Okumura AAMAS 2024): before the search, each agent gets
a path to its goal at most ``margin`` steps longer than its distance, chosen among those to meet the fewest
other agents' paths (an A* over cells whose first key is the collisions, replanned agent by agent in random
order while the total falls). PIBT then tries the next cell of the agent's path first, whenever it stands on
it: agents spread over the map's parallel corridors instead of all taking the same shortest ones.

Collisions counted, as lacam3 does: another path at the same cell and time, one crossing the same edge the
other way, or one resting on its goal there by then. Only agents without pickups get a path. The result is a hash table
from (agent, cell) to the next cell, :func:`guide` reads it.

Cells are the problem's compact ids (its free cells, 0..F-1). Where the paths are is the occupancy table, one
row per (cell, time): the paths there then, and those leaving for each neighbour slot. Where cells x steps is
small (``DENSE_ROWS``) it is dense, read at row ``cell * steps + time``; on a big map (brc202d: 43k cells x 1070
steps) it is an open-addressing hash table with a row per (cell, time) a path passes, its size following the
paths (agents x path length), not the map (dense, it would take 2.4 billion entries on orz900d). There a cell's
times are consecutive slots from a hashed start, so the two rows a step's cost reads (the cell now and a step
before) are near each other.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from app.core.mapf.spacetime import _writable_cache

_writable_cache()

NO = -1
MARGIN = 10  # lacam3's default: steps a path may be longer than the agent's distance
_CHUNK = 256  # agents replanned between two looks at the deadline
# an occupancy table of at most this many rows (10 bytes each) is dense, one row per (cell, time): faster to read
# than a hashed one (random-64-64-10: 3687 cells x 124 steps)
DENSE_ROWS = 1 << 23


@njit(cache=True)
def _slot(key, mask):
    return (key * np.int64(-7046029254386353131)) >> np.int64(20) & mask


@njit(cache=True)
def guide(keys, values, agent, cell, ncells):
    """The next cell of ``agent``'s path from ``cell`` (NO when the path does not pass there)."""
    mask = keys.shape[0] - 1
    key = np.int64(agent) * ncells + cell
    slot = _slot(key, mask)
    while keys[slot] != NO:
        if keys[slot] == key:
            return values[slot]
        slot = (slot + 1) & mask
    return NO


_TIME_BITS = 21  # a hashed row's key: (cell << _TIME_BITS) | time (a time is below 2^21, as the distances)


@njit(cache=True)
def _find(keys, spread, cell, t):
    """The row of (cell, time t) in the occupancy table: row ``cell * spread + t`` of a dense one (``spread`` its
    steps), else (``spread`` 0) the row of its key in ``keys``, or the empty one where it would go."""
    if spread:
        return np.int64(cell) * spread + t
    mask = keys.shape[0] - 1
    key = (np.int64(cell) << _TIME_BITS) | t
    slot = (_slot(np.int64(cell), mask) + t) & mask
    while keys[slot] != NO and keys[slot] != key:
        slot = (slot + 1) & mask
    return slot


@njit(cache=True)
def _hashed_table(entries):
    """An empty hashed occupancy table with room for ``entries`` rows at a load of at most a half."""
    size = 2
    while size < 2 * entries:
        size *= 2
    return np.full(size, NO, dtype=np.int64), np.zeros((size, 5), dtype=np.int16)


@njit(cache=True)
def _rehashed(keys, counts, fill, room):
    """The hashed occupancy table again without its empty rows (paths replanned away), with room for ``room``
    more."""
    live = 0
    for slot in range(keys.shape[0]):
        if keys[slot] != NO and counts[slot, 0] != 0:
            live += 1
    new_keys, new_counts = _hashed_table(2 * (live + room))
    for slot in range(keys.shape[0]):
        if keys[slot] != NO and counts[slot, 0] != 0:
            target = _find(new_keys, 0, keys[slot] >> _TIME_BITS, keys[slot] & ((1 << _TIME_BITS) - 1))
            new_keys[target] = keys[slot]
            new_counts[target] = counts[slot]
    fill[0] = live
    return new_keys, new_counts


@njit(cache=True)
def _side(cell, other, neighbors, degree):
    """The slot of ``other`` among ``cell``'s neighbours."""
    for a in range(1, degree[cell]):
        if neighbors[cell, a] == other:
            return a
    return 0


@njit(cache=True)
def _enroll(path, length, keys, counts, spread, fill, resting, sign, neighbors, degree, steps):
    for t in range(length):
        slot = _find(keys, spread, path[t], t)
        if not spread and keys[slot] == NO:
            keys[slot] = (np.int64(path[t]) << _TIME_BITS) | t
            fill[0] += 1
        counts[slot, 0] += sign
        if t + 1 < length and path[t + 1] != path[t]:
            counts[slot, _side(path[t], path[t + 1], neighbors, degree)] += sign
    goal = path[length - 1]
    resting[goal] = length - 1 if sign > 0 else steps


@njit(cache=True)
def _cost(keys, counts, spread, resting, back, cell, t):
    """Collisions of moving from ``origin`` to ``cell`` arriving at time ``t``: another path there then, one
    coming the other way, or resting there by then."""
    hits = np.int64(counts[_find(keys, spread, cell, t), 0])  # an empty row counts nothing
    hits += counts[_find(keys, spread, cell, t - 1), back]
    if resting[cell] < t:
        hits += 1
    return hits


@njit(cache=True)
def _heap_push(heap, records, size, key, record):
    k = size
    heap[k], records[k] = key, record
    while k > 0:
        up = (k - 1) >> 1
        if heap[up] <= heap[k]:
            break
        heap[up], heap[k] = heap[k], heap[up]
        records[up], records[k] = records[k], records[up]
        k = up
    return size + 1


@njit(cache=True)
def _heap_pop(heap, records, size):
    record = records[0]
    size -= 1
    heap[0], records[0] = heap[size], records[size]
    k = 0
    while True:
        child = 2 * k + 1
        if child >= size:
            break
        if child + 1 < size and heap[child + 1] < heap[child]:
            child += 1
        if heap[k] <= heap[child]:
            break
        heap[k], heap[child] = heap[child], heap[k]
        records[k], records[child] = records[child], records[k]
        k = child
    return record, size


@njit(cache=True)
def _plan(
    i,
    start,
    goal,
    dist,
    row,
    margin,
    neighbors,
    degree,
    reverse,
    keys,
    counts,
    spread,
    resting,
    out,
    work,
):
    """Agent i's path of least collisions within its distance plus ``margin`` into ``out``: its length and
    collisions (length 0 when none is found)."""
    ncells = neighbors.shape[0]
    closed, parents, heap, records, rec_cell, rec_g, rec_hits, rec_parent = work
    bound = np.int64(dist[row, start]) + margin
    size, count = 0, 0
    rec_cell[0], rec_g[0], rec_hits[0], rec_parent[0] = start, 0, 0, NO
    count = 1
    size = _heap_push(heap, records, size, np.int64(dist[row, start]) * ncells + start, 0)
    used = 0
    found = NO
    while size > 0:
        record, size = _heap_pop(heap, records, size)
        v = rec_cell[record]
        if closed[v] != NO:
            continue
        closed[v] = record
        parents[used] = v
        used += 1
        if v == goal:
            found = record
            break
        g = rec_g[record]
        for a in range(1, degree[v]):
            u = neighbors[v, a]
            if u == start or closed[u] != NO:
                continue
            d = np.int64(dist[row, u])
            if d + g + 1 > bound:
                continue
            if count == rec_cell.shape[0] or size == heap.shape[0]:
                break  # out of room: this agent's search stops here
            hits = rec_hits[record] + _cost(keys, counts, spread, resting, reverse[v, a], u, g + 1)
            rec_cell[count], rec_g[count], rec_hits[count], rec_parent[count] = (
                u,
                g + 1,
                hits,
                record,
            )
            key = (hits << np.int64(42)) | ((g + 1 + d) << np.int64(21)) | u  # cells and f below 2^21
            size = _heap_push(heap, records, size, key, count)
            count += 1
    length, hits = 0, 0
    if found != NO:
        hits = rec_hits[found]
        r = found
        while r != NO:
            length += 1
            r = rec_parent[r]
        r = found
        for t in range(length - 1, -1, -1):
            out[t] = rec_cell[r]
            r = rec_parent[r]
    for k in range(used):
        closed[parents[k]] = NO
    return length, hits


@njit(cache=True)
def _round(
    order,
    starts,
    goals,
    dist,
    rows,
    margin,
    neighbors,
    degree,
    reverse,
    keys,
    counts,
    spread,
    fill,
    resting,
    steps,
    paths,
    lengths,
    work,
):
    """Every agent of ``order`` replanned around the others: the total of collisions of the new paths, and the
    occupancy table (grown when it filled up)."""
    out = np.empty(steps, dtype=np.int32)
    total = 0
    for i in order:
        if lengths[i] > 0:
            _enroll(paths[i], lengths[i], keys, counts, spread, fill, resting, -1, neighbors, degree, steps)
        length, hits = _plan(
            i,
            starts[i],
            goals[i],
            dist,
            rows[i],
            margin,
            neighbors,
            degree,
            reverse,
            keys,
            counts,
            spread,
            resting,
            out,
            work,
        )
        if length > 0:
            paths[i, :length] = out[:length]
            lengths[i] = length
        if lengths[i] > 0:
            if not spread and 2 * (fill[0] + lengths[i]) > keys.shape[0]:
                keys, counts = _rehashed(keys, counts, fill, 2 * steps * _CHUNK)
            _enroll(paths[i], lengths[i], keys, counts, spread, fill, resting, 1, neighbors, degree, steps)
        total += hits
    return total, keys, counts


@njit(cache=True)
def _table(paths, lengths, ncells):
    entries = 0
    for i in range(lengths.shape[0]):
        entries += max(lengths[i] - 1, 0)
    size = 1
    while size < 2 * entries + 2:
        size *= 2
    keys = np.full(size, NO, dtype=np.int64)
    values = np.full(size, NO, dtype=np.int32)
    mask = size - 1
    for i in range(lengths.shape[0]):
        for t in range(lengths[i] - 1):
            key = np.int64(i) * ncells + paths[i, t]
            slot = _slot(key, mask)
            while keys[slot] != NO and keys[slot] != key:
                slot = (slot + 1) & mask
            keys[slot] = key
            values[slot] = paths[i, t + 1]
    return keys, values


def occupancy_table(nfree: int, steps: int, entries: int) -> tuple[np.ndarray, np.ndarray, int]:
    """An empty occupancy table for paths of at most ``steps`` steps over ``nfree`` cells, ``entries`` steps in
    all: per row, the paths at a cell at a time, then those leaving it for each neighbour slot. Dense (its
    ``spread``, the steps) where that takes at most ``DENSE_ROWS`` rows, else hashed (spread 0, with its
    keys)."""
    if nfree * steps <= DENSE_ROWS:
        return np.full(1, NO, dtype=np.int64), np.zeros((nfree * steps, 5), dtype=np.int16), steps
    keys, counts = _hashed_table(entries)
    return keys, counts, 0


def _reverse_slots(neighbors: np.ndarray) -> np.ndarray:
    """Per cell and neighbour slot a: the slot of the cell among the neighbours of its a-th neighbour."""
    around = neighbors[np.maximum(neighbors, 0)]  # (F, 5, 5): the neighbours of each neighbour
    back = (around == np.arange(neighbors.shape[0])[:, None, None]).argmax(axis=2)
    return np.where(neighbors >= 0, back, 0).astype(np.int8)


def empty_guide() -> tuple[np.ndarray, np.ndarray]:
    """A table without any path (PIBT without scatter)."""
    return np.full(1, NO, dtype=np.int64), np.full(1, NO, dtype=np.int32)


def scatter(problem, seed: int, deadline: float, margin: int = MARGIN) -> tuple[np.ndarray, np.ndarray, int]:
    """The scatter's (agent, cell) -> next cell table for a :class:`app.core.mapf.lacam.LacamProblem` (compact
    cell ids) and its paths' collisions; rounds are run until their total stops falling or the deadline."""
    import time

    a = problem.arrays
    n, nfree = problem.n, problem.nfree
    plain = np.asarray(problem.npickups) == 0
    if not plain.any():
        return (*empty_guide(), 0)
    needed = np.asarray([problem.needed(i) for i in range(n)], dtype=np.int64)[plain]
    steps = int(needed.max()) + margin + 1
    # a row per step of every path, each at most ``margin`` longer than the agent's distance
    keys, counts, spread = occupancy_table(nfree, steps, int((needed + margin + 1).sum()))
    fill = np.zeros(1, dtype=np.int64)
    resting = np.full(nfree, steps, dtype=np.int64)
    paths = np.zeros((n, steps), dtype=np.int32)
    lengths = np.zeros(n, dtype=np.int64)
    room = 8 * nfree
    work = (
        np.full(nfree, NO, dtype=np.int64),
        np.empty(nfree, dtype=np.int64),
        np.empty(room, dtype=np.int64),
        np.empty(room, dtype=np.int64),
        np.empty(room, dtype=np.int64),
        np.empty(room, dtype=np.int64),
        np.empty(room, dtype=np.int64),
        np.empty(room, dtype=np.int64),
    )
    rows = a.rows[:, 0].copy()
    reverse = _reverse_slots(a.neighbors)
    starts, goals = a.starts.astype(np.int64), a.goals.astype(np.int64)
    agents = np.flatnonzero(plain)
    rng = np.random.default_rng(seed)
    last, rounds = None, 0
    while time.perf_counter() < deadline:
        # the collisions each agent's new path meets, summed: in the first round the agents planned early
        # meet only those before them, so rounds are compared from the second on (lacam3 runs at least two)
        total = 0
        order = rng.permutation(agents)
        for begin in range(0, order.size, _CHUNK):
            if time.perf_counter() >= deadline:
                break
            hits, keys, counts = _round(
                order[begin : begin + _CHUNK],
                starts,
                goals,
                a.dist,
                rows,
                margin,
                a.neighbors,
                a.degree,
                reverse,
                keys,
                counts,
                spread,
                fill,
                resting,
                steps,
                paths,
                lengths,
                work,
            )
            total += hits
        rounds += 1
        if total == 0 or (last is not None and total >= last):
            break
        last = total if rounds >= 2 else None
    table_keys, values = _table(paths, lengths, nfree)
    return table_keys, values, int(total) if rounds else 0
