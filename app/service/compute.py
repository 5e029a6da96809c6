"""CPU-heavy work off the server process: pools of worker processes (or one thread when configured so) for
analyses and for figures.

The workers are children as ``processes`` describes: lower priority, ended with the server. The functions
they run take and return plain data and give back encoded JSON: decoding, validating, computing and encoding
all happen in the worker, so the server's event loop only passes bytes on (pure-Python work in a thread of
the server would still hold its interpreter lock and stall the loop)."""

from __future__ import annotations

import asyncio
import functools
import gzip
import itertools
import time
import zlib
from collections import OrderedDict
from collections.abc import Awaitable, Callable, Coroutine
from concurrent.futures import Executor, Future, ProcessPoolExecutor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any

import orjson

from app.api_models import Detail
from app.core.domain import DEFAULT_LIMITS, DomainError, Instance, Limits, parse_instance, parse_joint_plan
from app.core.models import Analysis, RepairReport
from app.core.tensor.analysis import analyze
from app.service import figures
from app.service.models import IterationSummary
from app.service.processes import Lifeline, prepare_child, process_context
from app.service.repository import StoredInstance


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


@functools.lru_cache(maxsize=4)
def _stored_instance(document: bytes) -> Instance:
    """A job's instance, read once per worker."""
    return figures.stored_instance(document)


AnalysisKey = tuple[str, str]  # (job id, version): one stored analysis, which never changes
FieldKey = tuple[str, str, str]  # (job id, version, field name)


class FieldsMissing(Exception):  # noqa: N818 (a request for more, not an error)
    """This worker has not read these fields of stored analyses yet: read them and call again with them."""

    def __init__(self, fields: list[FieldKey]):
        super().__init__(fields)
        self.fields = fields


# Fields of stored analyses, the last few kept: the panels of one iteration come in a burst and share fields (the
# grid's positions, the matrices' actions, the conflicts), and a stored analysis never changes. A field is kept as
# its text (a _Text) until a figure reads it, then decoded: the light fields come with the first figure's, for the
# panels that follow, and decoding them all (the Tucker factors of 10,000 agents among them) took that figure
# a tenth of a second.
_FIELDS: OrderedDict[FieldKey, Any] = OrderedDict()
_FIELDS_KEPT = 48
_DOCUMENTS: OrderedDict[tuple, bytes] = OrderedDict()  # compressed figures of stored analyses (see figure_to_gzip)
_DOCUMENTS_KEPT = 16


@dataclass(frozen=True)
class _Text:
    text: bytes


_ABSENT = object()


def _decoded(wanted: list[FieldKey], texts: dict[FieldKey, bytes]) -> dict[FieldKey, Any]:
    """The ``wanted`` fields decoded: kept from before, or from ``texts``; raises FieldsMissing for those in
    neither. Every field of ``texts`` is kept."""
    missing = [field for field in wanted if field not in _FIELDS and field not in texts]
    if missing:
        raise FieldsMissing(missing)
    decoded = {field: _field(field, texts) for field in wanted}
    for field, text in texts.items():
        if field not in _FIELDS:
            _keep(field, _Text(text))
    return decoded


def _field(field: FieldKey, texts: dict[FieldKey, bytes]) -> Any:
    value = _FIELDS.get(field, _ABSENT)
    if value is _ABSENT or isinstance(value, _Text):
        job_id, version, name = field
        n_agents = len(_field((job_id, version, "agent_ids"), texts)) if name in figures.ARRAY_FIELDS else 0
        value = figures.decode_field(name, texts[field] if value is _ABSENT else value.text, n_agents)
    _keep(field, value)
    return value


def _keep(field: FieldKey, value: Any) -> None:
    _FIELDS[field] = value
    _FIELDS.move_to_end(field)
    while len(_FIELDS) > _FIELDS_KEPT:
        _FIELDS.popitem(last=False)


def figure_fields(
    name: str, agent: str | None, analysis: AnalysisKey | None, history: list[tuple[int, AnalysisKey]]
) -> list[FieldKey]:
    """The stored fields the figure ``name`` reads: those of its analysis, and the exact conflicts of every
    iteration in ``history`` when it counts them."""
    spec = figures.FIGURES[name]
    wanted = [(*analysis, field) for field in spec.fields(agent)] if analysis else []
    if spec.history:
        wanted += [(*key, "conflicts") for _, key in history]
    return wanted


def fields_to_read(
    name: str, agent: str | None, analysis: AnalysisKey | None, history: list[tuple[int, AnalysisKey]]
) -> list[FieldKey]:
    """What to read for a worker that lacks fields of the figure ``name``: all of them, for whichever worker
    runs the figure next, and the light fields of its analysis, which the other panels read."""
    light = [(*analysis, field) for field in figures.LIGHT_READS] if analysis else []
    return list(dict.fromkeys([*figure_fields(name, agent, analysis, history), *light]))


def figure_to_gzip(
    name: str,
    analysis: AnalysisKey | None,
    history: list[tuple[int, AnalysisKey]],
    texts: dict[FieldKey, bytes],
    instance: bytes,
    summaries: list[dict],
    repair: dict | None,
    selected: int | None,
    agent: str | None = None,
) -> bytes:
    """One figure of a stored run, encoded and gzip-compressed (here, in the worker: a 10,000-agent grid is 2 MB
    of JSON, whose compression cost the server a tenth to a quarter of a second per request). ``analysis`` names
    the stored analysis the figure draws (None for a figure without one), ``history`` every stored iteration's
    (number, analysis); ``texts`` are fields of them as stored JSON, read for this call: raises FieldsMissing,
    naming them, for the fields the figure reads (:func:`figure_fields`) that this worker has neither been given
    nor kept. ``instance`` is the job's instance JSON (empty for a figure that does not draw it). Raises
    FigureError when the data cannot make the figure.

    A figure of a stored analysis depends on nothing else that changes (the analysis' key names one version of
    it), so the last few are kept, compressed, and served again as they are."""
    kept = None
    if analysis is not None and not summaries:
        kept = (name, analysis, tuple(history), selected, agent, orjson.dumps(repair))
        if kept in _DOCUMENTS:
            _DOCUMENTS.move_to_end(kept)
            return _DOCUMENTS[kept]
    with figures.garbage_collector_held():
        inputs = figure_inputs(name, analysis, history, texts, instance, summaries, repair, selected, agent)
        encoded = figures.encode_json(figures.build_figure(name, inputs))
    # level 1: 4 times smaller, in a sixth of the time level 6 takes, for a figure compressed once and kept
    document = gzip.compress(encoded, compresslevel=1, mtime=0)
    if kept is not None:
        _DOCUMENTS[kept] = document
        while len(_DOCUMENTS) > _DOCUMENTS_KEPT:
            _DOCUMENTS.popitem(last=False)
    return document


def figure_inputs(
    name: str,
    analysis: AnalysisKey | None,
    history: list[tuple[int, AnalysisKey]],
    texts: dict[FieldKey, bytes],
    instance: bytes,
    summaries: list[dict],
    repair: dict | None,
    selected: int | None,
    agent: str | None = None,
) -> figures.FigureInputs:
    """What :func:`figure_to_gzip` builds the figure from, decoded."""
    decoded = _decoded(figure_fields(name, agent, analysis, history), texts)
    fields = {field[2]: value for field, value in decoded.items() if analysis and field[:2] == analysis}
    spec = figures.FIGURES[name]
    return figures.FigureInputs(
        analysis=figures.stored_analysis(fields) if spec.analysis else None,
        instance=_stored_instance(instance) if spec.instance else None,
        iterations=[IterationSummary.model_validate(s) for s in summaries],
        selected=selected,
        repair=RepairReport.model_validate(repair) if repair else None,
        agent=agent,
        history=[(number, decoded[(*key, "conflicts")] or []) for number, key in history] if spec.history else [],
    )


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


class KeptInstances:
    """The stored instances of the last ``kept`` jobs whose figures were asked for, by (job id, creation time):
    a job's instance never changes, and reading and parsing a 10,000-agent one cost every figure request tens of
    milliseconds, and more in the garbage collections its objects set off."""

    def __init__(self, kept: int = 8):
        self.kept = kept
        self._instances: OrderedDict[tuple[str, str], StoredInstance] = OrderedDict()

    async def get(
        self, key: tuple[str, str], read: Callable[[], Awaitable[StoredInstance | None]]
    ) -> StoredInstance | None:
        """The instance kept under ``key``, else ``read()`` and kept (None, for no such job, is not kept)."""
        if key in self._instances:
            self._instances.move_to_end(key)
            return self._instances[key]
        found = await read()
        if found is not None:
            self._instances[key] = found
            while len(self._instances) > self.kept:
                self._instances.popitem(last=False)
        return found


class FigurePool:
    """The figure workers: ``workers`` processes (or one thread for 0), where the calls for one stored analysis
    always go to the same one, which keeps what it decoded of it (see :func:`figure_to_gzip`); calls for no
    analysis take turns. ``instances`` keeps the jobs' instances in the server."""

    def __init__(self, workers: int, timeout: float | None = None):
        self._pools = [AnalysisPool(1 if workers else 0, timeout) for _ in range(max(workers, 1))]
        self._turn = itertools.count()
        self.instances = KeptInstances()
        self._building: set[asyncio.Task] = set()

    def start(self, work: Coroutine[Any, Any, None]) -> None:
        """Run ``work`` (figures built ahead of their requests) in the background; closing the pool cancels it."""
        task = asyncio.get_running_loop().create_task(work)
        self._building.add(task)
        task.add_done_callback(self._building.discard)

    def warm_up(self) -> None:
        for pool in self._pools:
            pool.warm_up()

    async def run(self, key: AnalysisKey | None, function: Callable[..., bytes], *args: Any) -> bytes:
        """``function(*args)`` in the worker of the stored analysis ``key``."""
        shard = next(self._turn) if key is None else zlib.crc32("\0".join(key).encode())
        return await self._pools[shard % len(self._pools)].run(function, *args)

    def close(self) -> None:
        for task in self._building:
            task.cancel()
        for pool in self._pools:
            pool.close()
