"""The embedded job runner: solves in the background, a bounded number at once, the rest waiting in a queue.

Each solve runs in a child process (``attempt.SolveAttempt``), which commits every iteration when it
ends and reports each commit through a pipe; the runner turns those reports into notifications for the
event streams. Cancelling a job marks it cancelled (from then on its process can commit nothing) and
kills its process, which stops its outstanding planner calls at once. Jobs left queued or running by a
process that died are queued again at the next start and resume after their last committed iteration.
One server runs the jobs of one SQLite file: ``lock.DatabaseLock`` keeps a second one out.
"""

from __future__ import annotations

import asyncio
import logging

from app.service.attempt import SolveAttempt
from app.service.events import JobEvents
from app.service.logs import job_id_var
from app.service.models import JobStatus
from app.service.processes import Lifeline, process_context
from app.service.repository import Repository

log = logging.getLogger("tensor_coord.runner")

STOP_TIMEOUT_SECONDS = 10.0


class JobRunner:
    def __init__(
        self,
        repository: Repository,
        events: JobEvents,
        *,
        database_url: str,
        max_concurrent_jobs: int,
        max_attempts: int,
        llm_budget_directory: str | None = None,
    ):
        self.repository = repository
        self.llm_budget_directory = llm_budget_directory  # the LLM request budget of every solve it starts
        self.events = events
        self.database_url = database_url
        self.max_concurrent_jobs = max_concurrent_jobs
        self.max_attempts = max_attempts
        self._context = process_context()
        self._lifeline = Lifeline(self._context)
        self._queue: asyncio.Queue[str] = asyncio.Queue()
        self._running: dict[str, SolveAttempt | None] = {}  # None while the job is being claimed
        self._tasks: dict[str, asyncio.Task] = {}
        self._cancelled: set[str] = set()  # running jobs asked to stop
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
        for attempt in list(self._running.values()):
            if attempt is not None:
                attempt.kill()
        if self._tasks:
            await asyncio.wait(list(self._tasks.values()), timeout=STOP_TIMEOUT_SECONDS)
        for worker in self._workers:
            worker.cancel()
        await asyncio.gather(*self._workers, return_exceptions=True)
        self._lifeline.close()

    # ------------------------------------------------------------ commands

    async def submit(self, job_id: str) -> None:
        self._queue.put_nowait(job_id)

    async def status(self) -> dict:
        return {"jobs_running": len(self._running), "jobs_waiting": self._queue.qsize()}

    async def cancel(self, job_id: str) -> None:
        """Cancel a queued or running job; returns once its process has stopped."""
        await asyncio.to_thread(self.repository.cancel, job_id)
        self.events.notify(job_id)
        task = self._tasks.get(job_id)
        if task is None:
            return
        self._cancelled.add(job_id)
        attempt = self._running.get(job_id)
        if attempt is not None:
            attempt.kill()
        await asyncio.wait([task], timeout=STOP_TIMEOUT_SECONDS)

    # ------------------------------------------------------------ work

    async def _work(self) -> None:
        while True:
            job_id = await self._queue.get()
            self._running[job_id] = None
            self._tasks[job_id] = task = asyncio.create_task(self._run(job_id))
            try:
                await asyncio.wait([task])
            finally:
                self._running.pop(job_id, None)
                self._tasks.pop(job_id, None)
                self._cancelled.discard(job_id)

    async def _run(self, job_id: str) -> None:
        job_id_var.set(job_id)  # this task's log lines name the job
        job = None if self._stopping else await asyncio.to_thread(self.repository.claim, job_id)
        if job is None:
            return  # shutting down, or cancelled or deleted while it waited
        self.events.notify(job_id)
        attempt = SolveAttempt(
            self._context,
            self._lifeline,
            job_id=job_id,
            attempt=job.attempts,
            database_url=self.database_url,
            budget_directory=self.llm_budget_directory,
        )
        self._running[job_id] = attempt
        try:
            if self._stopping or job_id in self._cancelled:
                attempt.kill()
            code = await attempt.run(on_commit=lambda: self.events.notify(job_id))
            if self._stopping:
                log.info("job %s interrupted by shutdown; it resumes at the next start", job_id)
                return
            error = f"the solve process ended without a result (exit code {code})"
            if await asyncio.to_thread(self.repository.finish_attempt, job_id, job.attempts, JobStatus.failed, error):
                log.error("job %s: %s", job_id, error)
        except Exception as exc:  # the process could not be started
            log.exception("job %s could not run", job_id)
            await asyncio.to_thread(
                self.repository.finish_attempt, job_id, job.attempts, JobStatus.failed, f"{type(exc).__name__}: {exc}"
            )
        finally:
            self.events.notify(job_id)
