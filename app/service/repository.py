"""Every database query of the service. Methods are synchronous: call them through ``asyncio.to_thread``
(or from a worker thread), never on the event loop."""

from __future__ import annotations

import gc
import json
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any

import orjson
from sqlalchemy import Engine, Text, case, cast, delete, func, or_, text, update
from sqlalchemy.orm import defer
from sqlmodel import Session, col, select

from app.api_models import Detail, IterationPublic, errors_by_kind
from app.core.loop.compact import new_constraint_count, stored_constraints, stored_iteration
from app.core.models import IterationRecord, PlannerCall, PlannerCallSummary, SolveResult
from app.service.compressed import json_bytes, json_members, member_texts, stored
from app.service.models import (
    SUMMARY_COLUMNS,
    DeliveryStatus,
    Experiment,
    Iteration,
    IterationSummary,
    Job,
    JobStatus,
    PlannerCallRow,
    WebhookDelivery,
    iteration_summary,
    job_summary_public,
    utcnow,
)

UNFINISHED = (JobStatus.queued.value, JobStatus.running.value)
_LIGHT = defer(Job.final_analysis)  # read by the figures of the final plans only: see final_analysis()
# what figure_job() leaves out of a job's row (job_instance() reads the instance); touching them raises
_FIGURE_JOB = [
    defer(column, raiseload=True) for column in (Job.final_plans, Job.final_conflicts, Job.final_analysis, Job.instance)
]
JOB_CHANGES = "tensor_coord_job_changes"  # the PostgreSQL NOTIFY channel; the payload is a job id


def _running_attempt(job_id: str, attempt: int) -> tuple:
    return Job.id == job_id, Job.status == JobStatus.running.value, Job.attempts == attempt


@dataclass(frozen=True)
class FigureJob:
    """A job as its figures read it: ``job`` without its plans, conflicts, analyses and instance (touching
    those raises), and whether it has final plans."""

    job: Job
    has_final_plans: bool


@dataclass(frozen=True)
class StoredInstance:
    """A job's instance as its stored JSON, with its agent ids."""

    document: bytes
    agent_ids: list[str]


@dataclass
class HistogramCounts:
    bounds: tuple[float, ...]
    cumulative: list[int]  # observations <= each bound
    count: int
    total: float


@dataclass
class MetricsSnapshot:
    jobs_by_status: dict[str, int]
    solve_durations: dict[tuple[str, ...], HistogramCounts]  # by (status,)
    iteration_durations: dict[tuple[str, ...], HistogramCounts]  # one series, no labels
    planner: dict[tuple[str, str], dict[str, Any]]  # by (planner, model): calls, tokens, errors and fallbacks by kind
    planner_latency: dict[tuple[str, ...], HistogramCounts]  # by (planner, model)
    deliveries_by_status: dict[str, int] = field(default_factory=dict)
    profiles: dict[str, dict[str, Any]] = field(default_factory=dict)  # by LLM profile: calls, tokens, cost_usd


class Repository:
    def __init__(self, engine: Engine):
        self.engine = engine
        self._sqlite = engine.dialect.name == "sqlite"

    def _session(self) -> Session:
        return Session(self.engine, expire_on_commit=False)

    def _notify(self, session: Session, job_id: str) -> None:
        """On PostgreSQL, tell every listening process that the job changed, when this transaction commits."""
        if not self._sqlite:
            session.exec(text("SELECT pg_notify(:channel, :job_id)").bindparams(channel=JOB_CHANGES, job_id=job_id))

    def ping(self) -> None:
        """One round trip to the database; raises when it does not answer."""
        with self._session() as session:
            session.exec(select(1)).one()

    # ------------------------------------------------------------ jobs

    def add_job(self, job: Job) -> Job:
        """Insert ``job``; raises IntegrityError when its idempotency key is taken."""
        with self._session() as session:
            session.add(job)
            session.commit()
            return job

    def add_experiment(self, experiment: Experiment, jobs: list[Job]) -> None:
        """Insert an experiment and its jobs in one transaction."""
        with self._session() as session:
            session.add(experiment)
            session.flush()
            session.add_all(jobs)
            session.commit()

    def experiment_by_idempotency_key(self, key: str) -> Experiment | None:
        with self._session() as session:
            return session.exec(select(Experiment).where(Experiment.idempotency_key == key)).first()

    def delete_experiment(self, experiment_id: str) -> None:
        """Delete an experiment and its jobs (their iterations and calls go with them)."""
        with self._session() as session:
            job_ids = session.exec(select(Job.id).where(Job.experiment_id == experiment_id)).all()
            session.exec(delete(Job).where(col(Job.experiment_id) == experiment_id))
            session.exec(delete(Experiment).where(col(Experiment.id) == experiment_id))
            for job_id in job_ids:
                self._notify(session, job_id)
            session.commit()

    def experiment(self, experiment_id: str) -> tuple[Experiment, list[Job], dict[str, list[int]]] | None:
        """An experiment, its jobs (oldest first) and per job its exact conflicts after each stored iteration."""
        with self._session() as session:
            experiment = session.get(Experiment, experiment_id)
            if experiment is None:
                return None
            jobs = session.exec(
                select(Job).where(Job.experiment_id == experiment_id).options(_LIGHT).order_by(col(Job.created_at))
            ).all()
            conflicts: dict[str, list[int]] = {job.id: [] for job in jobs}
            rows = session.exec(
                select(Iteration.job_id, Iteration.n_conflicts)
                .where(col(Iteration.job_id).in_(list(conflicts)))
                .order_by(col(Iteration.job_id), col(Iteration.number))
            ).all()
            for job_id, n_conflicts in rows:
                conflicts[job_id].append(n_conflicts)
            return experiment, list(jobs), conflicts

    def get_job(self, job_id: str) -> Job | None:
        with self._session() as session:
            return session.get(Job, job_id, options=[_LIGHT])

    def job_by_idempotency_key(self, key: str) -> Job | None:
        with self._session() as session:
            return session.exec(select(Job).options(_LIGHT).where(Job.idempotency_key == key)).first()

    def list_jobs(self, *, status: str | None, limit: int, offset: int) -> tuple[list[Job], int]:
        with self._session() as session:
            query = select(Job).options(_LIGHT)
            counting = select(func.count()).select_from(Job)
            if status is not None:
                query = query.where(Job.status == status)
                counting = counting.where(Job.status == status)
            query = query.order_by(col(Job.created_at).desc(), col(Job.id)).offset(offset).limit(limit)
            return list(session.exec(query).all()), session.exec(counting).one()

    def count_queued(self) -> int:
        with self._session() as session:
            return session.exec(select(func.count()).select_from(Job).where(Job.status == JobStatus.queued.value)).one()

    def claim(self, job_id: str, *, take_over: bool = False) -> Job | None:
        """Start an attempt of a queued job (``take_over``: or of one left running by a dead worker).

        The job's ``attempts``, one more, is the attempt's fencing token: the writes below that take an
        ``attempt`` only succeed while the job is running that very attempt, so a cancelled job, or an
        attempt another has taken over, commits nothing more. None when there is nothing to start.
        """
        statuses = UNFINISHED if take_over else (JobStatus.queued.value,)
        with self._session() as session:
            claimed = session.exec(
                update(Job)
                .where(Job.id == job_id, col(Job.status).in_(statuses))
                .values(status=JobStatus.running.value, started_at=utcnow(), attempts=Job.attempts + 1)
            ).rowcount
            self._notify(session, job_id)
            session.commit()
            return session.get(Job, job_id, options=[_LIGHT]) if claimed else None

    def fail_if_exhausted(self, job_id: str, max_attempts: int, error: str) -> bool:
        """Fail an unfinished job that has been started ``max_attempts`` times already."""
        return self._end(job_id, JobStatus.failed, _unfinished(), Job.attempts >= max_attempts, error=error)

    def cancel(self, job_id: str) -> bool:
        """Mark a queued or running job cancelled; from then on its attempt can commit nothing."""
        return self._end(job_id, JobStatus.cancelled, _unfinished())

    def finish(self, job_id: str, status: JobStatus, error: str | None = None) -> None:
        """Finish a job whatever its state (no attempt fence: for maintenance and tests)."""
        self._end(job_id, status, error=error)

    def finish_attempt(self, job_id: str, attempt: int, status: JobStatus, error: str | None = None) -> bool:
        """Finish a job that is still running ``attempt`` (nothing happens when it was cancelled or taken over)."""
        return self._end(job_id, status, *_running_attempt(job_id, attempt), error=error)

    def _end(self, job_id: str, status: JobStatus, *conditions, **values) -> bool:
        """End the job with ``status`` (and ``values``) if it meets ``conditions``; False when it did not."""
        with self._session() as session:
            changed = session.exec(
                update(Job)
                .where(Job.id == job_id, *conditions)
                .values(status=status.value, finished_at=utcnow(), **values)
            ).rowcount
            self._commit_end(session, job_id, ended=bool(changed))
            return bool(changed)

    def _commit_end(self, session: Session, job_id: str, *, ended: bool = True) -> None:
        """The step that ends a job, in the transaction that ended it: its webhook scheduled (when it did end),
        its watchers notified, all committed at once."""
        if ended:
            _schedule_webhook(session, job_id)
        self._notify(session, job_id)
        session.commit()

    def requeue_attempt(self, job_id: str, attempt: int) -> bool:
        """Put a job whose ``attempt`` was stopped by a shutdown back in the queue."""
        with self._session() as session:
            changed = session.exec(
                update(Job).where(*_running_attempt(job_id, attempt)).values(status=JobStatus.queued.value)
            ).rowcount
            self._notify(session, job_id)
            session.commit()
            return bool(changed)

    def record_result(self, job_id: str, result: SolveResult, attempt: int) -> bool:
        """Store the iterations the progress callback did not see, then the result, in one transaction;
        False (nothing stored) when the job is not running ``attempt`` any more."""
        with self._session() as session:
            job = session.exec(select(Job).where(*_running_attempt(job_id, attempt)).with_for_update()).first()
            if job is None:
                return False
            stored = set(session.exec(select(Iteration.number).where(Iteration.job_id == job_id)).all())
            for record in result.iterations:
                if record.index not in stored:
                    _insert_iteration(session, job_id, record)
            job.status = JobStatus.succeeded.value
            job.finished_at = utcnow()
            job.error = None
            job.iterations_done = max([job.iterations_done, *(r.index for r in result.iterations)])
            job.converged = result.converged
            job.repaired = result.repaired
            job.conflict_free = result.conflict_free
            job.success = result.success
            job.conflicts = len(result.final_conflicts)
            job.cc = result.final_cc
            job.cp_rank = result.final_cp_rank
            job.best_iteration = result.best_iteration
            job.sum_of_costs = result.sum_of_costs
            job.makespan = result.makespan
            job.loop_stopped = result.loop_stopped
            job.final_plans = result.final_plans
            job.final_conflicts = [c.model_dump(mode="json") for c in result.final_conflicts]
            job.repair = result.repair.model_dump(mode="json") if result.repair else None
            job.final_analysis = result.final_analysis.model_dump(mode="json")
            job.analysis_status = result.analysis_status
            job.analysis_message = result.analysis_message
            job.timings = result.timings
            _count_usage(session, job)
            session.add(job)
            session.flush()
            self._commit_end(session, job_id)
            return True

    def record_analysis(self, job_id: str, result: SolveResult, attempt: int) -> bool:
        """Land the final plans' analysis that followed them (``app.core.loop.refine.analyse_final``) on the
        succeeded job whose ``attempt`` stored them; False (nothing stored) when it is no longer pending."""
        values = dict(
            final_analysis=result.final_analysis.model_dump(mode="json"),
            cc=result.final_cc,
            cp_rank=result.final_cp_rank,
            analysis_status=result.analysis_status,
            analysis_message=result.analysis_message,
            timings=result.timings,
        )
        return self._end_analysis(job_id, attempt, values)

    def analysis_failed(self, job_id: str, attempt: int, message: str) -> bool:
        """The pending analysis of a succeeded job ended with an error: its plans stay as they are."""
        return self._end_analysis(job_id, attempt, dict(analysis_status="failed", analysis_message=message))

    def _end_analysis(self, job_id: str, attempt: int, values: dict[str, Any]) -> bool:
        with self._session() as session:
            changed = session.exec(
                update(Job)
                .where(
                    Job.id == job_id,
                    Job.attempts == attempt,
                    Job.status == JobStatus.succeeded.value,
                    Job.analysis_status == "pending",
                )
                .values(**values)
            ).rowcount
            self._notify(session, job_id)
            session.commit()
            return bool(changed)

    def delete_job(self, job_id: str) -> bool:
        with self._session() as session:
            deleted = session.exec(delete(Job).where(Job.id == job_id)).rowcount
            self._notify(session, job_id)
            session.commit()
            return bool(deleted)

    def requeue_interrupted(self, max_attempts: int) -> list[str]:
        """At start-up: jobs left running go back to the queue, or fail after ``max_attempts`` starts; a
        succeeded job whose analysis was still following its plans keeps them, its analysis ``failed``.

        Returns the ids of every queued job, oldest first.
        """
        with self._session() as session:
            exhausted = session.exec(
                select(Job.id).where(Job.status == JobStatus.running.value, Job.attempts >= max_attempts)
            ).all()
            session.exec(
                update(Job)
                .where(col(Job.id).in_(exhausted))
                .values(
                    status=JobStatus.failed.value,
                    finished_at=utcnow(),
                    error=f"stopped by a restart of the service {max_attempts} times; not started again",
                )
            )
            for job_id in exhausted:
                _schedule_webhook(session, job_id)
            session.exec(update(Job).where(Job.status == JobStatus.running.value).values(status=JobStatus.queued.value))
            session.exec(
                update(Job)
                .where(Job.status == JobStatus.succeeded.value, Job.analysis_status == "pending")
                .values(
                    analysis_status="failed",
                    analysis_message="the analysis of the final plans was interrupted by a restart of the service",
                )
            )
            session.commit()
            query = (
                select(Job.id).where(Job.status == JobStatus.queued.value).order_by(col(Job.created_at), col(Job.id))
            )
            return list(session.exec(query).all())

    # ------------------------------------------------------------ webhook deliveries

    def list_deliveries(self, job_id: str) -> list[WebhookDelivery]:
        with self._session() as session:
            query = select(WebhookDelivery).where(WebhookDelivery.job_id == job_id).order_by(col(WebhookDelivery.id))
            return list(session.exec(query).all())

    def due_deliveries(self, now: datetime, limit: int) -> list[int]:
        """Ids of pending deliveries whose time has come and that no live claim holds, oldest first."""
        with self._session() as session:
            query = (
                select(WebhookDelivery.id)
                .where(*_claimable(now))
                .order_by(col(WebhookDelivery.scheduled_at), col(WebhookDelivery.id))
                .limit(limit)
            )
            return list(session.exec(query).all())

    def claim_delivery(self, delivery_id: int, claimer: str, now: datetime, until: datetime) -> WebhookDelivery | None:
        """Take a due delivery for ``claimer`` until ``until``; None when another process holds it or it is done."""
        with self._session() as session:
            claimed = session.exec(
                update(WebhookDelivery)
                .where(WebhookDelivery.id == delivery_id, *_claimable(now))
                .values(claimed_by=claimer, claimed_until=until)
            ).rowcount
            session.commit()
            return session.get(WebhookDelivery, delivery_id) if claimed else None

    def job_secret(self, job_id: str) -> str | None:
        with self._session() as session:
            return session.exec(select(Job.callback_secret).where(Job.id == job_id)).first()

    def record_delivery(
        self,
        delivery_id: int,
        claimer: str,
        *,
        delivered: bool,
        response_status: int | None,
        error: str | None,
        attempted_at: datetime,
        duration_ms: float,
        retry_at: datetime | None,
    ) -> bool:
        """The outcome of a claimed attempt and, when it failed and ``retry_at`` is given, the next attempt, in
        one transaction. False when the claim was lost meanwhile (the outcome is then not recorded)."""
        status = DeliveryStatus.delivered if delivered else DeliveryStatus.failed
        with self._session() as session:
            changed = session.exec(
                update(WebhookDelivery)
                .where(
                    WebhookDelivery.id == delivery_id,
                    WebhookDelivery.claimed_by == claimer,
                    WebhookDelivery.status == DeliveryStatus.pending.value,
                )
                .values(
                    status=status.value,
                    response_status=response_status,
                    error=error,
                    attempted_at=attempted_at,
                    duration_ms=duration_ms,
                    claimed_until=None,
                )
            ).rowcount
            if changed and not delivered and retry_at is not None:
                done = session.get(WebhookDelivery, delivery_id)
                session.add(
                    WebhookDelivery(
                        job_id=done.job_id,
                        event=done.event,
                        url=done.url,
                        attempt=done.attempt + 1,
                        payload=done.payload,
                        scheduled_at=retry_at,
                    )
                )
            session.commit()
            return bool(changed)

    # ------------------------------------------------------------ metrics

    def metrics_snapshot(
        self,
        *,
        solve_buckets: tuple[float, ...],
        iteration_buckets: tuple[float, ...],
        latency_buckets: tuple[float, ...],
    ) -> MetricsSnapshot:
        """Everything ``GET /metrics`` reads from the stored records, in a few aggregate queries."""
        with self._session() as session:
            jobs = dict(session.exec(select(Job.status, func.count()).group_by(Job.status)).all())
            duration = _seconds_between(session, col(Job.started_at), col(Job.finished_at))
            finished = (col(Job.finished_at).is_not(None), col(Job.started_at).is_not(None))
            solves = _histograms(session, duration, solve_buckets, [col(Job.status)], finished)
            total = col(Iteration.timings)["total"].as_float()
            iterations = _histograms(session, total, iteration_buckets, [], (total.is_not(None),))
            model = func.coalesce(col(PlannerCallRow.model), "")
            keys = [col(PlannerCallRow.planner), model]
            latency = _histograms(session, col(PlannerCallRow.latency_ms) / 1000.0, latency_buckets, keys, ())
            planner_rows = session.exec(
                select(
                    *keys,
                    func.count(),
                    func.coalesce(func.sum(col(PlannerCallRow.prompt_tokens)), 0),
                    func.coalesce(func.sum(col(PlannerCallRow.completion_tokens)), 0),
                ).group_by(*keys)
            ).all()
            kinds = cast(col(PlannerCallRow.error_kinds), Text)
            fell_back = col(PlannerCallRow.fallback).is_not(None)
            error_rows = session.exec(
                select(*keys, kinds, fell_back, func.count(), func.count(col(PlannerCallRow.error))).group_by(
                    *keys, kinds, fell_back
                )
            ).all()
            deliveries = dict(
                session.exec(select(WebhookDelivery.status, func.count()).group_by(WebhookDelivery.status)).all()
            )
            profile = col(PlannerCallRow.profile)
            profile_rows = session.exec(
                select(
                    profile,
                    func.count(),
                    func.coalesce(func.sum(col(PlannerCallRow.prompt_tokens)), 0),
                    func.coalesce(func.sum(col(PlannerCallRow.completion_tokens)), 0),
                    func.coalesce(func.sum(col(PlannerCallRow.cost_usd)), 0.0),
                )
                .where(profile.is_not(None))
                .group_by(profile)
            ).all()
        planner = {
            (name, model_name): {
                "calls": calls,
                "prompt_tokens": prompt,
                "completion_tokens": completion,
                "errors": Counter(),
                "fallbacks": Counter(),
            }
            for name, model_name, calls, prompt, completion in planner_rows
        }
        profiles = {
            name: {"calls": calls, "prompt_tokens": prompt, "completion_tokens": completion, "cost_usd": float(cost)}
            for name, calls, prompt, completion, cost in profile_rows
        }
        for name, model_name, kinds_text, fallback, calls, with_error in error_rows:
            row = planner[(name, model_name)]
            kinds = json.loads(kinds_text) if kinds_text and kinds_text != "null" else []
            if not kinds and with_error:
                kinds = ["unknown"]  # a call stored before the kinds were
            for kind in set(kinds):
                row["errors"][kind] += calls
            if fallback:
                row["fallbacks"][kinds[-1] if kinds else "unknown"] += calls
        return MetricsSnapshot(jobs, solves, iterations, planner, latency, deliveries, profiles)

    # ------------------------------------------------------------ iterations

    def add_iteration(self, job_id: str, record: IterationRecord, attempt: int) -> bool:
        """Commit one iteration with its planner calls (replacing a stored one with the same index);
        False (nothing stored) when the job is not running ``attempt`` any more."""
        with self._session() as session:
            # The job's row first: it is locked until the commit, so a cancel waits for this
            # iteration or this iteration sees the cancel, never both.
            running = session.exec(
                update(Job)
                .where(*_running_attempt(job_id, attempt))
                .values(
                    iterations_done=case((Job.iterations_done < record.index, record.index), else_=Job.iterations_done)
                )
            ).rowcount
            if not running:
                session.rollback()
                return False
            session.exec(delete(Iteration).where(Iteration.job_id == job_id, Iteration.number == record.index))
            _insert_iteration(session, job_id, record)
            job = session.get(Job, job_id)
            _count_usage(session, job)
            session.add(job)
            self._notify(session, job_id)
            session.commit()
            return True

    def list_iterations(self, job_id: str, after: int = 0) -> list[IterationSummary]:
        """The summaries of the iterations after ``after``: only the summary columns are read."""
        columns = [getattr(Iteration, name) for name in SUMMARY_COLUMNS]
        with self._session() as session:
            query = (
                select(*columns)
                .where(Iteration.job_id == job_id, Iteration.number > after)
                .order_by(col(Iteration.number))
            )
            return [iteration_summary(row) for row in session.exec(query).all()]

    def last_iteration_number(self, job_id: str) -> int | None:
        with self._session() as session:
            return session.exec(select(func.max(Iteration.number)).where(Iteration.job_id == job_id)).one()

    def iteration_record(self, job_id: str, number: int) -> IterationRecord | None:
        with self._session() as session:
            row = session.exec(select(Iteration).where(Iteration.job_id == job_id, Iteration.number == number)).first()
            return _to_records(session, [row])[0] if row else None

    def iteration_public(self, job_id: str, number: int) -> IterationPublic | None:
        """An iteration's default document: its CP factors and the planner calls' texts are not read, its
        constraints only counted."""
        with self._session() as session:
            row = session.exec(
                select(Iteration)
                .options(defer(Iteration.cp))
                .where(Iteration.job_id == job_id, Iteration.number == number)
            ).first()
            if row is None:
                return None
            return IterationPublic(
                **_record_fields(row, _planner_calls(session, [row], texts=False)[row.id]),
                analysis=row.analysis,
                n_constraints=row.n_constraints,
                n_next_constraints=len(row.next_constraints),
                n_new_constraints=new_constraint_count(row.next_constraints, row.number),
            )

    def iteration_json(self, job_id: str, number: int, detail: Detail) -> bytes | None:
        """An iteration's document (default or full), encoded (here, in the caller's worker thread)."""
        found = self.iteration_record(job_id, number) if detail == "full" else self.iteration_public(job_id, number)
        return found.model_dump_json().encode() if found else None

    def iteration_planner_calls(self, job_id: str, number: int) -> list[PlannerCall] | None:
        """An iteration's planner calls with their prompts and answers; None when there is no such iteration."""
        with self._session() as session:
            row = session.exec(
                select(Iteration)
                .options(defer(Iteration.analysis), defer(Iteration.cp))
                .where(Iteration.job_id == job_id, Iteration.number == number)
            ).first()
            return _planner_calls(session, [row])[row.id] if row else None

    def iteration_constraints(self, job_id: str, number: int) -> tuple[list, list] | None:
        """An iteration's constraints, (given, in force next), with their reserved paths and texts."""
        with self._session() as session:
            row = session.exec(
                select(Iteration.analysis, Iteration.constraints, Iteration.next_constraints).where(
                    Iteration.job_id == job_id, Iteration.number == number
                )
            ).first()
            return stored_constraints(*row) if row else None

    def iteration_records(self, job_id: str) -> list[IterationRecord]:
        with self._session() as session:
            rows = session.exec(
                select(Iteration).where(Iteration.job_id == job_id).order_by(col(Iteration.number))
            ).all()
            return _to_records(session, rows)

    def iteration_analysis(self, job_id: str, number: int) -> bytes | None:
        """One iteration's Analysis JSON as stored, read alone and not decoded (the figures validate it where
        they are built, in a worker process)."""
        with self._session() as session:
            return _json_bytes(
                session.exec(
                    select(stored(Iteration.analysis)).where(Iteration.job_id == job_id, Iteration.number == number)
                ).first()
            )

    def iteration_conflicts(self, job_id: str) -> list[tuple[int, list[dict]]]:
        """``(number, exact conflicts)`` of every stored iteration of a job, in order: the conflicts alone are
        decompressed out of each stored analysis."""
        with self._session() as session:
            rows = session.exec(
                select(Iteration.number, stored(Iteration.analysis))
                .where(Iteration.job_id == job_id)
                .order_by(col(Iteration.number))
            ).all()
            return [(number, json_members(blob, ["conflicts"]).get("conflicts") or []) for number, blob in rows]

    def final_analysis(self, job_id: str) -> bytes | None:
        """The stored Analysis JSON of a finished job's final plans, not decoded (None when it has none stored)."""
        with self._session() as session:
            return _json_bytes(session.exec(select(stored(Job.final_analysis)).where(Job.id == job_id)).first())

    def store_final_analysis(self, job_id: str, document: bytes) -> bytes:
        """For a job finished before final analyses were stored: computed once, kept from then on."""
        with self._session() as session:
            session.exec(update(Job).where(Job.id == job_id).values(final_analysis=json.loads(document)))
            session.commit()
        return document

    # ------------------------------------------------------------ the figures' light reads

    def figure_job(self, job_id: str) -> FigureJob | None:
        """What the figures of a job read of its row: the job without its instance, plans, conflicts and
        analyses (those columns are not read)."""
        with self._session() as session:
            job = session.exec(select(Job).options(*_FIGURE_JOB).where(Job.id == job_id)).first()
        if job is None:
            return None
        # final plans are stored with the job's success, and only then (record_result)
        return FigureJob(job, job.status == JobStatus.succeeded.value)

    def job_instance(self, job_id: str) -> StoredInstance | None:
        """A job's instance as stored JSON (not validated again), with its agent ids."""
        with self._session() as session:
            instance = session.exec(select(cast(Job.instance, Text)).where(Job.id == job_id)).first()
        if instance is None:
            return None
        return StoredInstance(instance.encode(), _agent_ids(instance))

    def iteration_versions(self, job_id: str) -> dict[int, str]:
        """Per stored iteration, what tells this stored version of it from another (it is stored again when a
        job resumes): what the figure workers keep what they read of it by."""
        with self._session() as session:
            rows = session.exec(
                select(Iteration.number, Iteration.id, Iteration.created_at).where(Iteration.job_id == job_id)
            ).all()
        return {number: f"{row_id}:{created.isoformat()}" for number, row_id, created in rows}

    def analysis_fields(self, job_id: str, number: int | None, names: Iterable[str]) -> dict[str, bytes] | None:
        """The named top-level fields of one stored Analysis (iteration ``number``, or the final plans' for
        None), each as its JSON text: the analysis is stored member by member, so only the members a figure
        draws are decompressed, and none is parsed here. A field the document lacks is ``b"null"``; None when
        there is no such analysis."""
        names = list(dict.fromkeys(["agent_ids", *names]))
        if number is None:
            column, where = Job.final_analysis, (Job.id == job_id,)
        else:
            column, where = Iteration.analysis, (Iteration.job_id == job_id, Iteration.number == number)
        with self._session() as session:
            blob = session.exec(select(stored(column)).where(*where)).first()
        if blob is None:
            return None
        texts = member_texts(blob, names)
        if texts.get("agent_ids", b"null") == b"null":  # no agent ids: no analysis
            return None
        return {name: texts.get(name, b"null") for name in names}


def _agent_ids(instance: str) -> list[str]:
    """The agent ids of an instance's JSON, read with the garbage collector held: the objects of 10,000 agents
    would set off full collections of the server's heap, a tenth of a second each."""
    collecting = gc.isenabled()
    gc.disable()
    try:
        return [agent["id"] for agent in orjson.loads(instance)["agents"]]
    finally:
        if collecting:
            gc.enable()


def _json_bytes(blob: bytes | None) -> bytes | None:
    """A stored JSON value's text (SQL NULL: None)."""
    return None if blob is None else json_bytes(blob)


def _count_usage(session: Session, job: Job) -> None:
    """The job's planner call, token, fallback and error totals, from its stored calls and iterations (after an
    iteration was inserted)."""
    session.flush()
    totals = session.exec(
        select(
            func.count(),
            *(
                func.coalesce(func.sum(col(getattr(PlannerCallRow, name))), 0)
                for name in ("prompt_tokens", "completion_tokens", "reasoning_tokens", "cached_tokens")
            ),
            func.count(col(PlannerCallRow.fallback)),
            func.sum(col(PlannerCallRow.cost_usd)),  # NULL when no call had a price
            func.coalesce(func.sum(case((col(PlannerCallRow.replayed), 1), else_=0)), 0),
        ).where(PlannerCallRow.job_id == job.id)
    ).one()
    (job.planner_calls, job.prompt_tokens, job.completion_tokens, job.reasoning_tokens, job.cached_tokens) = totals[:5]
    job.planner_fallbacks, job.cost_usd, job.cached_calls = totals[5:8]
    errors: Counter[str] = Counter()
    for counts in session.exec(select(Iteration.planner_errors).where(Iteration.job_id == job.id)).all():
        errors.update(counts or {})
    job.planner_errors = dict(sorted(errors.items()))


def _seconds_between(session: Session, start, end):
    if session.get_bind().dialect.name == "sqlite":
        return (func.julianday(end) - func.julianday(start)) * 86400.0
    return func.extract("epoch", end - start)


def _histograms(
    session: Session, value, bounds: tuple[float, ...], keys: list, where: tuple
) -> dict[tuple[str, ...], HistogramCounts]:
    """Cumulative bucket counts, count and sum of ``value`` per distinct ``keys``, in one query."""
    columns = [func.sum(case((value <= bound, 1), else_=0)) for bound in bounds]
    query = select(*keys, *columns, func.count(), func.coalesce(func.sum(value), 0.0)).where(*where)
    if keys:
        query = query.group_by(*keys)
    out = {}
    for row in session.exec(query).all():
        label_values = tuple(str(v) for v in row[: len(keys)])
        counts = [int(n or 0) for n in row[len(keys) : len(keys) + len(bounds)]]
        count, total = row[-2], row[-1]
        if count:
            out[label_values] = HistogramCounts(bounds, counts, int(count), float(total))
    return out


def _claimable(now: datetime) -> tuple:
    return (
        WebhookDelivery.status == DeliveryStatus.pending.value,
        WebhookDelivery.scheduled_at <= now,
        or_(col(WebhookDelivery.claimed_until).is_(None), col(WebhookDelivery.claimed_until) < now),
    )


def _unfinished():
    return col(Job.status).in_(UNFINISHED)


def _schedule_webhook(session: Session, job_id: str) -> None:
    """In the transaction that finishes a job: its first webhook delivery, when it has a callback URL."""
    job = session.get(Job, job_id, populate_existing=True)
    if job is None or job.callback_url is None:
        return
    payload = job_summary_public(job).model_dump_json()
    session.add(
        WebhookDelivery(job_id=job_id, event=f"job.{job.status}", url=job.callback_url, attempt=1, payload=payload)
    )


def _insert_iteration(session: Session, job_id: str, record: IterationRecord) -> None:
    data = record.model_dump(
        mode="json", include={"timings", "priorities", "raised", "prompt_tokens", "completion_tokens", "cost_usd"}
    )
    row = Iteration(
        job_id=job_id,
        number=record.index,
        n_conflicts=record.n_conflicts,
        n_vertex=record.n_vertex,
        n_swap=record.n_swap,
        n_residual=record.n_residual,
        detected=record.detected,
        cc=record.analysis.cc,
        cp_rank=record.analysis.cp_rank,
        cp_rank_exact=record.analysis.cp_rank_exact,
        n_constraints=len(record.constraints),
        n_replanned=len(record.replanned),
        planner_fallbacks=sum(c.fallback is not None for c in record.planner_calls),
        planner_errors=errors_by_kind(record.planner_calls),
        **data,
        **stored_iteration(record),
    )
    session.add(row)
    session.flush()
    columns = set(PlannerCallRow.model_fields) - {"id", "job_id", "iteration_id"}
    for call in record.planner_calls:
        session.add(PlannerCallRow(job_id=job_id, iteration_id=row.id, **call.model_dump(mode="json", include=columns)))


def _planner_calls(session: Session, rows: list[Iteration], *, texts: bool = True) -> dict[int, list]:
    """The planner calls of each row (by row id), read in one query: :class:`PlannerCall` records, or without
    their prompts and answers (``texts`` False, those columns not read) :class:`PlannerCallSummary` ones."""
    calls: dict[int, list] = {row.id: [] for row in rows}
    shape = PlannerCall if texts else PlannerCallSummary
    fields = set(shape.model_fields)
    query = (
        select(PlannerCallRow).where(col(PlannerCallRow.iteration_id).in_(list(calls))).order_by(col(PlannerCallRow.id))
    )
    if not texts:
        query = query.options(defer(PlannerCallRow.prompt), defer(PlannerCallRow.response))
    for call in session.exec(query).all():
        calls[call.iteration_id].append(shape(**{name: getattr(call, name) for name in fields}))
    return calls


def _record_fields(row: Iteration, calls: list) -> dict[str, Any]:
    """What every iteration document takes from a row, but its analysis."""
    return dict(
        index=row.number,
        detected=row.detected,
        planner_calls=calls,
        timings=row.timings,
        replanned=[call.agent_id for call in calls],
        prompt_tokens=row.prompt_tokens,
        completion_tokens=row.completion_tokens,
        cost_usd=row.cost_usd,
        priorities=row.priorities or {},
        raised=row.raised or [],
    )


def _to_records(session: Session, rows: list[Iteration]) -> list[IterationRecord]:
    """Iteration rows as whole records (CP factors and constraints decoded), with their planner calls."""
    calls = _planner_calls(session, rows)
    records = []
    for row in rows:
        given, in_force = stored_constraints(row.analysis, row.constraints, row.next_constraints)
        analysis = row.analysis if row.cp is None else {**row.analysis, "cp": row.cp}
        records.append(
            IterationRecord(
                **_record_fields(row, calls[row.id]), analysis=analysis, constraints=given, next_constraints=in_force
            )
        )
    return records
