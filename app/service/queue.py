"""The distributed shape's job queue: procrastinate on the service's PostgreSQL database.

A job is one procrastinate job of the task ``tensor_coord.solve`` whose only argument is our job id
(never settings or keys: a worker takes those from its own environment). Its procrastinate ``lock`` and
``queueing_lock`` are the job id, so one job has at most one procrastinate job waiting and one running.

A worker (``tensor-coord worker``) runs each job as one attempt (``attempt.SolveAttempt``: the solve in a
child process, the same code as the embedded server), and

- polls the job's row while it runs: once the job is cancelled or deleted (by any API process), or taken
  over by another attempt, it kills the solve process (the row fences every commit anyway);
- sends procrastinate heartbeats, and retries the jobs of workers that sent none for
  ``TENSORCOORD_JOB_RETRY_AFTER`` seconds (killed, or their machine gone): the job is claimed again,
  ``attempts`` counts one more, and the solve resumes after its last committed iteration; after
  ``TENSORCOORD_MAX_JOB_ATTEMPTS`` starts it fails;
- on SIGTERM/SIGINT stops its solves at once and puts their jobs back in the queue for another worker.

Every change of a job's row sends a PostgreSQL NOTIFY (``repository.JOB_CHANGES``), which the API
processes' event streams listen to.
"""

from __future__ import annotations

import asyncio
import logging
import os
import shutil
import socket

from procrastinate import App, BaseRetryStrategy, JobContext, PsycopgConnector, RetryDecision
from procrastinate.exceptions import AlreadyEnqueued, ConnectorException
from procrastinate.worker import Worker

from app.llm.budget import make_budget_directory
from app.llm.profiles import load_profiles, read_environment
from app.service.attempt import SolveAttempt
from app.service.db import libpq_url, make_engine
from app.service.models import JobStatus
from app.service.processes import Lifeline, process_context
from app.service.repository import Repository
from app.service.settings import Settings

log = logging.getLogger("tensor_coord.worker")

SOLVE_TASK = "tensor_coord.solve"
QUEUE = "solves"
CANCEL_POLL_SECONDS = 0.5
ERROR_RETRY_SECONDS = 5  # a task that failed before its solve started (database unreachable) is tried again
MAX_QUEUE_RETRIES = 100


class RetryStoppedJobs(BaseRetryStrategy):
    """A solve stopped by its worker's shutdown is retried at once (by another worker); one that could
    not start (the database out of reach) a little later. The attempts of the solve itself are counted
    by us, in the job's row."""

    def get_retry_decision(self, *, exception: BaseException, job) -> RetryDecision | None:
        if isinstance(exception, asyncio.CancelledError):
            return RetryDecision(retry_in={"seconds": 0})
        if isinstance(exception, Exception) and job.attempts < MAX_QUEUE_RETRIES:
            return RetryDecision(retry_in={"seconds": ERROR_RETRY_SECONDS})
        return None


def queue_app(database_url: str, *, pool_size: int = 4) -> App:
    """A procrastinate app on the service's database (open it with ``open_async``)."""
    app = App(connector=PsycopgConnector(conninfo=libpq_url(database_url), min_size=0, max_size=pool_size))
    app.task(name=SOLVE_TASK, queue=QUEUE, pass_context=True, retry=RetryStoppedJobs())(solve)
    return app


async def solve(context: JobContext, job_id: str) -> None:
    """The procrastinate task: one attempt of the job, run by the worker's SolveWorker."""
    worker: SolveWorker = context.additional_context["solve_worker"]
    await worker.run(job_id)


# ---------------------------------------------------------------- the API side


class QueueClient:
    """What the API processes of the distributed shape do with jobs: queue, cancel, report."""

    def __init__(self, settings: Settings, repository: Repository):
        self.settings = settings
        self.repository = repository
        self.app = queue_app(settings.database_url)

    async def start(self) -> None:
        await self.app.open_async()

    async def stop(self) -> None:
        await self.app.close_async()

    async def submit(self, job_id: str) -> None:
        try:
            await self.app.configure_task(SOLVE_TASK, lock=job_id, queueing_lock=job_id).defer_async(job_id=job_id)
        except AlreadyEnqueued:
            pass

    async def cancel(self, job_id: str) -> None:
        """Mark the job cancelled: nothing more of it is committed from now on, and the worker that runs
        it (if any) kills its solve within CANCEL_POLL_SECONDS."""
        await asyncio.to_thread(self.repository.cancel, job_id)

    async def status(self) -> dict:
        row = await self.app.connector.execute_query_one_async(
            """SELECT
                 (SELECT count(*) FROM procrastinate_workers
                   WHERE last_heartbeat > now() - make_interval(secs => %(recent)s)) AS workers,
                 (SELECT count(*) FROM procrastinate_jobs WHERE task_name = %(task)s AND status = 'todo') AS waiting,
                 (SELECT count(*) FROM procrastinate_jobs WHERE task_name = %(task)s AND status = 'doing')
                   AS running""",
            recent=self.settings.job_retry_after,
            task=SOLVE_TASK,
        )
        return {
            "jobs_running": row["running"],
            "jobs_waiting": row["waiting"],
            "queue": {"workers": row["workers"], "jobs_waiting": row["waiting"], "jobs_running": row["running"]},
        }


# ---------------------------------------------------------------- the worker side


class SolveWorker:
    """The attempts one worker process runs, each in its own child process."""

    def __init__(self, settings: Settings):
        self.settings = settings
        self.engine = make_engine(settings.database_url)
        self.repository = Repository(self.engine)
        self._context = process_context()
        self._lifeline = Lifeline(self._context)
        self._budget_directory = make_budget_directory()  # this worker's LLM request budget
        read_environment(self._budget_directory)  # a malformed LLM variable stops the start, naming it
        load_profiles()  # as does a bad profiles file

    def close(self) -> None:
        self._lifeline.close()
        self.engine.dispose()
        shutil.rmtree(self._budget_directory, ignore_errors=True)

    async def run(self, job_id: str) -> None:
        repo = self.repository
        limit = self.settings.max_job_attempts
        exhausted = (
            f"started {limit} times without finishing (its workers stopped or died each time); not started again"
        )
        if await asyncio.to_thread(repo.fail_if_exhausted, job_id, limit, exhausted):
            log.error("job %s: %s", job_id, exhausted)
            return
        job = await asyncio.to_thread(repo.claim, job_id, take_over=True)
        if job is None:
            return  # cancelled, deleted or finished meanwhile
        log.info("job %s: attempt %d", job_id, job.attempts)
        attempt = SolveAttempt(
            self._context,
            self._lifeline,
            job_id=job_id,
            attempt=job.attempts,
            database_url=self.settings.database_url,
            budget_directory=self._budget_directory,
        )
        watch = asyncio.create_task(self._stop_when_not_ours(attempt))
        try:
            code = await attempt.run(on_commit=lambda: None)
        except asyncio.CancelledError:  # the worker is shutting down: another worker goes on
            await asyncio.to_thread(repo.requeue_attempt, job_id, job.attempts)
            raise
        finally:
            watch.cancel()
        error = f"the solve process ended without a result (exit code {code})"
        if await asyncio.to_thread(repo.finish_attempt, job_id, job.attempts, JobStatus.failed, error):
            log.error("job %s: %s", job_id, error)

    async def _stop_when_not_ours(self, attempt: SolveAttempt) -> None:
        """Kill the attempt once its job is no longer running it (cancelled, deleted, taken over); a job that
        succeeded is still its attempt's while the analysis of its final plans follows."""
        while True:
            await asyncio.sleep(CANCEL_POLL_SECONDS)
            try:
                job = await asyncio.to_thread(self.repository.get_job, attempt.job_id)
            except Exception:  # the database is out of reach for a moment: the fenced commits stay safe
                continue
            analysing = job is not None and job.status == JobStatus.succeeded.value and job.analysis_status == "pending"
            if (
                job is None
                or not (job.status == JobStatus.running.value or analysing)
                or job.attempts != attempt.attempt
            ):
                attempt.kill()
                return


def heartbeat_interval(settings: Settings) -> float:
    return max(0.2, settings.job_retry_after / 4)


async def retry_stalled_jobs(app: App, settings: Settings) -> None:
    """Every heartbeat interval: give the jobs of workers silent for JOB_RETRY_AFTER seconds back to the queue."""
    while True:
        await asyncio.sleep(heartbeat_interval(settings))
        try:
            stalled = await app.job_manager.get_stalled_jobs(
                task_name=SOLVE_TASK, seconds_since_heartbeat=settings.job_retry_after
            )
        except ConnectorException:
            log.warning("cannot look for stalled jobs: the database is out of reach")
            continue
        for job in stalled:
            try:
                await app.job_manager.retry_job(job)
                log.warning("job %s: its worker stopped sending heartbeats; retrying it", job.task_kwargs.get("job_id"))
            except ConnectorException:
                pass  # another worker retried it first


async def run_worker(
    settings: Settings, concurrency: int, *, install_signal_handlers: bool = True, stop: asyncio.Event | None = None
) -> None:
    """Run solves from the queue until SIGINT/SIGTERM (with ``install_signal_handlers``) or ``stop`` is set."""
    app = queue_app(settings.database_url, pool_size=concurrency + 3)
    solve_worker = SolveWorker(settings)
    try:
        async with app.open_async():
            worker = Worker(
                app=app,
                queues=[QUEUE],
                concurrency=concurrency,
                name=f"{socket.gethostname()}-{os.getpid()}",
                additional_context={"solve_worker": solve_worker},
                update_heartbeat_interval=heartbeat_interval(settings),
                stalled_worker_timeout=settings.job_retry_after,
                shutdown_graceful_timeout=0,
                install_signal_handlers=install_signal_handlers,
            )
            retrier = asyncio.create_task(retry_stalled_jobs(app, settings))
            running = asyncio.create_task(worker.run())
            try:
                if stop is not None:
                    await asyncio.wait([running, asyncio.create_task(stop.wait())], return_when=asyncio.FIRST_COMPLETED)
                    while not running.done():  # again until it sticks: a worker clears stop requests as it starts
                        worker.stop()
                        await asyncio.wait([running], timeout=0.5)
                await running
            finally:
                retrier.cancel()
    finally:
        solve_worker.close()
