"""The LLM planner: any OpenAI-compatible chat endpoint through the official ``openai`` SDK's async clients.

Kinds: ``openai`` uses ``AsyncOpenAI`` (OpenAI; vLLM, Ollama, llama.cpp server with ``OPENAI_BASE_URL``);
``azure`` uses ``AsyncAzureOpenAI`` (``AZURE_OPENAI_ENDPOINT``, ``AZURE_OPENAI_API_KEY``, ``OPENAI_API_VERSION``;
the model is the deployment name). The settings are one :class:`~app.llm.settings.LLMEnvironment`, under a
solve's ``config.llm``; what each kind of endpoint is sent is :func:`app.llm.requests.request_parameters`.
A profile (:mod:`app.llm.profiles`) gives that object its endpoint, model and settings, and the planner its
prices (each call's ``cost_usd``) and its own request budget; with ``config.llm.cache`` the recorded answers
(:mod:`app.llm.answers`) are asked before a request is sent and given its answer after.

One ``plan`` call: the prompt states the grid, obstacles, the agent's start, pickups, goal, the horizon, the
actions and the coordinate convention, then the constraints as the paper's text templates. The answer is
parsed leniently (:func:`parse_actions`; a strict JSON schema is asked for where the endpoint takes one) and
checked by simulating the agent alone. An answer cut at its token budget is asked again once with the budget
doubled (up to the cap); a wrong answer gets one follow-up message with the validation error (itself retried
once when cut). So an agent costs at most 4 requests, beside transport retries and one-time adaptations.

What a planner does with each error (docs/configuration.md, "LLM endpoints"):

- 401, 403 (the key), 404 (the model or deployment), 429 ``insufficient_quota`` and any other 4xx that is not
  adaptable raise :class:`~app.core.loop.planner.PlannerFailure`: the solve fails, quoting the endpoint with
  any key redacted.
- 400 ``unsupported_parameter`` / ``unsupported_value`` (or about ``response_format``): the same request again,
  the parameter translated or dropped, remembered (:mod:`app.llm.adaptations`).
- 408, 409, 429, 5xx, timeouts, refused connections: retried (``retries``), then the fallback plan.
- ``context_length_exceeded``, a content filter, a refusal, an answer that stays cut or wrong: the fallback plan.

Every call records the kinds of error it met (``PlannerCall.error_kinds``); ``plan`` never raises for one
agent's bad answer; cancellation propagates.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import json
import logging
import os
import random
import re
import ssl
import time
from dataclasses import dataclass, field
from typing import Any, Literal

import openai
from pydantic import SecretStr

from app.core.domain import ACTIONS, Instance
from app.core.loop import refine
from app.core.loop.builtin_planner import BuiltinPlanner
from app.core.loop.planner import TRANSPORT_ERRORS, AgentProblem, Planner, PlannerCall, PlannerFailure, PlanResult
from app.core.models import LLMSettings, SolveConfig, SolveResult
from app.core.simulate import simulate, single_agent_instance
from app.llm import adaptations
from app.llm.adaptations import Adaptations
from app.llm.answers import AnswerMissing, AnswerStore, StoredAnswer, answer_key, request_identity
from app.llm.budget import DEFAULT_PAUSE_SECONDS, LLMBudget, LLMBudgetSettings, Start
from app.llm.pg_budget import LEASE_MARGIN_SECONDS, PostgresBudget
from app.llm.profiles import Prices, read_environment, select_profile
from app.llm.requests import (
    answer_budget,
    expected_tokens,
    joint_schema,
    plan_schema,
    reported_tokens,
    request_parameters,
    request_seed,
)
from app.llm.retry import retry_after_seconds
from app.llm.settings import DEFAULT_TIMEOUT, ENV_PREFIX, LLMEnvironment, ResolvedLLM, resolve

log = logging.getLogger("tensor_coord.llm")

SYSTEM_PROMPT = (
    "You plan the actions of robots on a grid for a multi-robot delivery task. Answer with JSON only, no explanations."
)


# ---------------------------------------------------------------- parsing answers

_ALIASES = {
    "move-n": "move-N",
    "n": "move-N",
    "north": "move-N",
    "up": "move-N",
    "move-north": "move-N",
    "move-up": "move-N",
    "move-s": "move-S",
    "s": "move-S",
    "south": "move-S",
    "down": "move-S",
    "move-south": "move-S",
    "move-down": "move-S",
    "move-e": "move-E",
    "e": "move-E",
    "east": "move-E",
    "right": "move-E",
    "move-east": "move-E",
    "move-right": "move-E",
    "move-w": "move-W",
    "w": "move-W",
    "west": "move-W",
    "left": "move-W",
    "move-west": "move-W",
    "move-left": "move-W",
    "pick-up": "pick-up",
    "pickup": "pick-up",
    "pick": "pick-up",
    "grab": "pick-up",
    "collect": "pick-up",
    "put-down": "put-down",
    "putdown": "put-down",
    "put": "put-down",
    "drop": "put-down",
    "drop-off": "put-down",
    "dropoff": "put-down",
    "deliver": "put-down",
    "place": "put-down",
    "wait": "wait",
    "stay": "wait",
    "hold": "wait",
    "idle": "wait",
    "noop": "wait",
    "no-op": "wait",
    "none": "wait",
}
_PLAN_KEYS = ("actions", "plan", "moves", "steps")
_FENCE = re.compile(r"```[A-Za-z0-9_-]*\s*\n?(.*?)```", re.DOTALL)


class AnswerError(ValueError):
    """An answer that is not an acceptable plan; the message is fed back to the model."""


def normalize_action(value: Any) -> str:
    """``north``, ``N``, ``up``, ``move_north``, ``pickup``, ``drop``, ``stay`` ... to an action of ``ACTIONS``."""
    if isinstance(value, dict):
        value = next((value[k] for k in ("action", "move", "a") if k in value), None)
    if not isinstance(value, str):
        raise AnswerError(f"{json.dumps(value)[:40]} is not an action")
    key = re.sub(r"[\s_]+", "-", value.strip().lower())
    if key in _ALIASES:
        return _ALIASES[key]
    raise AnswerError(f"{value!r} is not an action (expected one of {', '.join(ACTIONS)})")


def _json_values(text: str) -> list[Any]:
    """Every JSON value found in the text: the whole text, fenced blocks, then values embedded in prose."""
    found: list[Any] = []
    candidates = [text] + _FENCE.findall(text)
    decoder = json.JSONDecoder()
    for candidate in candidates:
        try:
            found.append(json.loads(candidate))
            continue
        except ValueError:
            pass
        for start in (m.start() for m in re.finditer(r"[\[{]", candidate)):
            try:
                value, _ = decoder.raw_decode(candidate, start)
            except ValueError:
                continue
            found.append(value)
            break
    return found


def _action_list(value: Any) -> list | None:
    if isinstance(value, list):
        return value
    if isinstance(value, dict):
        for key in _PLAN_KEYS:
            if isinstance(value.get(key), list):
                return value[key]
    return None


def parse_actions(text: str | None) -> list[str]:
    """The action list of an answer: ``{"actions": [...]}``, fenced code, a bare list, or JSON inside prose.

    Raises :class:`AnswerError` saying what is wrong.
    """
    if not text or not text.strip():
        raise AnswerError("the answer is empty")
    for value in _json_values(text):
        actions = _action_list(value)
        if actions is not None:
            return [normalize_action(a) for a in actions]
    raise AnswerError('no JSON object {"actions": [...]} found in the answer')


def parse_joint_actions(text: str | None, agent_ids: list[str]) -> dict[str, list[str] | AnswerError]:
    """Per agent, its action list from ``{"plans": {"id": [...], ...}}`` (or a mapping by id, or lists in agent
    order), or the :class:`AnswerError` for that agent."""
    if not text or not text.strip():
        raise AnswerError("the answer is empty")
    for value in _json_values(text):
        plans = value.get("plans", value) if isinstance(value, dict) else value
        if isinstance(plans, list) and len(plans) == len(agent_ids):
            plans = dict(zip(agent_ids, plans))
        if not isinstance(plans, dict) or not any(aid in plans for aid in agent_ids):
            continue
        out: dict[str, list[str] | AnswerError] = {}
        for aid in agent_ids:
            actions = _action_list(plans.get(aid))
            if actions is None:
                out[aid] = AnswerError(f"no plan for robot {aid}")
                continue
            try:
                out[aid] = [normalize_action(a) for a in actions]
            except AnswerError as exc:
                out[aid] = exc
        return out
    raise AnswerError('no JSON object {"plans": {"<robot id>": [...], ...}} found in the answer')


def check_plan(problem: AgentProblem, actions: list[str]) -> None:
    """Raise :class:`AnswerError` unless the actions are exactly T valid actions that achieve the agent's task
    (checked by simulating the agent alone)."""
    horizon = problem.horizon
    if len(actions) != horizon:
        raise AnswerError(f"the plan has {len(actions)} actions; exactly {horizon} are required")
    alone = _with_horizon(single_agent_instance(problem.instance, problem.agent_id), horizon)
    result = simulate(alone, {problem.agent_id: actions})
    if result.invalid_actions:
        reasons = "; ".join(f"step {e.t}: {e.reason}" for e in result.invalid_actions[:3])
        raise AnswerError(f"invalid actions ({reasons})")
    if not result.agent_success[problem.agent_id]:
        raise AnswerError(f"the plan does not achieve the task: {_task_sentence(problem.agent)}")


def _with_horizon(instance: Instance, horizon: int) -> Instance:
    return instance if instance.horizon == horizon else instance.model_copy(update={"horizon": horizon})


# ---------------------------------------------------------------- prompts


def _cell(c) -> str:
    return f"[{c[0]}, {c[1]}]"


def _task_sentence(agent) -> str:
    if agent.pickups:
        cells = ", then ".join(_cell(p) for p in agent.pickups)
        return (
            f"go to {cells} in this order and do pick-up at each, then go to the goal {_cell(agent.goal)} "
            "and do put-down there"
        )
    return f"be at the goal {_cell(agent.goal)} at the last timestep"


def _world_text(instance: Instance, horizon: int) -> list[str]:
    grid = instance.grid
    obstacles = ", ".join(_cell(c) for c in grid.obstacles) or "none"
    return [
        f"Grid: {grid.width} x {grid.height} cells [x, y] with 0 <= x < {grid.width} and 0 <= y < {grid.height}.",
        f"Obstacles: {obstacles}.",
        "Actions: " + ", ".join(ACTIONS) + ".",
        "move-N is y+1, move-S is y-1, move-E is x+1, move-W is x-1. A move off the grid or into an obstacle "
        "is invalid; pick-up works only at your next pickup cell, put-down only at your goal.",
        f"Horizon: {horizon} timesteps; action t moves you from timestep t to t+1 (timestep 0 is the start).",
    ]


def _robot_text(agent) -> str:
    pickups = ", ".join(_cell(p) for p in agent.pickups) or "none"
    return f"Robot {agent.id}: start {_cell(agent.start)}, pickups in order: {pickups}, goal {_cell(agent.goal)}."


def agent_prompt(problem: AgentProblem) -> str:
    """The user message for one agent."""
    agent = problem.agent
    lines = _world_text(problem.instance, problem.horizon)
    lines += ["", f"You are Robot {agent.id}. Start {_cell(agent.start)}.", f"Task: {_task_sentence(agent)}."]
    if problem.constraints:
        lines += ["", "Constraints:"] + [f"{k}. {c.text}" for k, c in enumerate(problem.constraints, 1)]
    if problem.reserved:
        lines += ["", "Other robots already planned; their cells at timesteps 0, 1, 2, ... are:"]
        lines += [f"Robot {rid}: " + " ".join(_cell(c) for c in cells) for rid, cells in problem.reserved.items()]
        lines.append("Never be in the same cell as another robot at the same timestep, and never swap cells.")
    lines += [
        "",
        f'Answer with JSON only: {{"actions": ["move-N", ...]}} with exactly {problem.horizon} actions '
        "(use wait when done).",
    ]
    return "\n".join(lines)


def joint_prompt(problems: list[AgentProblem]) -> str:
    """The user message asking for every agent's plan at once (baseline B3)."""
    first = problems[0]
    horizon = first.horizon
    lines = _world_text(first.instance, horizon) + ["", "Robots:"]
    lines += [_robot_text(p.agent) + f" Task: {_task_sentence(p.agent)}." for p in problems]
    lines += ["", "No two robots may be in the same cell at the same timestep, and no two robots may swap cells."]
    example = ", ".join(f'"{p.agent_id}": [...]' for p in problems)
    lines += [
        "",
        f'Answer with JSON only: {{"plans": {{{example}}}}} with exactly {horizon} actions per robot '
        "(use wait when done).",
    ]
    return "\n".join(lines)


def _follow_up(error: str, horizon: int) -> str:
    return (
        f"Your answer was not accepted: {error}. Answer again with JSON only: "
        f'{{"actions": [...]}} with exactly {horizon} actions.'
    )


# ---------------------------------------------------------------- the planner

MAX_ADAPTATIONS = 4  # lessons one request may need (token limit, temperature, response_format, one more)
_KEY_PATTERN = re.compile(r"\bsk-[A-Za-z0-9_\-*]{2,}")


@dataclass
class _Exchange:
    """One request's outcome: the answer, or the error that ends it (``error``, of ``kind``)."""

    budget: int
    text: str | None = None
    finish_reason: str | None = None
    prompt_tokens: int | None = None
    completion_tokens: int | None = None
    reasoning_tokens: int | None = None
    cached_tokens: int | None = None
    retries: int = 0
    error: str | None = None
    kind: str | None = None
    met: list[str] = field(default_factory=list)  # kinds met on the way, such as an adapted parameter
    replayed: bool = False  # from the recorded answers: no request was sent

    @property
    def cut(self) -> bool:
        return self.error is None and self.finish_reason == "length"


class LLMPlanner:
    """Plans each agent with one chat request (plus one follow-up for a wrong answer).

    ``kind`` is ``openai`` or ``azure``; ``fallback`` is ``wait`` or ``builtin``; ``environment`` gives the
    server's settings and the endpoint (default: this process' environment, read now), under ``settings``
    (a solve's ``config.llm``). Raises :class:`PlannerFailure` at construction when no model is configured or
    the endpoint's key or address is missing, naming the variable.
    """

    def __init__(
        self,
        settings: LLMSettings | None = None,
        *,
        kind: Literal["openai", "azure"] = "openai",
        fallback: Literal["wait", "builtin"] = "wait",
        environment: LLMEnvironment | None = None,
        prices: Prices | None = None,
        profile: str | None = None,
        answers: AnswerStore | None = None,
    ):
        if kind not in ("openai", "azure"):
            raise ValueError(f"planner kind {kind!r} is not an LLM kind (expected 'openai' or 'azure')")
        if fallback not in ("wait", "builtin"):
            raise ValueError(f"fallback {fallback!r} is not one of 'wait', 'builtin'")
        environment = environment or read_environment()
        self.settings: ResolvedLLM = resolve(kind, settings, environment)
        if not self.settings.model:
            raise PlannerFailure(
                f"no LLM model configured for the {kind} planner: set {ENV_PREFIX}MODEL or config.llm.model"
            )
        self.name = kind
        self.fallback = fallback
        self.prices = prices  # None: the cost of a call is unknown
        self.profile = profile
        self.cache = settings.cache if settings is not None else "off"
        if self.cache != "off" and answers is None:
            raise ValueError(f"config.llm.cache {self.cache!r} needs the recorded answers of a service's database")
        self._answers = answers
        self._secrets = [s.get_secret_value() for s in (environment.api_key, environment.azure_api_key) if s]
        self._client = _make_client(kind, self.settings, environment)
        self.endpoint = str(self._client.base_url).rstrip("/")
        self._slots = asyncio.Semaphore(self.settings.concurrency)
        self._budget = request_budget(environment)
        self._lessons = Adaptations(environment.budget_directory, self.endpoint, self.settings.model)
        self._builtin = None

    async def aclose(self) -> None:
        await self._client.close()
        if isinstance(self._budget, PostgresBudget):
            await self._budget.aclose()

    async def plan(self, problem: AgentProblem) -> PlanResult:
        async with self._slots:
            started = time.perf_counter()
            try:
                result = await self._plan_agent(problem)
            except AnswerMissing as exc:
                raise AnswerMissing(
                    f"the planner call of agent {problem.agent_id}, iteration {problem.iteration}: {exc}"
                ) from None
        result.call.latency_ms = (time.perf_counter() - started) * 1000
        return result

    async def plan_joint(self, problems: list[AgentProblem]) -> list[PlanResult]:
        """One chat request for all agents; each agent's plan is validated alone and falls back alone."""
        if not problems:
            return []
        first = problems[0]
        messages = [_message("user", joint_prompt(problems))]
        ids = [p.agent_id for p in problems]
        record = self._call(first)  # the one request is recorded once, on the first agent
        async with self._slots:
            started = time.perf_counter()
            try:
                exchange = await self._answer(
                    messages,
                    budget=answer_budget(self.settings, first.horizon * len(problems)),
                    seed=request_seed(first.seed, "*", first.iteration),
                    schema=joint_schema(ids),
                    call=record,
                )
            except AnswerMissing as exc:
                raise AnswerMissing(f"the joint planner call of iteration {first.iteration}: {exc}") from None
            latency = (time.perf_counter() - started) * 1000
        record.prompt, record.response = _transcript(messages), exchange.text
        per_agent: dict[str, list[str] | AnswerError] = {}
        error, kind = exchange.error, exchange.kind
        if error is None:
            try:
                per_agent = parse_joint_actions(_answer_text(exchange), ids)
            except AnswerError as exc:
                error, kind = str(exc), "truncated" if exchange.cut else "invalid_answer"
        results = []
        for k, problem in enumerate(problems):
            call = record if k == 0 else self._call(problem)
            call.latency_ms = latency
            actions = per_agent.get(problem.agent_id)
            agent_error, agent_kind = error, kind
            if isinstance(actions, AnswerError):
                agent_error, agent_kind, actions = str(actions), "invalid_answer", None
            if actions is not None:
                try:
                    check_plan(problem, actions)
                except AnswerError as exc:
                    agent_error, agent_kind, actions = str(exc), "invalid_answer", None
            if actions is None:
                results.append(await self._fall_back(problem, call, agent_error or "no plan", agent_kind))
            else:
                results.append(PlanResult(actions=actions, call=call))
        return results

    def _call(self, problem: AgentProblem) -> PlannerCall:
        return PlannerCall(
            agent_id=problem.agent_id,
            planner=self.name,
            model=self.settings.model,
            iteration=problem.iteration,
            profile=self.profile,
        )

    async def _plan_agent(self, problem: AgentProblem) -> PlanResult:
        messages = [_message("user", agent_prompt(problem))]
        call = self._call(problem)
        seed = request_seed(problem.seed, problem.agent_id, problem.iteration)
        budget = answer_budget(self.settings, problem.horizon)
        answers: list[str] = []
        for attempt in range(2):
            exchange = await self._answer(messages, budget=budget, seed=seed, schema=plan_schema(), call=call)
            budget = exchange.budget
            if exchange.text is not None:
                answers.append(exchange.text)
            call.prompt = _transcript(messages)
            call.response = "\n\n[follow-up answer]\n".join(answers) if answers else None
            if exchange.error is not None:  # no answer, or one that asking again would not change
                return await self._fall_back(problem, call, exchange.error, exchange.kind)
            try:
                actions = parse_actions(_answer_text(exchange))
                check_plan(problem, actions)
                call.error = None
                return PlanResult(actions=actions, call=call)
            except AnswerError as exc:
                call.error = str(exc)
                kind = "truncated" if exchange.cut else "invalid_answer"
                if attempt == 0:
                    _note(call, kind)
                    call.retries += 1
                    messages = messages + [
                        _message("assistant", exchange.text or ""),
                        _message("user", _follow_up(str(exc), problem.horizon)),
                    ]
        return await self._fall_back(problem, call, call.error or "no valid plan", kind)

    async def _answer(self, messages: list[dict], *, budget: int, seed: int, schema: dict, call: PlannerCall):
        """One answer: a request and, when its answer is cut at the budget, one more with the budget doubled
        (up to the cap)."""
        exchange = await self._exchange(messages, budget=budget, seed=seed, schema=schema)
        _add_usage(call, exchange, self.prices)
        doubled = min(2 * budget, self.settings.token_cap)
        if exchange.cut:
            _note(call, "truncated")
            if doubled > budget:
                call.retries += 1
                exchange = await self._exchange(messages, budget=doubled, seed=seed, schema=schema)
                _add_usage(call, exchange, self.prices)
        return exchange

    async def _exchange(self, messages: list[dict], *, budget: int, seed: int, schema: dict) -> _Exchange:
        """One chat completion, through the recorded answers (``config.llm.cache``), the transport retries and
        the endpoint's lessons.

        Each attempt goes through the budget; a 429 pauses the whole budget, so every solve sharing it slows
        down, not only this one. Raises :class:`PlannerFailure` for an answer that retrying cannot fix, and
        :class:`~app.llm.answers.AnswerMissing` for a request with no recorded answer under ``cache: "read"``."""
        exchange = _Exchange(budget=budget)
        full = [_message("system", SYSTEM_PROMPT)] + messages
        configured = request_parameters(self.settings, full, budget=budget, seed=seed, schema=schema)
        identity, key = self._request_key(configured)
        if self.cache in ("read", "readwrite"):
            assert self._answers is not None
            stored = await asyncio.to_thread(self._answers.get, key)
            if stored is not None:
                return _replayed_exchange(stored, budget)
            if self.cache == "read":
                raise AnswerMissing(f"config.llm.cache is 'read' and no answer is recorded for its request (key {key})")
        attempt = 0
        while True:
            sent = adaptations.apply(configured, self._lessons.lessons())
            try:
                async with self._budget_request(expected_tokens(sent)) as start:
                    raw = await self._client.chat.completions.with_raw_response.create(**sent)
                    completion = raw.parse()
                    start.used = reported_tokens(completion)
                break
            except openai.APIStatusError as exc:
                if exc.status_code == 400 and len(exchange.met) < MAX_ADAPTATIONS and self._adapt(exc, sent):
                    exchange.met.append(_adapted_kind(exc, sent))
                    exchange.retries += 1
                    continue
                kind = _status_kind(exc)
                if kind is None:
                    raise PlannerFailure(self._refusal(exc)) from None
                wait = self._retry_wait(exc, attempt, kind) if kind in TRANSPORT_ERRORS else None
                if wait is None:
                    exchange.error, exchange.kind = self._scrub(_describe_error(exc)), kind
                    return exchange
            except openai.APIError as exc:  # no answer: a timeout, a refused connection
                kind = "timeout" if isinstance(exc, openai.APITimeoutError) else "connection"
                wait = self._retry_wait(exc, attempt, kind)
                if wait is None:
                    exchange.error, exchange.kind = self._scrub(_describe_error(exc)), kind
                    return exchange
            except ValueError as exc:  # the body is not JSON
                exchange.error = self._scrub(f"the endpoint's answer is not a chat completion: {exc}")
                exchange.kind = "server_error"
                return exchange
            attempt += 1
            exchange.retries += 1
            await asyncio.sleep(wait)
        _read_completion(exchange, completion)
        if self.cache in ("write", "readwrite") and exchange.error is None and exchange.text is not None:
            assert self._answers is not None
            await asyncio.to_thread(self._answers.put, key, identity, _stored_answer(exchange))
        return exchange

    def _adapt(self, exc: openai.APIStatusError, sent: dict) -> bool:
        """Learn from a 400 about one parameter of ``sent`` (True: send the request again)."""
        lesson = adaptations.lesson_from(exc.code, exc.param, _message_of(exc), sent)
        if lesson is None or adaptations.apply(sent, {lesson[0]: lesson[1]}) == sent:
            return False
        parameter, action = lesson
        if self._lessons.learn(parameter, action):
            instead = "leaving it out" if action == adaptations.DROP else f"sending {action} instead"
            log.warning(
                "%s (%s) does not take %s: %s; %s from now on",
                self.endpoint,
                self.settings.model,
                parameter,
                self._scrub(_message_of(exc)),
                instead,
            )
        return True

    def _refusal(self, exc: openai.APIStatusError) -> str:
        code = f" {exc.code}" if exc.code else ""
        return self._scrub(
            f"the {self.name} endpoint {self.endpoint} refused model {self.settings.model!r}: "
            f"HTTP {exc.status_code}{code}: {_message_of(exc)}"
        )

    def _request_key(self, configured: dict) -> tuple[dict, str]:
        """The identity of a request and its key in the answer store (:mod:`app.llm.answers`): the parameters
        as configured (token limit, temperature, seed, reasoning effort, structured output), before any
        adaptation to the endpoint."""
        params = {name: value for name, value in configured.items() if name not in ("model", "messages")}
        identity = request_identity(
            self.name, str(self._client.base_url), self.settings.model, params, configured["messages"]
        )
        return identity, answer_key(identity)

    def _budget_request(self, tokens: int):
        if self._budget is None:
            return contextlib.nullcontext(Start(time=time.time(), tokens=tokens))
        return self._budget.request(tokens)

    def _retry_wait(self, exc: openai.APIError, attempt: int, kind: str) -> float | None:
        """Seconds before retrying a failed attempt, or None to give up: the server's Retry-After when it gives
        one (a 429 also pauses the budget for it), else 0.5 s doubling up to 8 s, as the SDK does."""
        response = getattr(exc, "response", None)
        asked = retry_after_seconds(response.headers) if response is not None else None
        if kind == "rate_limited" and self._budget is not None:
            self._budget.slow_down(DEFAULT_PAUSE_SECONDS if asked is None else asked)
        if attempt >= self.settings.retries:
            return None
        if asked is not None and 0 <= asked <= 60:
            return asked
        return min(0.5 * 2**attempt, 8.0) * (1 - 0.25 * random.random())

    async def _fall_back(self, problem: AgentProblem, call: PlannerCall, error: str, kind: str | None) -> PlanResult:
        call.error = error
        call.valid = False
        call.fallback = self.fallback
        _note(call, kind or "invalid_answer", last=True)
        if self.fallback == "builtin":
            actions = (await self._builtin_planner().plan(problem)).actions
        else:
            actions = ["wait"] * problem.horizon
        return PlanResult(actions=actions, call=call)

    def _builtin_planner(self):
        if self._builtin is None:
            self._builtin = BuiltinPlanner(noise=0.0)
        return self._builtin

    def _scrub(self, text: str) -> str:
        """``text`` with the API keys, and anything that looks like an OpenAI key, redacted."""
        for secret in self._secrets:
            if len(secret) >= 4:
                text = text.replace(secret, "***")
        return _KEY_PATTERN.sub("sk-***", text)


def _answer_text(exchange: _Exchange) -> str | None:
    if exchange.cut:
        raise AnswerError(f"the answer was cut at {exchange.budget} tokens (finish_reason length)")
    return exchange.text


def _read_completion(exchange: _Exchange, completion: Any) -> None:
    """The answer, its finish reason and usage into ``exchange``; a refusal, a filtered or an empty answer is
    the exchange's error."""
    usage = getattr(completion, "usage", None)
    exchange.prompt_tokens = getattr(usage, "prompt_tokens", None)
    exchange.completion_tokens = getattr(usage, "completion_tokens", None)
    exchange.reasoning_tokens = getattr(getattr(usage, "completion_tokens_details", None), "reasoning_tokens", None)
    exchange.cached_tokens = getattr(getattr(usage, "prompt_tokens_details", None), "cached_tokens", None)
    try:
        choice = completion.choices[0]
        message = choice.message
    except (AttributeError, IndexError, TypeError):  # a body that is not a chat completion
        exchange.error, exchange.kind = "the endpoint returned empty content", "invalid_answer"
        return
    text = getattr(message, "content", None)
    exchange.text = text if isinstance(text, str) else None
    exchange.finish_reason = getattr(choice, "finish_reason", None)
    refusal = getattr(message, "refusal", None)
    if refusal:
        exchange.error, exchange.kind = f"the model refused: {refusal}", "refusal"
    elif exchange.finish_reason == "content_filter":
        exchange.error, exchange.kind = "the endpoint's content filter stopped the answer", "content_filter"
    elif exchange.finish_reason != "length" and not (exchange.text or "").strip():
        exchange.error, exchange.kind = "the endpoint returned empty content", "invalid_answer"


def _message_of(exc: openai.APIStatusError) -> str:
    body = exc.body
    if isinstance(body, dict) and isinstance(body.get("message"), str):
        return body["message"]
    return str(exc.message)


def _status_kind(exc: openai.APIStatusError) -> str | None:
    """The kind of a failed request's HTTP answer, or None when retrying cannot fix it (fatal)."""
    status, code = exc.status_code, exc.code or ""
    if status == 429:
        return None if code == "insufficient_quota" else "rate_limited"
    if status in (408, 409) or status >= 500:
        return "server_error"
    if code == "context_length_exceeded":
        return "context_length"
    if code in ("content_filter", "content_policy_violation"):
        return "content_filter"
    return None


def _adapted_kind(exc: openai.APIStatusError, sent: dict) -> str:
    lesson = adaptations.lesson_from(exc.code, exc.param, _message_of(exc), sent)
    return "structured_output_unsupported" if lesson and lesson[0] == "response_format" else "unsupported_parameter"


def _note(call: PlannerCall, kind: str, *, last: bool = False) -> None:
    """Record ``kind`` in the call's error kinds, once; ``last`` moves it to the end (the fallback's kind)."""
    if kind in call.error_kinds:
        if not last:
            return
        call.error_kinds.remove(kind)
    call.error_kinds.append(kind)


@functools.cache
def _tls_context() -> ssl.SSLContext:
    """One TLS context (the system's CA store; ``SSL_CERT_FILE``/``SSL_CERT_DIR`` honoured) for every client.

    Building one loads the CA bundle, about 25 ms of CPU, nearly all of what a new client costs: with many
    solves side by side that added up. Each planner keeps its own small connection pool (one pool shared by
    hundreds of connections measured slower per request).
    """
    return ssl.create_default_context()


def _secret(value) -> str | None:
    return value.get_secret_value() if value is not None else None


def _make_client(kind: str, settings: ResolvedLLM, environment: LLMEnvironment):
    """The SDK client, every endpoint setting given explicitly from ``environment``."""
    common = {
        "timeout": settings.timeout,
        "max_retries": 0,  # the planner retries, each attempt within the budget
        "http_client": _http_client(),
        "organization": environment.organization,
        "project": environment.project,
    }
    if kind == "azure":
        for variable, value in (
            ("AZURE_OPENAI_ENDPOINT", environment.azure_endpoint),
            ("OPENAI_API_VERSION", environment.api_version),
        ):
            if not value:
                raise PlannerFailure(f"the azure planner needs {variable} in the environment")
        try:
            return openai.AsyncAzureOpenAI(
                azure_endpoint=environment.azure_endpoint,
                api_key=_secret(environment.azure_api_key),
                api_version=environment.api_version,
                **common,
            )
        except openai.OpenAIError as exc:
            raise PlannerFailure(f"azure planner: {exc}") from None
    base_url = environment.base_url
    # Local servers (vLLM, Ollama, llama.cpp) ignore the key, but the SDK insists on one.
    api_key = _secret(environment.api_key) or ("unused" if base_url else None)
    if api_key is None:
        raise PlannerFailure("the openai planner needs OPENAI_API_KEY (or OPENAI_BASE_URL for a local server)")
    return openai.AsyncOpenAI(api_key=api_key, base_url=base_url, **common)


def request_budget(environment: LLMEnvironment) -> LLMBudget | PostgresBudget | None:
    """The shared request budget: in PostgreSQL with ``environment.budget_database`` (every worker on every
    host, named ``budget_name``), else in ``environment.budget_directory``, else None."""
    max_in_flight = environment.max_in_flight or None
    requests_per_minute = environment.requests_per_minute or None
    tokens_per_minute = environment.tokens_per_minute or None
    if environment.budget_database is not None:
        lease = (environment.timeout or DEFAULT_TIMEOUT) + LEASE_MARGIN_SECONDS
        return PostgresBudget(
            environment.budget_database,
            environment.budget_name,
            lease_seconds=lease,
            max_in_flight=max_in_flight,
            requests_per_minute=requests_per_minute,
            tokens_per_minute=tokens_per_minute,
        )
    if environment.budget_directory is None:
        return None
    return LLMBudget(
        LLMBudgetSettings(
            directory=environment.budget_directory,
            max_in_flight=max_in_flight,
            requests_per_minute=requests_per_minute,
            tokens_per_minute=tokens_per_minute,
        )
    )


def _http_client():
    """The SDK's own HTTP client with its defaults, and the shared TLS context."""
    return openai.DefaultAsyncHttpxClient(verify=_tls_context())


def _message(role: str, content: str) -> dict:
    return {"role": role, "content": content}


def _transcript(messages: list[dict]) -> str:
    return "\n\n".join(f"[{m['role']}]\n{m['content']}" for m in [_message("system", SYSTEM_PROMPT)] + messages)


def _add_usage(call: PlannerCall, exchange: _Exchange, prices: Prices | None) -> None:
    call.retries += exchange.retries
    call.replayed = call.replayed or exchange.replayed
    for name in ("prompt_tokens", "completion_tokens", "reasoning_tokens", "cached_tokens"):
        value = getattr(exchange, name)
        if value is not None:
            setattr(call, name, (getattr(call, name) or 0) + value)
    for kind in exchange.met:
        _note(call, kind)
    if prices is not None and exchange.replayed:  # a replayed answer costs nothing
        call.cost_usd = call.cost_usd or 0.0
    elif prices is not None and (exchange.prompt_tokens is not None or exchange.completion_tokens is not None):
        cost = prices.cost_usd(
            exchange.prompt_tokens or 0, exchange.completion_tokens or 0, exchange.cached_tokens or 0
        )
        call.cost_usd = (call.cost_usd or 0.0) + cost


def _replayed_exchange(stored: StoredAnswer, budget: int) -> _Exchange:
    """A recorded answer as the exchange a request would have given (no request is sent)."""
    exchange = _Exchange(
        budget=budget,
        text=stored.text,
        finish_reason=stored.finish_reason,
        prompt_tokens=stored.prompt_tokens,
        completion_tokens=stored.completion_tokens,
        cached_tokens=stored.cached_tokens,
        replayed=True,
    )
    if exchange.finish_reason != "length" and not (stored.text or "").strip():
        exchange.error, exchange.kind = "the endpoint returned empty content", "invalid_answer"
    return exchange


def _stored_answer(exchange: _Exchange) -> StoredAnswer:
    return StoredAnswer(
        text=exchange.text,
        prompt_tokens=exchange.prompt_tokens,
        completion_tokens=exchange.completion_tokens,
        cached_tokens=exchange.cached_tokens,
        finish_reason=exchange.finish_reason if isinstance(exchange.finish_reason, str) else None,
    )


def _describe_error(exc: openai.APIError) -> str:
    if isinstance(exc, openai.APITimeoutError):
        return "the request timed out"
    if isinstance(exc, openai.APIConnectionError):
        return f"could not connect to the endpoint: {exc.__cause__ or exc}"
    if isinstance(exc, openai.APIStatusError):
        return f"HTTP {exc.status_code} from the endpoint: {_message_of(exc)}"
    return f"{type(exc).__name__}: {exc}"


def make_planner(
    config: SolveConfig, llm_environment: LLMEnvironment | None = None, answers: AnswerStore | None = None
) -> Planner:
    """The planner ``config.planner`` names: ``builtin`` (with ``config.noise``), ``openai`` or ``azure``
    (with ``config.llm`` over ``llm_environment``, by default this process' environment read now). A profile
    (``config.llm.profile``, or the default one of a profiles file) gives the LLM planner its kind, endpoint,
    settings, prices and request budget (:mod:`app.llm.profiles`)."""
    if config.planner == "builtin" and config.llm.profile is None:
        return BuiltinPlanner(noise=config.noise)
    if config.planner in ("builtin", "openai", "azure"):
        environment = llm_environment or read_environment()
        try:
            selection = select_profile(config.llm.profile, environment)
        except KeyError as exc:
            raise ValueError(f"config.llm.profile: {exc.args[0]}") from None
        kind = selection.profile.kind if selection.from_file or config.planner == "builtin" else config.planner
        chosen = selection.environment
        if config.llm.cache == "read":  # replay sends no request: no key is needed
            chosen = chosen.model_copy(
                update={
                    "api_key": chosen.api_key or SecretStr("replay-only"),
                    "azure_api_key": chosen.azure_api_key or SecretStr("replay-only"),
                }
            )
        elif selection.from_file and (missing := selection.profile.missing_key(environment.keys)):
            raise PlannerFailure(missing)  # as a missing OPENAI_API_KEY: the job fails with this message
        if selection.from_file:
            budget = _profile_budget(environment, selection.profile.name)
            chosen = chosen.model_copy(update={"budget_directory": budget or environment.budget_directory})
        environment = chosen
        return LLMPlanner(
            config.llm,
            kind=kind,
            fallback=config.fallback,
            environment=environment,
            prices=selection.profile.prices,
            profile=selection.profile.name,
            answers=answers,
        )
    raise ValueError(f"planner: '{config.planner}' is not a planner (expected builtin, openai or azure)")


def _profile_budget(environment: LLMEnvironment, profile: str) -> str | None:
    """Each profile's own request budget, under the server's budget directory (its limits are its own)."""
    if environment.budget_directory is None:
        return None
    directory = os.path.join(environment.budget_directory, f"profile-{profile}")
    os.makedirs(directory, exist_ok=True)
    return directory


async def solve_with_planner(
    instance: Instance,
    config: SolveConfig,
    *,
    llm_environment: LLMEnvironment | None = None,
    answers: AnswerStore | None = None,
    **options: Any,
) -> SolveResult:
    """:func:`app.core.loop.refine.solve` with the planner ``config.planner`` names, closed at the end;
    ``answers`` is the answer store ``config.llm.cache`` uses; ``options`` are the loop's (progress,
    resume_from, executor). Raises :class:`PlannerFailure` when the LLM planner cannot plan at all."""
    planner = make_planner(config, llm_environment, answers)
    try:
        return await refine.solve(instance, config, planner=planner, **options)
    finally:
        if isinstance(planner, LLMPlanner):
            await planner.aclose()
