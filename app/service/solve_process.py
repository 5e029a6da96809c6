"""One job's solve, run in its own child process, by the embedded server and by a distributed worker
alike: it reads the job, resumes after the committed iterations, commits each iteration when it ends and
the result at the end, and tells its parent through a pipe after every commit. Killing the process
cancels the solve and its outstanding planner calls; what was committed stays. Every write is fenced by
the attempt number: once the job is cancelled, deleted or taken over by another attempt, the process
commits nothing more and ends."""

from __future__ import annotations

import asyncio
import logging
import os
from multiprocessing.connection import Connection

from app.core.domain import parse_instance
from app.core.loop.planner import PlannerFailure
from app.core.loop.refine import analyse_final
from app.core.models import IterationRecord, SolveConfig
from app.llm.planner import solve_with_planner
from app.llm.settings import LLMEnvironment
from app.service.answers import DatabaseAnswerStore
from app.service.db import is_postgresql, libpq_url, make_engine
from app.service.logs import configure_logging, job_id_var
from app.service.models import JobStatus
from app.service.processes import prepare_child
from app.service.repository import Repository
from app.service.settings import Settings

log = logging.getLogger("tensor_coord.solve")


def describe_failure(exc: BaseException) -> str:
    if isinstance(exc, PlannerFailure):  # it says what the endpoint answered
        return str(exc)
    name = type(exc).__name__
    return f"{name}: {exc}" if str(exc) else name


def _tell(changes: Connection, what) -> None:
    try:
        changes.send(what)
    except OSError:  # the parent is gone: stop here, untouched; the job resumes elsewhere
        os._exit(0)


def _analyse(repository: Repository, job_id: str, attempt: int, result) -> None:
    """The final plans' analysis after the plans (``analysis_status`` pending), landed on the job."""
    try:
        analysed = asyncio.run(analyse_final(result))
    except Exception as exc:
        log.exception("job %s: the analysis of its final plans failed", job_id)
        repository.analysis_failed(job_id, attempt, describe_failure(exc))
        return
    repository.record_analysis(job_id, analysed, attempt)
    log.info("analysis %s", analysed.analysis_status)


def run_job(
    job_id: str,
    attempt: int,
    database_url: str,
    changes: Connection,
    lifeline: Connection,
    llm_environment: LLMEnvironment,
) -> None:
    """``llm_environment`` holds the parent's LLM settings, read when the job started (the fork server's own
    environment may be older): the LLM planner takes its defaults, endpoint and key from it. The parent is
    the embedded server or a distributed worker: either way its own environment, never the database."""
    prepare_child(lifeline)
    settings = Settings()
    configure_logging(settings.log_level, settings.log_format)
    job_id_var.set(job_id)
    engine = make_engine(database_url)
    repository = Repository(engine)
    if is_postgresql(database_url):  # the request budget holds over every worker on every host
        llm_environment = llm_environment.model_copy(update={"budget_database": libpq_url(database_url)})
    try:
        job = repository.get_job(job_id)
        done = repository.iteration_records(job_id)

        async def commit(record: IterationRecord) -> None:
            if not await asyncio.to_thread(repository.add_iteration, job_id, record, attempt):
                os._exit(0)  # cancelled, deleted or taken over: this attempt is over
            _tell(changes, record.index)

        try:
            instance = parse_instance(job.instance, limits=None)  # checked when the job was made
            config = SolveConfig.model_validate(job.config)
            log.info("solve started, after %d committed iteration(s)", len(done))
            result = asyncio.run(
                solve_with_planner(
                    instance,
                    config,
                    llm_environment=llm_environment,
                    answers=DatabaseAnswerStore(engine),
                    progress=commit,
                    resume_from=done or None,
                )
            )
            if not repository.record_result(job_id, result, attempt):
                return
            log.info("solve succeeded after %d iteration(s)", len(result.iterations))
        except Exception as exc:
            log.exception("job %s failed", job_id)
            repository.finish_attempt(job_id, attempt, JobStatus.failed, describe_failure(exc))
            return
        if result.analysis_status == "pending":
            _tell(changes, "plans")  # the plans are out: the job is succeeded, its analysis follows
            _analyse(repository, job_id, attempt, result)
    finally:
        engine.dispose()
        changes.close()
