"""The job runner: solves in the background, a bounded number at once, the rest waiting in a queue.

Each solve runs in a child process (``solve_process.run_job``), which commits every iteration when it
ends and reports each commit through a pipe; the runner turns those reports into notifications for the
event streams. Cancelling a job kills its process, which stops its outstanding planner calls at once.
Jobs left queued or running by a process that died are queued again at the next start and resume after
their last committed iteration.
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess

from app.core.planners import LLMEnvironment

from .events import JobEvents
from .logs import job_id_var
from .models import JobStatus
from .processes import Lifeline, process_context
from .repository import Repository
from .solve_process import run_job

log = logging.getLogger("tensor_coord.runner")

STOP_TIMEOUT_SECONDS = 10.0


@dataclass
class _Running:
    task: asyncio.Task | None = None
    process: BaseProcess | None = None
    cancel_requested: bool = False

    def kill(self) -> None:
        if self.process is not None and self.process.is_alive():
            self.process.kill()


class JobRunner:
    def __init__(self, repository: Repository, events: JobEvents, *, database_url: str,
                 max_concurrent_jobs: int, max_attempts: int, llm_budget_directory: str | None = None):
        self.repository = repository
        self.llm_budget_directory = llm_budget_directory  # the LLM request budget of every solve it starts
        self.events = events
        self.database_url = database_url
        self.max_concurrent_jobs = max_concurrent_jobs
        self.max_attempts = max_attempts
        self._context = process_context()
        self._lifeline = Lifeline(self._context)
        self._queue: asyncio.Queue[str] = asyncio.Queue()
        self._running: dict[str, _Running] = {}
        self._workers: list[asyncio.Task] = []
        self._stopping = False

    # ------------------------------------------------------------ life cycle

    async def start(self) -> list[str]:
        """Queue the jobs a previous process left unfinished, start the workers; return the queued ids."""
        pending = await asyncio.to_thread(self.repository.requeue_interrupted, self.max_attempts)
        for job_id in pending:
            self._queue.put_nowait(job_id)
        if pending:
            log.info("resuming %d unfinished job(s)", len(pending))
        self._workers = [asyncio.create_task(self._work()) for _ in range(self.max_concurrent_jobs)]
        return pending

    async def stop(self) -> None:
        """Stop the running solves; they stay unfinished in the database and resume at the next start."""
        self._stopping = True
        for running in list(self._running.values()):
            running.kill()
        tasks = [r.task for r in self._running.values() if r.task is not None]
        if tasks:
            await asyncio.wait(tasks, timeout=STOP_TIMEOUT_SECONDS)
        for worker in self._workers:
            worker.cancel()
        await asyncio.gather(*self._workers, return_exceptions=True)
        self._lifeline.close()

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
                running.kill()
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
        job_id_var.set(job_id)  # this task's log lines name the job
        if self._stopping or await asyncio.to_thread(self.repository.claim, job_id) is None:
            return  # shutting down, or cancelled or deleted while it waited
        self.events.notify(job_id)
        try:
            receiver, sender = self._context.Pipe(duplex=False)
            running.process = self._context.Process(
                target=run_job,
                args=(job_id, self.database_url, sender, self._lifeline.child_end,
                      LLMEnvironment.read(budget_directory=self.llm_budget_directory)),
                name=f"solve-{job_id[:8]}", daemon=True,
            )
            await asyncio.to_thread(running.process.start)
            sender.close()
            if running.cancel_requested or self._stopping:
                running.kill()
            await self._follow(job_id, receiver)
            await asyncio.to_thread(running.process.join)
            await self._settle(job_id, running)
        except Exception as exc:  # the process could not be started
            log.exception("job %s could not run", job_id)
            await asyncio.to_thread(self.repository.finish, job_id, JobStatus.failed, f"{type(exc).__name__}: {exc}")
        finally:
            self.events.notify(job_id)

    async def _follow(self, job_id: str, receiver: Connection) -> None:
        """Notify listeners after every iteration the process commits, until it closes the pipe."""
        loop = asyncio.get_running_loop()
        try:
            while True:
                readable = asyncio.Event()
                loop.add_reader(receiver.fileno(), readable.set)
                try:
                    await readable.wait()
                finally:
                    loop.remove_reader(receiver.fileno())
                try:
                    receiver.recv()
                except (EOFError, OSError):
                    return
                self.events.notify(job_id)
        finally:
            receiver.close()

    async def _settle(self, job_id: str, running: _Running) -> None:
        """After the process ended: a job it did not finish is cancelled, left for the next start, or failed."""
        repo = self.repository
        if running.cancel_requested:
            await asyncio.to_thread(repo.finish_if_running, job_id, JobStatus.cancelled)
        elif self._stopping:
            log.info("job %s interrupted by shutdown; it resumes at the next start", job_id)
        else:
            code = running.process.exitcode
            error = f"the solve process ended without a result (exit code {code})"
            if await asyncio.to_thread(repo.finish_if_running, job_id, JobStatus.failed, error):
                log.error("job %s: %s", job_id, error)
