"""A Python client for the Tensor-Coord service, on httpx: ``Client`` (blocking) and ``AsyncClient`` (asyncio).

::

    from app.client import Client

    with Client("http://127.0.0.1:8000") as client:
        job = client.solve(preset="hard", seed=3)
        print(job.wait(timeout=300).summary)

Results are the service's own response models (``app.api_models``), the analysis is the core ``Analysis``.
``solve`` and ``create_experiment`` send an ``Idempotency-Key`` (a new one per call unless given), so a retried
submission never makes a second job or experiment. Every request is retried with exponential backoff on
connection errors, 429 and 503, waiting at least as long as the server's ``Retry-After`` says; other errors
raise :class:`ApiError`. The API key comes from ``api_key`` or, when that is not given, the
``TENSORCOORD_API_KEY`` environment variable.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import logging
import os
import random
import time
import uuid
from collections.abc import AsyncIterator, Iterator
from dataclasses import dataclass, field
from typing import Any

import httpx

from app.api_models import (
    AnalyzeRequest,
    ConstraintList,
    ConstraintsPublic,
    DeliveriesPublic,
    Detail,
    ErrorItem,
    ExperimentPublic,
    ExperimentRequest,
    IterationPublic,
    IterationsPublic,
    IterationSummary,
    JobPublic,
    JobsPublic,
    JobStatus,
    JobSummaryPublic,
    LLMProfilesPublic,
    PlannerCallsPublic,
    PlansPublic,
    PresetInfo,
    SolveAccepted,
    SolveRequest,
)
from app.core.models import Analysis, AnalysisParams, IterationRecord, SolveConfig
from app.llm.retry import retry_after_seconds

__all__ = ["ApiError", "AsyncClient", "AsyncJobHandle", "Client", "JobEvent", "JobHandle"]

log = logging.getLogger("tensor_coord.client")

DEFAULT_BASE_URL = "http://127.0.0.1:8000"
API_KEY_VARIABLE = "TENSORCOORD_API_KEY"
RETRY_STATUSES = frozenset({429, 503})


class ApiError(Exception):
    """The service answered with an error (after any retries): its status and the error items (``loc``, ``msg``)."""

    def __init__(self, status_code: int, detail: list[ErrorItem], method: str, path: str):
        self.status_code = status_code
        self.detail = detail
        text = "; ".join(f"{'.'.join(map(str, item.loc)) or '(request)'}: {item.msg}" for item in detail)
        super().__init__(f"{method} {path}: HTTP {status_code}: {text or 'no detail'}")


@dataclass
class JobEvent:
    """One server-sent event of a job: ``iteration`` (``data`` an :class:`IterationSummary`, ``id`` its index)
    or the final ``end`` (``data`` the job's :class:`JobSummaryPublic`, or ``{"id", "status": "deleted"}``)."""

    event: str
    id: str
    data: IterationSummary | JobSummaryPublic | dict[str, Any]


# ---------------------------------------------------------------- what both clients share


@dataclass
class _Call:
    method: str
    path: str
    json: Any = None
    params: dict[str, Any] | None = None
    headers: dict[str, str] = field(default_factory=dict)


@dataclass
class _Retry:
    """How long to wait before the next attempt, or None to stop: doubling from ``backoff`` with jitter, up to
    ``max_backoff``, never shorter than a ``Retry-After``."""

    max_retries: int
    backoff: float
    max_backoff: float

    def delay(self, attempt: int, response: httpx.Response | None) -> float | None:
        if attempt >= self.max_retries:
            return None
        wait = min(self.max_backoff, self.backoff * 2**attempt) * random.uniform(0.5, 1.0)
        if response is not None:
            wait = max(wait, retry_after_seconds(response.headers) or 0.0)
        return wait


def _should_retry(response: httpx.Response) -> bool:
    return response.status_code in RETRY_STATUSES


def _checked(call: _Call, response: httpx.Response) -> httpx.Response:
    if response.is_success:
        return response
    try:
        detail = [ErrorItem.model_validate(item) for item in response.json()["detail"]]
    except (ValueError, KeyError, TypeError):
        detail = [ErrorItem(loc=[], msg=response.text[:500] or response.reason_phrase, type="http_error")]
    raise ApiError(response.status_code, detail, call.method, call.path)


def _log_retry(call: _Call, reason: str, delay: float, attempt: int, max_retries: int) -> None:
    log.warning(
        "%s %s: %s; retrying in %.2f s (retry %d of %d)",
        call.method,
        call.path,
        reason,
        delay,
        attempt + 1,
        max_retries,
    )


def _headers(api_key: str | None) -> dict[str, str]:
    key = api_key if api_key is not None else os.environ.get(API_KEY_VARIABLE) or None
    return {"Authorization": f"Bearer {key}"} if key else {}


def _solve_call(
    instance: Any,
    preset: str | None,
    seed: int | None,
    config: SolveConfig | dict[str, Any] | None,
    callback_url: str | None,
    callback_secret: str | None,
    idempotency_key: str | None,
) -> _Call:
    body = SolveRequest(
        instance=_instance_json(instance),
        preset=preset,
        seed=seed,
        config=SolveConfig.model_validate(config or {}),
        callback_url=callback_url,
        callback_secret=callback_secret,
    )
    return _Call(
        "POST",
        "/solve",
        json=body.model_dump(mode="json", exclude_none=True),
        headers={"Idempotency-Key": idempotency_key or uuid.uuid4().hex},
    )


def _experiment_call(
    presets: list[str] | None,
    instances: list[Any] | None,
    seeds: list[int] | None,
    methods: list[str] | None,
    profiles: list[str] | None,
    config: dict[str, Any] | None,
    idempotency_key: str | None,
) -> _Call:
    grid: dict[str, Any] = {
        "presets": presets,
        "instances": [_instance_json(i) for i in instances] if instances is not None else None,
        "seeds": seeds,
        "methods": methods,
        "profiles": profiles,
        "config": config,
    }
    body = ExperimentRequest.model_validate({name: value for name, value in grid.items() if value is not None})
    return _Call(
        "POST",
        "/experiments",
        json=body.model_dump(mode="json"),
        headers={"Idempotency-Key": idempotency_key or uuid.uuid4().hex},
    )


def _experiment_finished(experiment: ExperimentPublic) -> bool:
    return experiment.progress.finished >= experiment.progress.jobs


def _experiment_timed_out(experiment: ExperimentPublic, timeout: float | None) -> TimeoutError:
    done = f"{experiment.progress.finished} of {experiment.progress.jobs}"
    return TimeoutError(f"experiment {experiment.id} has {done} jobs finished after {timeout} s")


def _analyze_call(plans: Any, instance: Any, detail: Detail, params: dict[str, Any]) -> _Call:
    body = AnalyzeRequest(plans=plans, instance=_instance_json(instance), params=AnalysisParams(**params))
    return _Call("POST", "/analyze", json=body.model_dump(mode="json", exclude_none=True), params={"detail": detail})


def _plans_call(job_id: str, format: str, offset: int, limit: int) -> _Call:
    return _Call("GET", f"/jobs/{job_id}/plans", params={"format": format, "offset": offset, "limit": limit})


def _jobs_call(status: JobStatus | str | None, limit: int, offset: int) -> _Call:
    params: dict[str, Any] = {"limit": limit, "offset": offset}
    if status is not None:
        params["status"] = JobStatus(status).value
    return _Call("GET", "/jobs", params=params)


def _iteration_call(job_id: str, k: int, detail: Detail) -> _Call:
    return _Call("GET", f"/jobs/{job_id}/iterations/{k}", params={"detail": detail})


def _constraints_call(job_id: str, k: int, which: ConstraintList, agent: str | None) -> _Call:
    params = {"which": which} | ({"agent": agent} if agent is not None else {})
    return _Call("GET", f"/jobs/{job_id}/iterations/{k}/constraints", params=params)


def _planner_calls_call(job_id: str, k: int, agent: str | None) -> _Call:
    return _Call(
        "GET", f"/jobs/{job_id}/iterations/{k}/planner-calls", params={"agent": agent} if agent is not None else {}
    )


def _instance_json(instance: Any) -> dict[str, Any] | None:
    return instance.to_json() if hasattr(instance, "to_json") else instance


def _events_call(job_id: str, last_event_id: str | None) -> _Call:
    return _Call("GET", f"/jobs/{job_id}/events", headers={"Last-Event-ID": last_event_id} if last_event_id else {})


class _EventParser:
    """Server-sent events, line by line: returns a :class:`JobEvent` at each blank line that ends one."""

    def __init__(self) -> None:
        self._reset()

    def _reset(self) -> None:
        self.event, self.id = "message", ""
        self.data: list[str] = []

    def feed(self, line: str) -> JobEvent | None:
        if line == "":
            if not self.data:
                self._reset()
                return None
            event = JobEvent(self.event, self.id, _event_data(self.event, "\n".join(self.data)))
            self._reset()
            return event
        if line.startswith(":"):  # a comment (keep-alive)
            return None
        name, _, value = line.partition(":")
        value = value[1:] if value.startswith(" ") else value
        if name == "event":
            self.event = value
        elif name == "id":
            self.id = value
        elif name == "data":
            self.data.append(value)
        return None


class _EventStream:
    """One job's event stream across its reconnections, for the blocking and the async client alike: the request
    that (re)opens it (with ``Last-Event-ID``, so no iteration comes twice), the events of its lines, and the
    delay before the next attempt when it breaks (retrying like any request)."""

    def __init__(self, job_id: str, last_event_id: str | None, retry: _Retry):
        self.job_id, self.last_event_id, self._retry = job_id, last_event_id, retry
        self.failures = 0  # in a row, since the last event
        self.ended = False
        self._parser = _EventParser()

    def open(self) -> _Call:
        self._parser = _EventParser()
        return _events_call(self.job_id, self.last_event_id)

    @staticmethod
    def timeout(http: httpx.Client | httpx.AsyncClient) -> httpx.Timeout:
        return httpx.Timeout(http.timeout.connect, read=None)  # the stream may be quiet for long

    @staticmethod
    def check(call: _Call, response: httpx.Response) -> None:
        """Raise for a response that opens no stream (its body read): ``_Retryable`` when worth retrying."""
        if not response.is_success:
            if _should_retry(response):
                raise _Retryable(response)
            _checked(call, response)

    def feed(self, line: str) -> JobEvent | None:
        event = self._parser.feed(line)
        if event is not None:
            self.failures = 0
            if event.event == "end":
                self.ended = True
            else:
                self.last_event_id = event.id
        return event

    def retry_delay(self, call: _Call, error: Exception | None) -> float:
        """Seconds to wait before reopening the stream after ``error`` (None: it ended before the job did);
        ``ConnectionError`` when the retries are spent."""
        retried = error.response if isinstance(error, _Retryable) else None
        if retried is not None:
            reason = f"HTTP {retried.status_code}"
        elif error is not None:
            reason = f"{type(error).__name__}: {error}"
        else:
            reason = "the stream ended before the job did"
        delay = self._retry.delay(self.failures, retried)
        if delay is None:
            raise ConnectionError(f"GET {call.path}: {reason}; gave up after {self.failures} retries")
        _log_retry(call, reason, delay, self.failures, self._retry.max_retries)
        self.failures += 1
        return delay


def _event_data(event: str, text: str) -> IterationSummary | JobSummaryPublic | dict[str, Any]:
    data = json.loads(text)
    if event == "iteration":
        return IterationSummary.model_validate(data)
    if event == "end" and data.get("status") != "deleted":
        return JobSummaryPublic.model_validate(data)
    return data


def _finished(job: JobPublic) -> bool:
    return JobStatus(job.status).finished


def _poll_interval(attempt: int) -> float:
    return min(2.0, 0.05 * 1.5**attempt)


def _timed_out(job_id: str, timeout: float | None, job: JobPublic) -> TimeoutError:
    return TimeoutError(f"job {job_id} is still {job.status.value} after {timeout} s")


# ---------------------------------------------------------------- blocking


class Client:
    """The service at ``base_url``. Use as a context manager, or call :meth:`close`.

    ``timeout`` is per request (seconds); ``max_retries`` retries per request (connection errors, 429, 503),
    waiting ``backoff`` seconds, doubling, at most ``max_backoff`` (a ``Retry-After`` wins when longer).
    ``transport`` is an httpx transport to use instead of the network (tests, proxies).
    """

    def __init__(
        self,
        base_url: str = DEFAULT_BASE_URL,
        *,
        api_key: str | None = None,
        timeout: float = 30.0,
        max_retries: int = 5,
        backoff: float = 0.5,
        max_backoff: float = 30.0,
        transport: httpx.BaseTransport | None = None,
    ):
        self._retry = _Retry(max_retries, backoff, max_backoff)
        self._http = httpx.Client(base_url=base_url, headers=_headers(api_key), timeout=timeout, transport=transport)

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _request(self, call: _Call) -> httpx.Response:
        for attempt in itertools.count():  # until a response is final or delay() says stop
            try:
                response = self._http.request(
                    call.method, call.path, json=call.json, params=call.params, headers=call.headers
                )
            except httpx.TransportError as exc:
                delay = self._retry.delay(attempt, None)
                if delay is None:
                    raise
                reason = f"{type(exc).__name__}: {exc}"
            else:
                delay = self._retry.delay(attempt, response) if _should_retry(response) else None
                if delay is None:
                    return _checked(call, response)
                reason = f"HTTP {response.status_code}"
            _log_retry(call, reason, delay, attempt, self._retry.max_retries)
            time.sleep(delay)
        raise AssertionError("unreachable: the loop ends by a return or a raise")

    def solve(
        self,
        *,
        instance: Any = None,
        preset: str | None = None,
        seed: int | None = None,
        config: SolveConfig | dict[str, Any] | None = None,
        callback_url: str | None = None,
        callback_secret: str | None = None,
        idempotency_key: str | None = None,
    ) -> JobHandle:
        """Queue a solve of ``instance`` (its JSON or an ``Instance``) or of a ``preset``; returns its handle.
        With ``callback_url`` the job's end is POSTed there (signed with ``callback_secret``)."""
        call = _solve_call(instance, preset, seed, config, callback_url, callback_secret, idempotency_key)
        return JobHandle(self, SolveAccepted.model_validate(self._request(call).json()))

    def job(self, job_id: str) -> JobPublic:
        return JobPublic.model_validate(self._request(_Call("GET", f"/jobs/{job_id}")).json())

    def jobs(self, *, status: JobStatus | str | None = None, limit: int = 50, offset: int = 0) -> JobsPublic:
        return JobsPublic.model_validate(self._request(_jobs_call(status, limit, offset)).json())

    def plans(self, job_id: str, format: str = "actions", *, offset: int = 0, limit: int = 10_000) -> PlansPublic:
        """The final plans of agents offset..offset+limit: ``actions``, ``rle`` (run-length) or ``paths``."""
        return PlansPublic.model_validate(self._request(_plans_call(job_id, format, offset, limit)).json())

    def lacam_solution(self, job_id: str) -> str:
        """The final plans as lacam3's ``result.txt`` ``solution=`` lines."""
        return self._request(_plans_call(job_id, "lacam", 0, 1)).text

    def iterations(self, job_id: str) -> IterationsPublic:
        return IterationsPublic.model_validate(self._request(_Call("GET", f"/jobs/{job_id}/iterations")).json())

    def iteration(self, job_id: str, k: int) -> IterationPublic:
        """Iteration k's default document (constraints counted, planner calls without their texts, no CP factors)."""
        return IterationPublic.model_validate(self._request(_iteration_call(job_id, k, "default")).json())

    def iteration_record(self, job_id: str, k: int) -> IterationRecord:
        """Iteration k in full: its constraint lists with paths and texts, the planner calls' prompts and answers
        and the CP factors (when the solve kept them)."""
        return IterationRecord.model_validate(self._request(_iteration_call(job_id, k, "full")).json())

    def constraints(
        self, job_id: str, k: int, *, which: ConstraintList = "given", agent: str | None = None
    ) -> ConstraintsPublic:
        """Iteration k's constraints in full: ``given`` in it, ``next`` in force after it, or the ``new`` ones."""
        return ConstraintsPublic.model_validate(self._request(_constraints_call(job_id, k, which, agent)).json())

    def planner_calls(self, job_id: str, k: int, *, agent: str | None = None) -> PlannerCallsPublic:
        """Iteration k's planner calls with their prompts and answers."""
        return PlannerCallsPublic.model_validate(self._request(_planner_calls_call(job_id, k, agent)).json())

    def deliveries(self, job_id: str) -> DeliveriesPublic:
        """Every attempt to deliver the job's webhook."""
        return DeliveriesPublic.model_validate(self._request(_Call("GET", f"/jobs/{job_id}/deliveries")).json())

    def cancel(self, job_id: str) -> JobPublic:
        return JobPublic.model_validate(self._request(_Call("POST", f"/jobs/{job_id}/cancel")).json())

    def wait(self, job_id: str, timeout: float | None = None) -> JobPublic:
        """The job once it has finished (succeeded, failed or cancelled); ``TimeoutError`` after ``timeout`` s."""
        deadline = None if timeout is None else time.monotonic() + timeout
        for attempt in itertools.count():
            job = self.job(job_id)
            if _finished(job):
                return job
            if deadline is not None and time.monotonic() >= deadline:
                raise _timed_out(job_id, timeout, job)
            pause = _poll_interval(attempt)
            time.sleep(pause if deadline is None else max(0.0, min(pause, deadline - time.monotonic())))
        raise AssertionError("unreachable: the loop ends by a return or a raise")

    def events(self, job_id: str, *, last_event_id: str | None = None) -> Iterator[JobEvent]:
        """The job's events until its ``end``; a broken stream is reopened with ``Last-Event-ID`` (so no
        iteration comes twice), retrying like any request. ``last_event_id`` skips iterations up to it."""
        stream = _EventStream(job_id, last_event_id, self._retry)
        while True:
            call, error = stream.open(), None
            try:
                with self._http.stream(
                    "GET", call.path, headers=call.headers, timeout=stream.timeout(self._http)
                ) as response:
                    if not response.is_success:
                        response.read()
                    stream.check(call, response)
                    for line in response.iter_lines():
                        event = stream.feed(line)
                        if event is not None:
                            yield event
                            if stream.ended:
                                return
            except (httpx.TransportError, _Retryable) as exc:
                error = exc
            time.sleep(stream.retry_delay(call, error))

    def analyze(self, plans: Any, instance: Any = None, *, detail: Detail = "default", **params: Any) -> Analysis:
        """The analysis of a joint plan (``params``: gamma, epsilon, tau, seed, tucker_ranks, rank_time_limit);
        its CP factors (``cp``) with ``detail="full"`` only."""
        return Analysis.model_validate(self._request(_analyze_call(plans, instance, detail, params)).json())

    def presets(self) -> list[PresetInfo]:
        return [PresetInfo.model_validate(p) for p in self._request(_Call("GET", "/presets")).json()]

    def preset(self, name: str, seed: int = 0) -> dict[str, Any]:
        return self._request(_Call("GET", f"/presets/{name}", params={"seed": seed})).json()

    def llm_profiles(self) -> LLMProfilesPublic:
        """The LLM profiles a solve may name in ``config.llm.profile`` (never a key)."""
        return LLMProfilesPublic.model_validate(self._request(_Call("GET", "/llm/profiles")).json())

    def create_experiment(
        self,
        *,
        presets: list[str] | None = None,
        instances: list[Any] | None = None,
        seeds: list[int] | None = None,
        methods: list[str] | None = None,
        profiles: list[str] | None = None,
        config: dict[str, Any] | None = None,
        idempotency_key: str | None = None,
    ) -> ExperimentPublic:
        """Start a grid of solves, one job per (preset or instance, seed, method, profile) with ``config``
        (``POST /experiments``); unset lists take the service's defaults."""
        call = _experiment_call(presets, instances, seeds, methods, profiles, config, idempotency_key)
        return ExperimentPublic.model_validate(self._request(call).json())

    def experiment(self, experiment_id: str) -> ExperimentPublic:
        """An experiment's progress and its table per cell."""
        return ExperimentPublic.model_validate(self._request(_Call("GET", f"/experiments/{experiment_id}")).json())

    def wait_experiment(self, experiment_id: str, timeout: float | None = None) -> ExperimentPublic:
        """The experiment once every job of it has finished; ``TimeoutError`` after ``timeout`` s."""
        deadline = None if timeout is None else time.monotonic() + timeout
        for attempt in itertools.count():
            experiment = self.experiment(experiment_id)
            if _experiment_finished(experiment):
                return experiment
            if deadline is not None and time.monotonic() >= deadline:
                raise _experiment_timed_out(experiment, timeout)
            pause = _poll_interval(attempt)
            time.sleep(pause if deadline is None else max(0.0, min(pause, deadline - time.monotonic())))
        raise AssertionError("unreachable: the loop ends by a return or a raise")

    def experiment_csv(self, experiment_id: str) -> str:
        """One row per job of the experiment, as CSV."""
        return self._request(_Call("GET", f"/experiments/{experiment_id}.csv")).text


class _Retryable(Exception):
    def __init__(self, response: httpx.Response):
        self.response = response


class JobHandle:
    """A submitted job: ``id``, and the client's job methods bound to it."""

    def __init__(self, client: Client, accepted: SolveAccepted):
        self.client = client
        self.accepted = accepted
        self.id = accepted.job_id

    def __repr__(self) -> str:
        return f"JobHandle({self.id!r})"

    def get(self) -> JobPublic:
        return self.client.job(self.id)

    def wait(self, timeout: float | None = None) -> JobPublic:
        return self.client.wait(self.id, timeout)

    def events(self, *, last_event_id: str | None = None) -> Iterator[JobEvent]:
        return self.client.events(self.id, last_event_id=last_event_id)

    def cancel(self) -> JobPublic:
        return self.client.cancel(self.id)

    def iterations(self) -> IterationsPublic:
        return self.client.iterations(self.id)

    def deliveries(self) -> DeliveriesPublic:
        return self.client.deliveries(self.id)


# ---------------------------------------------------------------- asyncio


class AsyncClient:
    """:class:`Client` for asyncio: the same methods, awaited (``events`` is an async iterator)."""

    def __init__(
        self,
        base_url: str = DEFAULT_BASE_URL,
        *,
        api_key: str | None = None,
        timeout: float = 30.0,
        max_retries: int = 5,
        backoff: float = 0.5,
        max_backoff: float = 30.0,
        transport: httpx.AsyncBaseTransport | None = None,
    ):
        self._retry = _Retry(max_retries, backoff, max_backoff)
        self._http = httpx.AsyncClient(
            base_url=base_url, headers=_headers(api_key), timeout=timeout, transport=transport
        )

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def _request(self, call: _Call) -> httpx.Response:
        for attempt in itertools.count():  # until a response is final or delay() says stop
            try:
                response = await self._http.request(
                    call.method, call.path, json=call.json, params=call.params, headers=call.headers
                )
            except httpx.TransportError as exc:
                delay = self._retry.delay(attempt, None)
                if delay is None:
                    raise
                reason = f"{type(exc).__name__}: {exc}"
            else:
                delay = self._retry.delay(attempt, response) if _should_retry(response) else None
                if delay is None:
                    return _checked(call, response)
                reason = f"HTTP {response.status_code}"
            _log_retry(call, reason, delay, attempt, self._retry.max_retries)
            await asyncio.sleep(delay)
        raise AssertionError("unreachable: the loop ends by a return or a raise")

    async def solve(
        self,
        *,
        instance: Any = None,
        preset: str | None = None,
        seed: int | None = None,
        config: SolveConfig | dict[str, Any] | None = None,
        callback_url: str | None = None,
        callback_secret: str | None = None,
        idempotency_key: str | None = None,
    ) -> AsyncJobHandle:
        call = _solve_call(instance, preset, seed, config, callback_url, callback_secret, idempotency_key)
        return AsyncJobHandle(self, SolveAccepted.model_validate((await self._request(call)).json()))

    async def job(self, job_id: str) -> JobPublic:
        return JobPublic.model_validate((await self._request(_Call("GET", f"/jobs/{job_id}"))).json())

    async def jobs(self, *, status: JobStatus | str | None = None, limit: int = 50, offset: int = 0) -> JobsPublic:
        return JobsPublic.model_validate((await self._request(_jobs_call(status, limit, offset))).json())

    async def plans(self, job_id: str, format: str = "actions", *, offset: int = 0, limit: int = 10_000) -> PlansPublic:
        """The final plans of agents offset..offset+limit: ``actions``, ``rle`` (run-length) or ``paths``."""
        return PlansPublic.model_validate((await self._request(_plans_call(job_id, format, offset, limit))).json())

    async def lacam_solution(self, job_id: str) -> str:
        """The final plans as lacam3's ``result.txt`` ``solution=`` lines."""
        return (await self._request(_plans_call(job_id, "lacam", 0, 1))).text

    async def iterations(self, job_id: str) -> IterationsPublic:
        response = await self._request(_Call("GET", f"/jobs/{job_id}/iterations"))
        return IterationsPublic.model_validate(response.json())

    async def iteration(self, job_id: str, k: int) -> IterationPublic:
        return IterationPublic.model_validate((await self._request(_iteration_call(job_id, k, "default"))).json())

    async def iteration_record(self, job_id: str, k: int) -> IterationRecord:
        return IterationRecord.model_validate((await self._request(_iteration_call(job_id, k, "full"))).json())

    async def constraints(
        self, job_id: str, k: int, *, which: ConstraintList = "given", agent: str | None = None
    ) -> ConstraintsPublic:
        response = await self._request(_constraints_call(job_id, k, which, agent))
        return ConstraintsPublic.model_validate(response.json())

    async def planner_calls(self, job_id: str, k: int, *, agent: str | None = None) -> PlannerCallsPublic:
        response = await self._request(_planner_calls_call(job_id, k, agent))
        return PlannerCallsPublic.model_validate(response.json())

    async def deliveries(self, job_id: str) -> DeliveriesPublic:
        response = await self._request(_Call("GET", f"/jobs/{job_id}/deliveries"))
        return DeliveriesPublic.model_validate(response.json())

    async def cancel(self, job_id: str) -> JobPublic:
        return JobPublic.model_validate((await self._request(_Call("POST", f"/jobs/{job_id}/cancel"))).json())

    async def wait(self, job_id: str, timeout: float | None = None) -> JobPublic:
        deadline = None if timeout is None else time.monotonic() + timeout
        for attempt in itertools.count():
            job = await self.job(job_id)
            if _finished(job):
                return job
            if deadline is not None and time.monotonic() >= deadline:
                raise _timed_out(job_id, timeout, job)
            pause = _poll_interval(attempt)
            await asyncio.sleep(pause if deadline is None else max(0.0, min(pause, deadline - time.monotonic())))
        raise AssertionError("unreachable: the loop ends by a return or a raise")

    async def events(self, job_id: str, *, last_event_id: str | None = None) -> AsyncIterator[JobEvent]:
        stream = _EventStream(job_id, last_event_id, self._retry)
        while True:
            call, error = stream.open(), None
            try:
                async with self._http.stream(
                    "GET", call.path, headers=call.headers, timeout=stream.timeout(self._http)
                ) as response:
                    if not response.is_success:
                        await response.aread()
                    stream.check(call, response)
                    async for line in response.aiter_lines():
                        event = stream.feed(line)
                        if event is not None:
                            yield event
                            if stream.ended:
                                return
            except (httpx.TransportError, _Retryable) as exc:
                error = exc
            await asyncio.sleep(stream.retry_delay(call, error))

    async def analyze(self, plans: Any, instance: Any = None, *, detail: Detail = "default", **params: Any) -> Analysis:
        return Analysis.model_validate((await self._request(_analyze_call(plans, instance, detail, params))).json())

    async def presets(self) -> list[PresetInfo]:
        return [PresetInfo.model_validate(p) for p in (await self._request(_Call("GET", "/presets"))).json()]

    async def preset(self, name: str, seed: int = 0) -> dict[str, Any]:
        return (await self._request(_Call("GET", f"/presets/{name}", params={"seed": seed}))).json()

    async def llm_profiles(self) -> LLMProfilesPublic:
        return LLMProfilesPublic.model_validate((await self._request(_Call("GET", "/llm/profiles"))).json())

    async def create_experiment(
        self,
        *,
        presets: list[str] | None = None,
        instances: list[Any] | None = None,
        seeds: list[int] | None = None,
        methods: list[str] | None = None,
        profiles: list[str] | None = None,
        config: dict[str, Any] | None = None,
        idempotency_key: str | None = None,
    ) -> ExperimentPublic:
        call = _experiment_call(presets, instances, seeds, methods, profiles, config, idempotency_key)
        return ExperimentPublic.model_validate((await self._request(call)).json())

    async def experiment(self, experiment_id: str) -> ExperimentPublic:
        response = await self._request(_Call("GET", f"/experiments/{experiment_id}"))
        return ExperimentPublic.model_validate(response.json())

    async def wait_experiment(self, experiment_id: str, timeout: float | None = None) -> ExperimentPublic:
        deadline = None if timeout is None else time.monotonic() + timeout
        for attempt in itertools.count():
            experiment = await self.experiment(experiment_id)
            if _experiment_finished(experiment):
                return experiment
            if deadline is not None and time.monotonic() >= deadline:
                raise _experiment_timed_out(experiment, timeout)
            pause = _poll_interval(attempt)
            await asyncio.sleep(pause if deadline is None else max(0.0, min(pause, deadline - time.monotonic())))
        raise AssertionError("unreachable: the loop ends by a return or a raise")

    async def experiment_csv(self, experiment_id: str) -> str:
        return (await self._request(_Call("GET", f"/experiments/{experiment_id}.csv"))).text


class AsyncJobHandle:
    """:class:`JobHandle` for the :class:`AsyncClient`."""

    def __init__(self, client: AsyncClient, accepted: SolveAccepted):
        self.client = client
        self.accepted = accepted
        self.id = accepted.job_id

    def __repr__(self) -> str:
        return f"AsyncJobHandle({self.id!r})"

    async def get(self) -> JobPublic:
        return await self.client.job(self.id)

    async def wait(self, timeout: float | None = None) -> JobPublic:
        return await self.client.wait(self.id, timeout)

    def events(self, *, last_event_id: str | None = None) -> AsyncIterator[JobEvent]:
        return self.client.events(self.id, last_event_id=last_event_id)

    async def cancel(self) -> JobPublic:
        return await self.client.cancel(self.id)

    async def iterations(self) -> IterationsPublic:
        return await self.client.iterations(self.id)

    async def deliveries(self) -> DeliveriesPublic:
        return await self.client.deliveries(self.id)
