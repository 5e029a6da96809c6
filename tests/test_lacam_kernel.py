"""The compiled PIBT successor against a plain-Python reference of the same algorithm (and the same random
numbers), and the properties every successor must have: one move or wait per agent, no vertex or swap
conflict, the pinned agents where they were pinned."""

import time

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_lacam import small_instances

from app.core.domain import parse_instance
from app.core.instances import load_shipped_movingai
from app.core.mapf import lacam
from app.core.mapf import lacam_kernel as kernel
from app.core.mapf.lacam import Lacam, LacamProblem, successor

_MASK = (1 << 64) - 1
NO = -1


class SplitMix64:
    """The compiled search's generator, in Python."""

    def __init__(self, seed: int):
        self.state = int(kernel.seeded(seed)[0])

    def __call__(self) -> float:
        self.state = (self.state + 0x9E3779B97F4A7C15) & _MASK
        x = self.state
        x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _MASK
        x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _MASK
        x ^= x >> 31
        return (x >> 11) * (1.0 / 9007199254740992.0)


def reference_step(p: LacamProblem, cells, stages, order, pinned, rnd):
    """PIBT with lacam3's swap and LaCAM's constraints, recursive, on lists (as the search did in Python)."""
    n = p.n
    now, nxt = [NO] * p.ncells, [NO] * p.ncells
    to = [NO] * n
    for i, c in enumerate(cells):
        now[c] = i
    for i, v in pinned:
        if nxt[v] != NO:
            return None
        j = now[v]
        if j != NO and j != i and to[j] == cells[i]:
            return None
        to[i] = v
        nxt[v] = i

    def pull_options(puller, pusher):
        count, last = 0, NO
        for u in p.adjacent[puller]:
            if u == pusher or (p.dead_end[u] and now[u] != NO and p.goals[now[u]] == u):
                continue
            count += 1
            last = u
        return count, last

    def required(pusher, puller, v_pusher, v_puller):
        to_pusher = p.distances(pusher, stages[pusher])
        while to_pusher[v_puller] < to_pusher[v_pusher]:
            count, onward = pull_options(v_puller, v_pusher)
            if count >= 2:
                return False
            if count == 0:
                break
            v_pusher, v_puller = v_puller, onward
        to_puller = p.distances(puller, stages[puller])
        return to_puller[v_pusher] < to_puller[v_puller] and (
            to_pusher[v_pusher] == 0 or to_pusher[v_puller] < to_pusher[v_pusher]
        )

    def possible(v_pusher, v_puller):
        origin = v_pusher
        while v_puller != origin:
            count, onward = pull_options(v_puller, v_pusher)
            if count >= 2:
                return True
            if count == 0:
                return False
            v_pusher, v_puller = v_puller, onward
        return False

    def partner(i, best):
        here = cells[i]
        j = now[best]
        # as lacam3: the agent in the way is a partner only while it has not moved (else the clear operation)
        if j != NO and j != i and to[j] == NO and required(i, j, here, cells[j]) and possible(cells[j], here):
            return j
        if best != here:
            for u in p.adjacent[here]:
                k = now[u]
                if k != NO and best != cells[k] and required(k, i, here, best) and possible(best, here):
                    return k
        return NO

    def push(i):
        here = cells[i]
        table = p.distances(i, stages[i])
        options = sorted(p.neighbors[here], key=lambda v: table[v] + rnd())
        mate = partner(i, options[0])
        if mate != NO:
            options.reverse()
        for k, v in enumerate(options):
            if nxt[v] != NO:
                continue
            j = now[v]
            if j != NO and to[j] == here:
                continue
            to[i] = v
            nxt[v] = i
            if j != NO and j != i and to[j] == NO and not push(j):
                continue
            if k == 0 and mate != NO and to[mate] == NO and nxt[here] == NO:
                nxt[here] = mate
                to[mate] = here
            return True
        to[i] = here
        nxt[here] = i
        return False

    for i in order:
        if to[i] == NO and not push(i):
            return None
    return to


@st.composite
def configurations(draw):
    """An instance, a configuration of it (cell and stage per agent), PIBT's order, some agents pinned to a
    cell around them (the deepest constraint first, as the search passes them) and a seed."""
    instance = draw(small_instances())
    problem = LacamProblem(instance)
    free = [c for c in range(problem.ncells) if problem.index.free[c]]
    cells = draw(st.permutations(free))[: problem.n]
    stages = [draw(st.integers(0, problem.final[i])) for i in range(problem.n)]
    order = draw(st.permutations(range(problem.n)))
    pinned_agents = draw(st.lists(st.sampled_from(range(problem.n)), unique=True, max_size=problem.n))
    pinned = [(i, draw(st.sampled_from(problem.neighbors[cells[i]]))) for i in pinned_agents]
    return problem, list(cells), stages, list(order), pinned, draw(st.integers(0, 2**32))


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(configurations())
def test_the_compiled_successor_is_the_reference_one(case):
    problem, cells, stages, order, pinned, seed = case
    expected = reference_step(problem, cells, stages, order, pinned, SplitMix64(seed))
    assert successor(problem, cells, stages, order, pinned, seed=seed) == expected


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(configurations())
def test_a_successor_moves_everyone_at_most_one_cell_without_conflicts_and_keeps_the_pins(case):
    problem, cells, stages, order, pinned, seed = case
    following = successor(problem, cells, stages, order, pinned, seed=seed)
    pinned_cells = [v for _, v in pinned]
    pinned_swap = any(cells[i] == v and cells[j] == u for i, u in pinned for j, v in pinned if i != j)
    if len(set(pinned_cells)) < len(pinned_cells) or pinned_swap:
        assert following is None  # the constraints themselves collide
    if following is None:
        return
    assert all(v in problem.neighbors[c] for c, v in zip(cells, following))
    assert len(set(following)) == problem.n  # no vertex conflict
    where = {c: i for i, c in enumerate(cells)}
    for i, v in enumerate(following):
        j = where.get(v)
        assert j is None or j == i or following[j] != cells[i]  # no swap
    assert all(following[i] == v for i, v in pinned)


def test_without_constraints_pibt_moves_everyone_toward_its_goal_on_an_open_grid():
    """Four agents on an empty 4x4 grid, goals two cells away and not in each other's way: one step brings
    each one cell closer."""
    instance = parse_instance(
        {
            "name": "open",
            "horizon": 6,
            "grid": {"width": 4, "height": 4},
            "agents": [{"id": f"a{k}", "start": [0, k], "goal": [2, k]} for k in range(4)],
        }
    )
    problem = LacamProblem(instance)
    following = successor(problem, problem.starts, [0] * 4, [0, 1, 2, 3], [])
    assert following == [c + 1 for c in problem.starts]


def test_the_search_grows_its_arrays_without_changing_its_result(monkeypatch):
    """The first solution on warehouse-10-20-10-2-1 with 200 agents takes more nodes than a search holds at
    first (64 rows here): its arrays and hash table are grown on the way, and it finds what a search with room to spare
    from the start finds."""
    problem = LacamProblem(load_shipped_movingai("warehouse-10-20-10-2-1", 200))
    monkeypatch.setattr(lacam, "_FIRST_ROWS", 64)
    search = Lacam(problem, seed=0)
    first_rows = search.node_cells.shape[0]
    found = search.run(time.perf_counter() + 60.0, anytime=False)
    assert found is not None and search.nodes > first_rows
    monkeypatch.setattr(lacam, "_FIRST_ROWS", 4096)
    roomy = Lacam(problem, seed=0)
    assert roomy.node_cells.shape[0] == 4096
    again = roomy.run(time.perf_counter() + 60.0, anytime=False)
    assert (again[0] == found[0]).all() and (again[1] == found[1]).all()


class TickingClock:
    """``time`` for :mod:`app.core.mapf.lacam` whose clock moves ``tick`` seconds at each reading."""

    def __init__(self, tick: float):
        self.now, self.tick = 0.0, tick

    def perf_counter(self) -> float:
        self.now += self.tick
        return self.now


def test_monte_carlo_generation_gives_way_when_the_first_solution_would_not_come_in_time(monkeypatch):
    """Each call of the compiled search takes a tenth of a second on this clock: with 1000 s left the search keeps
    3 PIBT steps per successor to its solution; with 4 s left, less than the steps the slowest agent still needs
    take at that speed, it goes on with one."""
    problem = LacamProblem(load_shipped_movingai("warehouse-10-20-10-2-1", 200))
    calls = []
    compiled = kernel.run_lacam

    def recording(*args):
        calls.append(args[-1])  # PIBT steps per successor
        return compiled(*args)

    monkeypatch.setattr(kernel, "run_lacam", recording)
    for seconds_left in (1000.0, 4.0):
        clock = TickingClock(0.1)
        monkeypatch.setattr(lacam, "time", clock)
        calls.clear()
        found = Lacam(problem, seed=0).run(clock.now + seconds_left, anytime=False)
        if seconds_left > 100:
            assert found is not None and set(calls) == {3}
        else:  # its first call runs 16 iterations, in the time of one: the next ones show the speed
            assert found is None and calls[0] == 3 and calls[-1] == 1 and calls == sorted(calls, reverse=True)
