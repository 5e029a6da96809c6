"""CPU-heavy work off the server process: pools of worker processes (or one thread when configured so) for
analyses and for figures.

The workers are children as ``processes`` describes: lower priority, ended with the server. The functions
they run take and return plain data and give back encoded JSON: decoding, validating, computing and encoding
all happen in the worker, so the server's event loop only passes bytes on (pure-Python work in a thread of
the server would still hold its interpreter lock and stall the loop)."""

from __future__ import annotations

import asyncio
import functools
import time
from collections.abc import Callable
from concurrent.futures import Executor, Future, ProcessPoolExecutor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any

import orjson

from app.api_models import Detail
from app.core.domain import DEFAULT_LIMITS, DomainError, Instance, Limits, parse_instance, parse_joint_plan
from app.core.models import Analysis, Conflict, RepairReport
from app.core.tensor.analysis import analyze
from app.service import figures
from app.service.models import IterationSummary
from app.service.processes import Lifeline, prepare_child, process_context


def analyze_to_json(
    plans: Any,
    instance: dict | None,
    params: dict[str, Any],
    detail: Detail = "default",
    limits: Limits | None = DEFAULT_LIMITS,
) -> bytes:
    """The core analysis encoded as JSON here, in the worker (big analyses are megabytes of JSON, which
    would stall the server's event loop), with its CP factors for ``detail="full"`` only. Raises DomainError
    for bad input; a ValueError of the numerics (such as Tucker ranks larger than the tensor) is bad input in
    ``params``. ``limits=None`` for a stored job's plans, checked before."""
    return _analysis(plans, instance, params, detail == "full", limits).model_dump_json().encode()


def _analysis(
    plans: Any, instance: dict | None, params: dict[str, Any], cp_factors: bool, limits: Limits | None
) -> Analysis:
    try:
        parsed = parse_instance(instance, "instance", limits) if instance is not None else None
        return analyze(parse_joint_plan(plans, parsed, limits=limits), parsed, cp_factors=cp_factors, **params)
    except DomainError:
        raise
    except ValueError as exc:
        raise DomainError("params", str(exc)) from None


def analysis_figures_to_json(
    plans: Any, instance: dict | None, params: dict[str, Any], limits: Limits = DEFAULT_LIMITS
) -> bytes:
    """The body of POST /figures/analyze, encoded: the analysis, its exact conflicts, the agents' colours and
    every figure of the joint plan."""
    analysis = _analysis(plans, instance, params, False, limits)  # no figure draws the CP factors
    parsed = parse_instance(instance, "instance", limits) if instance is not None else None
    built = figures.all_figures(analysis, parsed)
    built["convergence"] = {"error": "a single joint plan has no iterations: convergence is shown for runs"}
    document = analysis.model_dump(mode="json")
    return figures.encode_json(
        {
            "analysis": document,
            "conflicts": document["conflicts"],
            "agent_colors": figures.agent_colors(analysis.agent_ids),
            "figures": built,
        }
    )


@functools.lru_cache(maxsize=2)
def _stored_analysis(document: bytes) -> Analysis:
    """A stored Analysis, validated once per worker: the panels of one iteration come in a burst and a 200-agent
    analysis takes longer to validate than to draw (stored analyses never change, so their bytes are the key)."""
    return Analysis.model_validate_json(document)


@functools.lru_cache(maxsize=4)
def _stored_instance(document: bytes) -> Instance:
    """A job's instance, parsed once per worker (hundreds of agents take tens of milliseconds to check)."""
    return parse_instance(orjson.loads(document), limits=None)


def figure_to_json(
    name: str,
    analysis: bytes | None,
    instance: dict,
    summaries: list[dict],
    repair: dict | None,
    selected: int | None,
    agent: str | None = None,
    history: list[tuple[int, list[dict]]] | None = None,
) -> bytes:
    """One figure of a stored run, encoded. ``analysis`` is the stored Analysis JSON as read from the database
    (validated here, in the worker); ``history`` the stored iterations' exact conflicts. Raises FigureError when
    the data cannot make the figure."""
    inputs = figures.FigureInputs(
        analysis=_stored_analysis(analysis) if analysis is not None else None,
        instance=_stored_instance(figures.encode_json(instance)),
        iterations=[IterationSummary.model_validate(s) for s in summaries],
        selected=selected,
        repair=RepairReport.model_validate(repair) if repair else None,
        agent=agent,
        history=[
            (number, [Conflict.model_validate(c) for c in conflicts or []]) for number, conflicts in history or []
        ],
    )
    return figures.encode_json(figures.build_figure(name, inputs))


_STARTER = ThreadPoolExecutor(max_workers=1, thread_name_prefix="worker-start")


def _warm_up() -> None:
    """Nothing: submitting it starts a worker process (which imports this module and the core)."""


class AnalysisTimeout(DomainError):
    """An analysis ran past its time limit: its worker was stopped."""


class AnalysisPool:
    """Worker processes for one kind of work; ``timeout`` bounds the computing time of one call (time spent
    waiting for a free worker does not count).

    ``observe(seconds, outcome)``, when given, hears of every analysis: ``ok``, ``invalid`` or ``timeout``."""

    def __init__(self, workers: int, timeout: float | None = None, observe: Callable[[float, str], None] | None = None):
        self.workers = workers
        self.timeout = timeout
        self.observe = observe
        self._lifeline: Lifeline | None = None
        self._starting: list[Future] = []
        self._executor = self._make_executor()
        self._free = asyncio.Semaphore(max(workers, 1))

    def _make_executor(self) -> Executor:
        if self.workers == 0:
            return ThreadPoolExecutor(max_workers=1, thread_name_prefix="analysis")
        context = process_context()
        self._lifeline = Lifeline(context)
        return ProcessPoolExecutor(
            max_workers=self.workers,
            mp_context=context,
            initializer=prepare_child,
            initargs=(self._lifeline.child_end,),
        )

    def warm_up(self) -> None:
        """Start the worker processes now rather than on the first request, from a thread: the first worker
        of the server also starts the fork server, which imports the core first (seconds), and the server
        answers meanwhile (a call waits for the workers, see :meth:`_started`)."""
        executor, count = self._executor, max(self.workers, 1)

        def start_workers() -> None:
            for started in [executor.submit(_warm_up) for _ in range(count)]:
                started.result()

        self._starting = [_STARTER.submit(start_workers)]

    async def analyze_json(
        self,
        plans: Any,
        instance: dict | None,
        params: dict[str, Any],
        detail: Detail = "default",
        limits: Limits | None = DEFAULT_LIMITS,
    ) -> bytes:
        """The Analysis JSON document (CP factors with ``detail="full"``), encoded (the cheapest way to send it
        on); raises DomainError for bad input. ``limits=None`` for a stored job's plans, checked before."""
        started = time.perf_counter()
        outcome = "invalid"
        try:
            document = await self.run(analyze_to_json, plans, instance, params, detail, limits)
            outcome = "ok"
            return document
        except AnalysisTimeout:
            outcome = "timeout"
            raise
        finally:
            if self.observe is not None:
                self.observe(time.perf_counter() - started, outcome)

    async def run(self, function: Callable[..., bytes], *args: Any) -> bytes:
        """``function(*args)`` in a worker, once a worker is free; what it raises is raised here."""
        async with self._free:
            try:
                return await self._run(function, args)
            except BrokenProcessPool:  # a worker died (e.g. killed, or stopped for another's time limit): once more
                self._restart()
                return await self._run(function, args)

    async def _run(self, function: Callable[..., bytes], args: tuple):
        await self._started()
        future = asyncio.get_running_loop().run_in_executor(self._executor, function, *args)
        try:
            return await asyncio.wait_for(future, self.timeout)
        except TimeoutError:
            if self.workers:  # a thread cannot be stopped; worker processes can
                self._restart()
            raise AnalysisTimeout(
                "plans",
                f"the analysis took longer than {self.timeout:g} s (TENSORCOORD_ANALYSIS_TIMEOUT); plans "
                "whose agents use many distinct actions have a large CP rank, which is slow to search",
            ) from None

    async def _started(self) -> None:
        """Wait until the worker processes have started: their start-up is not part of a call's time limit."""
        if not all(future.done() for future in self._starting):
            await asyncio.wait([asyncio.wrap_future(future) for future in self._starting])

    def _restart(self) -> None:
        self.close()
        self._executor = self._make_executor()
        self.warm_up()

    def close(self) -> None:
        self._executor.shutdown(wait=False, cancel_futures=True)
        if self._lifeline is not None:
            self._lifeline.close()
