"""CPU-heavy analyses off the event loop: a pool of worker processes (or one thread when configured so).

The workers are children as ``processes`` describes: lower priority, ended with the server."""

from __future__ import annotations

import asyncio
import json
from concurrent.futures import Executor, ProcessPoolExecutor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from app.core.analysis import analyze
from app.core.domain import DomainError, parse_instance

from .processes import Lifeline, prepare_child, process_context


def analyze_to_json(plans: Any, instance: dict | None, params: dict[str, Any]) -> bytes:
    """The core analysis encoded as JSON here, in the worker (big analyses are megabytes of JSON, which
    would stall the server's event loop). Raises DomainError for bad input; a ValueError of the numerics
    (such as Tucker ranks larger than the tensor) is bad input in ``params``."""
    try:
        parsed = parse_instance(instance, "instance") if instance is not None else None
        return analyze(plans, parsed, **params).model_dump_json().encode()
    except DomainError:
        raise
    except ValueError as exc:
        raise DomainError("params", str(exc)) from None


def _warm_up() -> None:
    """Nothing: submitting it starts a worker process (which imports this module and the core)."""




class AnalysisTimeout(DomainError):
    """An analysis ran past its time limit: its worker was stopped."""


class AnalysisPool:
    def __init__(self, workers: int, timeout: float | None = None):
        self.workers = workers
        self.timeout = timeout
        self._lifeline: Lifeline | None = None
        self._executor = self._make_executor()

    def _make_executor(self) -> Executor:
        if self.workers == 0:
            return ThreadPoolExecutor(max_workers=1, thread_name_prefix="analysis")
        context = process_context()
        self._lifeline = Lifeline(context)
        return ProcessPoolExecutor(
            max_workers=self.workers, mp_context=context, initializer=prepare_child, initargs=(self._lifeline.child_end,)
        )

    def warm_up(self) -> None:
        """Start the worker processes now rather than on the first request."""
        for _ in range(max(self.workers, 1)):
            self._executor.submit(_warm_up)

    async def analyze(self, plans: Any, instance: dict | None, params: dict[str, Any]) -> dict[str, Any]:
        """The Analysis as JSON data; raises DomainError for bad input."""
        return json.loads(await self.analyze_json(plans, instance, params))

    async def analyze_json(self, plans: Any, instance: dict | None, params: dict[str, Any]) -> bytes:
        """The Analysis JSON document, encoded (the cheapest way to send it on); raises DomainError for bad input."""
        try:
            return await self._run(plans, instance, params)
        except BrokenProcessPool:  # a worker died (e.g. killed, or stopped for another's time limit): once more
            self._restart()
            return await self._run(plans, instance, params)

    async def _run(self, plans: Any, instance: dict | None, params: dict[str, Any]):
        future = asyncio.get_running_loop().run_in_executor(self._executor, analyze_to_json, plans, instance, params)
        try:
            return await asyncio.wait_for(future, self.timeout)
        except TimeoutError:
            if self.workers:  # a thread cannot be stopped; worker processes can
                self._restart()
            raise AnalysisTimeout(
                "plans", f"the analysis took longer than {self.timeout:g} s (TENSORCOORD_ANALYSIS_TIMEOUT); plans "
                "whose agents use many distinct actions have a large CP rank, which is slow to search") from None

    def _restart(self) -> None:
        self.close()
        self._executor = self._make_executor()

    def close(self) -> None:
        self._executor.shutdown(wait=False, cancel_futures=True)
        if self._lifeline is not None:
            self._lifeline.close()
