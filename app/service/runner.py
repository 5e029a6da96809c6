"""The job runner: solves in the background, a bounded number at once, the rest waiting in a queue.

Each solve runs on its own event loop in a worker thread, so the loop's CPU work (decompositions, search)
never stalls the service's event loop; cancelling a job cancels that loop's task, which cancels its
outstanding planner calls. Every iteration is committed when it ends. Jobs left queued or running by a
process that died are queued again at the next start and resume after their last committed iteration.
"""

from __future__ import annotations

import asyncio
import logging
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Awaitable, Callable

from app.core import refine
from app.core.domain import parse_instance
from app.core.refine import IterationRecord, SolveConfig, SolveResult

from .events import JobEvents
from .models import JobStatus
from .repository import Repository

log = logging.getLogger("tensor_coord.runner")

STOP_TIMEOUT_SECONDS = 10.0


class ThreadedSolve:
    """One solve on a private event loop in the calling (worker) thread; ``cancel`` is thread-safe."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._cancelled = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._task: asyncio.Task | None = None

    def run(self, make_solve: Callable[[], Awaitable[SolveResult]]) -> SolveResult | None:
        """Run the solve to its end; None when it was cancelled."""
        return asyncio.run(self._main(make_solve))

    async def _main(self, make_solve: Callable[[], Awaitable[SolveResult]]) -> SolveResult | None:
        with self._lock:
            if self._cancelled:
                return None
            self._loop = asyncio.get_running_loop()
            self._task = asyncio.ensure_future(make_solve())
        try:
            return await self._task
        except asyncio.CancelledError:
            return None
        finally:
            with self._lock:
                self._loop = None

    def cancel(self) -> None:
        with self._lock:
            self._cancelled = True
            if self._loop is not None and self._task is not None:
                self._loop.call_soon_threadsafe(self._task.cancel)


@dataclass
class _Running:
    solve: ThreadedSolve = field(default_factory=ThreadedSolve)
    task: asyncio.Task | None = None
    cancel_requested: bool = False


def describe_failure(exc: BaseException) -> str:
    name = type(exc).__name__
    if isinstance(exc, NotImplementedError):
        return f"{name}: this solve method is not available in this version of the service ({exc or 'not implemented'})"
    return f"{name}: {exc}" if str(exc) else name


class JobRunner:
    def __init__(self, repository: Repository, events: JobEvents, *, max_concurrent_jobs: int, max_attempts: int):
        self.repository = repository
        self.events = events
        self.max_concurrent_jobs = max_concurrent_jobs
        self.max_attempts = max_attempts
        self._queue: asyncio.Queue[str] = asyncio.Queue()
        self._running: dict[str, _Running] = {}
        self._workers: list[asyncio.Task] = []
        self._executor = ThreadPoolExecutor(max_workers=max_concurrent_jobs, thread_name_prefix="solve")
        self._loop: asyncio.AbstractEventLoop | None = None

    # ------------------------------------------------------------ life cycle

    async def start(self) -> list[str]:
        """Queue the jobs a previous process left unfinished, start the workers; return the queued ids."""
        self._loop = asyncio.get_running_loop()
        pending = await asyncio.to_thread(self.repository.requeue_interrupted, self.max_attempts)
        for job_id in pending:
            self._queue.put_nowait(job_id)
        if pending:
            log.info("resuming %d unfinished job(s)", len(pending))
        self._workers = [asyncio.create_task(self._work()) for _ in range(self.max_concurrent_jobs)]
        return pending

    async def stop(self) -> None:
        """Interrupt running solves (they stay unfinished in the database and resume at the next start)."""
        for running in list(self._running.values()):
            running.solve.cancel()
        tasks = [r.task for r in self._running.values() if r.task is not None]
        if tasks:
            await asyncio.wait(tasks, timeout=STOP_TIMEOUT_SECONDS)
        for worker in self._workers:
            worker.cancel()
        await asyncio.gather(*self._workers, return_exceptions=True)
        self._executor.shutdown(wait=False, cancel_futures=True)

    # ------------------------------------------------------------ commands

    def submit(self, job_id: str) -> None:
        self._queue.put_nowait(job_id)

    @property
    def running(self) -> int:
        return len(self._running)

    @property
    def waiting(self) -> int:
        return self._queue.qsize()

    async def cancel(self, job_id: str) -> None:
        """Cancel a queued or running job; returns once it has stopped."""
        for _ in range(2):  # the job may be claimed by a worker between the two checks
            running = self._running.get(job_id)
            if running is not None:
                running.cancel_requested = True
                running.solve.cancel()
                if running.task is not None:
                    await asyncio.wait([running.task], timeout=STOP_TIMEOUT_SECONDS)
                return
            if await asyncio.to_thread(self.repository.cancel_if_queued, job_id):
                self.events.notify(job_id)
                return

    # ------------------------------------------------------------ work

    async def _work(self) -> None:
        while True:
            job_id = await self._queue.get()
            running = _Running()
            self._running[job_id] = running
            running.task = asyncio.create_task(self._run(job_id, running))
            try:
                await asyncio.wait([running.task])
            finally:
                self._running.pop(job_id, None)

    async def _run(self, job_id: str, running: _Running) -> None:
        job = await asyncio.to_thread(self.repository.claim, job_id)
        if job is None:  # cancelled or deleted while it waited
            return
        self.events.notify(job_id)
        try:
            instance = parse_instance(job.instance)
            config = SolveConfig.model_validate(job.config)
            done = await asyncio.to_thread(self.repository.iteration_records, job_id)
            if done:
                log.info("job %s resumes after iteration %d", job_id, done[-1].index)
            result = await self._loop.run_in_executor(
                self._executor, running.solve.run, self._solve_factory(job_id, instance, config, done)
            )
            if result is not None:
                await asyncio.to_thread(self.repository.record_result, job_id, result)
            elif running.cancel_requested:
                await asyncio.to_thread(self.repository.finish, job_id, JobStatus.cancelled)
            else:
                log.info("job %s interrupted by shutdown; it resumes at the next start", job_id)
        except Exception as exc:
            log.exception("job %s failed", job_id)
            await asyncio.to_thread(self.repository.finish, job_id, JobStatus.failed, describe_failure(exc))
        finally:
            self.events.notify(job_id)

    def _solve_factory(self, job_id: str, instance, config: SolveConfig, done: list[IterationRecord]):
        def commit(record: IterationRecord) -> None:  # runs in the solve's thread
            self.repository.add_iteration(job_id, record)
            self._loop.call_soon_threadsafe(self.events.notify, job_id)

        def make_solve():
            return refine.solve(instance, config, progress=commit, resume_from=done or None)

        return make_solve
