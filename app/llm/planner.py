"""The LLM planner: any OpenAI-compatible chat endpoint through the official ``openai`` SDK's async clients.

Kinds: ``openai`` uses ``AsyncOpenAI`` (OpenAI, vLLM, Ollama, llama.cpp server: set ``OPENAI_BASE_URL``);
``azure`` uses ``AsyncAzureOpenAI`` (``AZURE_OPENAI_ENDPOINT``, ``AZURE_OPENAI_API_KEY``, ``OPENAI_API_VERSION``;
the model is the deployment name).

Settings come from the environment, read once into an :class:`LLMEnvironment` (the service reads it when a job
starts and hands it to the solve), and are overridden field by field by a solve's ``config.llm``:

=============================== ======== ==========================================
variable                        default  meaning
=============================== ======== ==========================================
``TENSORCOORD_LLM_MODEL``       (none)   model or deployment name, required
``TENSORCOORD_LLM_TEMPERATURE`` 0.2      sampling temperature (the paper's)
``TENSORCOORD_LLM_MAX_TOKENS``  500      completion token limit (the paper's)
``TENSORCOORD_LLM_TIMEOUT``     60       seconds per HTTP request
``TENSORCOORD_LLM_RETRIES``     2        retries on 408/409/429/5xx, timeouts, refused connections
``TENSORCOORD_LLM_CONCURRENCY`` 8        chat requests in flight at once per planner
=============================== ======== ==========================================

Planners given the same budget directory (a server's solves) share ``TENSORCOORD_LLM_MAX_IN_FLIGHT`` (16)
requests at once and ``TENSORCOORD_LLM_REQUESTS_PER_MINUTE`` (no limit) per minute; a 429 pauses them all.

One ``plan`` call: the prompt states the grid, obstacles, the agent's start, pickups, goal, the horizon, the
actions and the coordinate convention, then the constraints as the paper's text templates. The answer is
parsed leniently (:func:`parse_actions`) and checked by simulating the agent alone. A wrong answer gets one
follow-up message with the validation error; a second wrong answer, or any transport error once the SDK's
retries are spent, gives the fallback plan (``wait``: all-wait, as the paper; ``builtin``: the built-in
planner's). ``plan`` never raises for a bad answer or a failed request; cancellation propagates.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import json
import os
import random
import re
import ssl
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import openai

from app.core.domain import ACTIONS, Instance
from app.core.loop import refine
from app.core.loop.builtin_planner import BuiltinPlanner
from app.core.loop.planner import AgentProblem, Planner, PlannerCall, PlanResult
from app.core.models import LLMSettings, SolveConfig, SolveResult
from app.core.simulate import simulate, single_agent_instance
from app.llm.answers import AnswerMissing, AnswerStore, StoredAnswer, answer_key, request_identity
from app.llm.budget import DEFAULT_PAUSE_SECONDS, LLMBudget, LLMBudgetSettings
from app.llm.pg_budget import LEASE_MARGIN_SECONDS, PostgresBudget
from app.llm.profiles import Prices, key_variables, select_profile
from app.llm.retry import retry_after_seconds

ENV_PREFIX = "TENSORCOORD_LLM_"
DEFAULTS: dict[str, Any] = {
    "model": None,
    "temperature": 0.2,
    "max_tokens": 500,
    "timeout": 60.0,
    "retries": 2,
    "concurrency": 8,
}
_ENV_TYPES = {
    "model": str,
    "temperature": float,
    "max_tokens": int,
    "timeout": float,
    "retries": int,
    "concurrency": int,
}

BUDGET_DEFAULTS: dict[str, int | None] = {"max_in_flight": 16, "requests_per_minute": None}

SYSTEM_PROMPT = (
    "You plan the actions of robots on a grid for a multi-robot delivery task. Answer with JSON only, no explanations."
)


# The SDK's own variables: the endpoint and its credentials.
ENDPOINT_VARIABLES = (
    "OPENAI_API_KEY",
    "OPENAI_BASE_URL",
    "OPENAI_ORG_ID",
    "OPENAI_PROJECT_ID",
    "AZURE_OPENAI_ENDPOINT",
    "AZURE_OPENAI_API_KEY",
    "OPENAI_API_VERSION",
)


@dataclass(frozen=True)
class LLMEnvironment:
    """The LLM settings a process environment gives: ``TENSORCOORD_LLM_*`` and the endpoint variables, read
    once (:meth:`read`) and then passed explicitly, so a solve in another process needs no environment of its
    own. Holds credentials: never store it.

    ``budget_directory``, when set, is the request budget shared by every planner given it, in whatever
    process (see :mod:`.budget`), limited by ``TENSORCOORD_LLM_MAX_IN_FLIGHT`` and
    ``TENSORCOORD_LLM_REQUESTS_PER_MINUTE``."""

    variables: Mapping[str, str]
    budget_directory: str | None = None
    budget_database: str | None = None  # distributed: the PostgreSQL database (libpq URL) that holds the budget
    budget_name: str = "default"  # the budget's name there: one per LLM profile

    @classmethod
    def read(cls, budget_directory: str | None = None) -> LLMEnvironment:
        """The LLM variables of this process' environment, now (with the keys its profiles name)."""
        keys = key_variables()
        return cls(
            {
                name: value
                for name, value in os.environ.items()
                if name.startswith(ENV_PREFIX) or name in ENDPOINT_VARIABLES or name in keys
            },
            budget_directory,
        )

    def get(self, variable: str) -> str | None:
        return self.variables.get(variable, "").strip() or None

    def budget(self) -> LLMBudget | PostgresBudget | None:
        """The shared request budget: in PostgreSQL with ``budget_database``, else in the directory, else None.
        ``0`` for a limit means no limit; a value that is not a whole number >= 0 raises ``ValueError`` naming
        the variable."""
        limits = {name: self._limit(name, default) for name, default in BUDGET_DEFAULTS.items()}
        if self.budget_database is not None:  # every worker on every host
            timeout = self.settings().timeout
            lease = timeout + LEASE_MARGIN_SECONDS
            return PostgresBudget(self.budget_database, self.budget_name, lease_seconds=lease, **limits)
        if self.budget_directory is None:
            return None
        return LLMBudget(LLMBudgetSettings(directory=self.budget_directory, **limits))

    def _limit(self, name: str, default: int | None) -> int | None:
        variable = ENV_PREFIX + name.upper()
        raw = self.get(variable)
        if raw is None:
            return default
        if not raw.isdigit():
            raise ValueError(f"{variable}={raw!r} is not a whole number >= 0 (0: no limit)")
        return int(raw) or None

    def settings(self, overrides: LLMSettings | None = None) -> LLMSettings:
        """Every LLM setting: a field set in ``overrides`` wins, else ``TENSORCOORD_LLM_<FIELD>``, else the default.

        Returns a fully filled :class:`~app.core.models.LLMSettings` (``model`` may stay ``None``).
        A malformed variable raises ``ValueError`` naming it.
        """
        overrides = overrides or LLMSettings()
        resolved: dict[str, Any] = {}
        for name, default in DEFAULTS.items():
            value = getattr(overrides, name)
            resolved[name] = self._value(name, default) if value is None else value
        try:
            return LLMSettings(**resolved)
        except ValueError as exc:  # a value from the environment outside the allowed range
            raise ValueError(f"LLM settings from the environment ({ENV_PREFIX}*): {exc}") from None

    def _value(self, name: str, default: Any) -> Any:
        variable = ENV_PREFIX + name.upper()
        raw = self.get(variable)
        if raw is None:
            return default
        try:
            return _ENV_TYPES[name](raw)
        except ValueError:
            raise ValueError(f"{variable}={raw!r} is not a valid {_ENV_TYPES[name].__name__}") from None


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


@dataclass
class _Exchange:
    text: str | None
    prompt_tokens: int | None
    completion_tokens: int | None
    retries: int
    cached_tokens: int | None = None
    replayed: bool = False  # from the recorded answers: no request was sent


class LLMPlanner:
    """Plans each agent with one chat request (plus one follow-up for a wrong answer).

    ``kind`` is ``openai`` or ``azure``; ``fallback`` is ``wait`` or ``builtin``; ``environment`` gives the
    defaults and the endpoint (default: this process' environment, read now). Raises ``ValueError`` at
    construction when no model is configured or the endpoint settings are missing.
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
        environment = environment or LLMEnvironment.read()
        self.settings = environment.settings(settings)
        if not self.settings.model:
            raise ValueError(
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
        self._client = _make_client(kind, self.settings, environment)
        self._slots = asyncio.Semaphore(self.settings.concurrency)
        self._budget = environment.budget()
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
        prompt = joint_prompt(problems)
        ids = [p.agent_id for p in problems]
        async with self._slots:
            started = time.perf_counter()
            try:
                exchange, error = await self._exchange([_message("user", prompt)])
            except AnswerMissing as exc:
                raise AnswerMissing(f"the joint planner call of iteration {problems[0].iteration}: {exc}") from None
            latency = (time.perf_counter() - started) * 1000
        per_agent: dict[str, list[str] | AnswerError] = {}
        if error is None:
            try:
                per_agent = parse_joint_actions(exchange.text, ids)
            except AnswerError as exc:
                error = str(exc)
        results = []
        for k, problem in enumerate(problems):
            call = PlannerCall(
                agent_id=problem.agent_id,
                planner=self.name,
                model=self.settings.model,
                iteration=problem.iteration,
                latency_ms=latency,
                profile=self.profile,
            )
            if k == 0:  # the one request is recorded once, on the first agent
                call.prompt = _transcript([_message("user", prompt)])
                call.response = exchange.text
                _add_usage(call, exchange, self.prices)
            actions = per_agent.get(problem.agent_id)
            agent_error = error
            if isinstance(actions, AnswerError):
                agent_error, actions = str(actions), None
            if actions is not None:
                try:
                    check_plan(problem, actions)
                except AnswerError as exc:
                    agent_error, actions = str(exc), None
            if actions is None:
                results.append(await self._fall_back(problem, call, agent_error or "no plan"))
            else:
                results.append(PlanResult(actions=actions, call=call))
        return results

    async def _plan_agent(self, problem: AgentProblem) -> PlanResult:
        messages = [_message("user", agent_prompt(problem))]
        call = PlannerCall(
            agent_id=problem.agent_id,
            planner=self.name,
            model=self.settings.model,
            iteration=problem.iteration,
            profile=self.profile,
        )
        answers: list[str] = []
        for attempt in range(2):
            exchange, error = await self._exchange(messages)
            _add_usage(call, exchange, self.prices)
            if exchange.text is not None:
                answers.append(exchange.text)
            call.prompt = _transcript(messages)
            call.response = "\n\n[follow-up answer]\n".join(answers) if answers else None
            if error is not None:  # transport failure, SDK retries spent: no follow-up
                return await self._fall_back(problem, call, error)
            try:
                actions = parse_actions(exchange.text)
                check_plan(problem, actions)
                call.error = None
                return PlanResult(actions=actions, call=call)
            except AnswerError as exc:
                call.error = str(exc)
                if attempt == 0:
                    call.retries += 1
                    messages = messages + [
                        _message("assistant", exchange.text or ""),
                        _message("user", _follow_up(str(exc), problem.horizon)),
                    ]
        return await self._fall_back(problem, call, call.error or "no valid plan")

    async def _exchange(self, messages: list[dict]) -> tuple[_Exchange, str | None]:
        """One chat completion and, when it failed, the error text (the exchange then holds what is known).

        Each attempt (the first and up to ``retries`` retries) goes through the budget; a 429 pauses the whole
        budget, so every solve sharing it slows down, not only this one."""
        s = self.settings
        identity, key = self._request_key(messages)
        if self.cache in ("read", "readwrite"):
            stored = await asyncio.to_thread(self._answers.get, key)
            if stored is not None:
                return _replayed_exchange(stored)
            if self.cache == "read":
                raise AnswerMissing(f"config.llm.cache is 'read' and no answer is recorded for its request (key {key})")
        for attempt in range(s.retries + 1):
            try:
                async with self._budget_request():
                    raw = await self._client.chat.completions.with_raw_response.create(
                        model=s.model,
                        messages=[_message("system", SYSTEM_PROMPT)] + messages,
                        temperature=s.temperature,
                        max_tokens=s.max_tokens,
                    )
                    completion = raw.parse()
                break
            except openai.APIError as exc:
                wait = self._retry_wait(exc, attempt)
                if wait is None:
                    return _Exchange(
                        text=None, prompt_tokens=None, completion_tokens=None, retries=attempt
                    ), self._scrub(_describe_error(exc))
                await asyncio.sleep(wait)
            except ValueError as exc:  # the body is not JSON
                return _Exchange(text=None, prompt_tokens=None, completion_tokens=None, retries=attempt), self._scrub(
                    f"the endpoint's answer is not a chat completion: {exc}"
                )
        usage = getattr(completion, "usage", None)
        try:
            text = completion.choices[0].message.content
        except (AttributeError, IndexError, TypeError):  # a body that is not a chat completion
            text = None
        exchange = _Exchange(
            text=text if isinstance(text, str) else None,
            prompt_tokens=getattr(usage, "prompt_tokens", None),
            completion_tokens=getattr(usage, "completion_tokens", None),
            retries=attempt,
            cached_tokens=getattr(getattr(usage, "prompt_tokens_details", None), "cached_tokens", None),
        )
        if self.cache in ("write", "readwrite") and exchange.text is not None:
            await asyncio.to_thread(self._answers.put, key, identity, _stored_answer(exchange, completion))
        if not text or not text.strip():
            return exchange, "the endpoint returned empty content"
        return exchange, None

    def _request_key(self, messages: list[dict]) -> tuple[dict, str]:
        """The identity of a request and its key in the answer store (:mod:`app.llm.answers`)."""
        s = self.settings
        params = {"temperature": s.temperature, "max_tokens": s.max_tokens}
        sent = [_message("system", SYSTEM_PROMPT)] + messages
        identity = request_identity(self.name, str(self._client.base_url), s.model, params, sent)
        return identity, answer_key(identity)

    def _budget_request(self):
        return self._budget.request() if self._budget is not None else contextlib.nullcontext()

    def _retry_wait(self, exc: openai.APIError, attempt: int) -> float | None:
        """Seconds before retrying a failed attempt, or None to give up: the server's Retry-After when it gives
        one (a 429 also pauses the budget for it), else 0.5 s doubling up to 8 s, as the SDK does."""
        response = getattr(exc, "response", None)
        asked = retry_after_seconds(response.headers) if response is not None else None
        if isinstance(exc, openai.RateLimitError) and self._budget is not None:
            self._budget.slow_down(DEFAULT_PAUSE_SECONDS if asked is None else asked)
        if attempt >= self.settings.retries or not _retryable(exc):
            return None
        if asked is not None and 0 <= asked <= 60:
            return asked
        return min(0.5 * 2**attempt, 8.0) * (1 - 0.25 * random.random())

    async def _fall_back(self, problem: AgentProblem, call: PlannerCall, error: str) -> PlanResult:
        call.error = error
        call.valid = False
        call.fallback = self.fallback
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
        key = self._client.api_key
        return text.replace(key, "***") if key and len(key) >= 4 else text


@functools.cache
def _tls_context() -> ssl.SSLContext:
    """One TLS context (the system's CA store; ``SSL_CERT_FILE``/``SSL_CERT_DIR`` honoured) for every client.

    Building one loads the CA bundle, about 25 ms of CPU, nearly all of what a new client costs: with many
    solves side by side that added up. Each planner keeps its own small connection pool (one pool shared by
    hundreds of connections measured slower per request).
    """
    return ssl.create_default_context()


def _make_client(kind: str, settings: LLMSettings, environment: LLMEnvironment):
    """The SDK client, every endpoint setting given explicitly from ``environment``."""
    common = {
        "timeout": settings.timeout,
        "max_retries": 0,  # the planner retries, each attempt within the budget
        "http_client": _http_client(),
        "organization": environment.get("OPENAI_ORG_ID"),
        "project": environment.get("OPENAI_PROJECT_ID"),
    }
    if kind == "azure":
        for variable in ("AZURE_OPENAI_ENDPOINT", "OPENAI_API_VERSION"):
            if not environment.get(variable):
                raise ValueError(f"the azure planner needs {variable} in the environment")
        try:
            return openai.AsyncAzureOpenAI(
                azure_endpoint=environment.get("AZURE_OPENAI_ENDPOINT"),
                api_key=environment.get("AZURE_OPENAI_API_KEY"),
                api_version=environment.get("OPENAI_API_VERSION"),
                **common,
            )
        except openai.OpenAIError as exc:
            raise ValueError(f"azure planner: {exc}") from None
    base_url = environment.get("OPENAI_BASE_URL")
    # Local servers (vLLM, Ollama, llama.cpp) ignore the key, but the SDK insists on one.
    api_key = environment.get("OPENAI_API_KEY") or ("unused" if base_url else None)
    if api_key is None:
        raise ValueError("the openai planner needs OPENAI_API_KEY (or OPENAI_BASE_URL for a local server)")
    return openai.AsyncOpenAI(api_key=api_key, base_url=base_url, **common)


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
    if exchange.prompt_tokens is not None:
        call.prompt_tokens = (call.prompt_tokens or 0) + exchange.prompt_tokens
    if exchange.completion_tokens is not None:
        call.completion_tokens = (call.completion_tokens or 0) + exchange.completion_tokens
    if exchange.cached_tokens is not None:
        call.cached_tokens = (call.cached_tokens or 0) + exchange.cached_tokens
    if prices is not None and exchange.replayed:  # a replayed answer costs nothing
        call.cost_usd = call.cost_usd or 0.0
    elif prices is not None and (exchange.prompt_tokens is not None or exchange.completion_tokens is not None):
        cost = prices.cost_usd(
            exchange.prompt_tokens or 0, exchange.completion_tokens or 0, exchange.cached_tokens or 0
        )
        call.cost_usd = (call.cost_usd or 0.0) + cost


def _replayed_exchange(stored: StoredAnswer) -> tuple[_Exchange, str | None]:
    exchange = _Exchange(
        text=stored.text,
        prompt_tokens=stored.prompt_tokens,
        completion_tokens=stored.completion_tokens,
        retries=0,
        cached_tokens=stored.cached_tokens,
        replayed=True,
    )
    if not stored.text or not stored.text.strip():
        return exchange, "the endpoint returned empty content"
    return exchange, None


def _stored_answer(exchange: _Exchange, completion) -> StoredAnswer:
    try:
        finish_reason = completion.choices[0].finish_reason
    except (AttributeError, IndexError, TypeError):
        finish_reason = None
    return StoredAnswer(
        text=exchange.text,
        prompt_tokens=exchange.prompt_tokens,
        completion_tokens=exchange.completion_tokens,
        cached_tokens=exchange.cached_tokens,
        finish_reason=finish_reason if isinstance(finish_reason, str) else None,
    )


def _retryable(exc: openai.APIError) -> bool:
    """The errors worth another attempt (those the SDK itself retries)."""
    if isinstance(exc, (openai.APITimeoutError, openai.APIConnectionError)):
        return True
    return isinstance(exc, openai.APIStatusError) and (exc.status_code in (408, 409, 429) or exc.status_code >= 500)


def _describe_error(exc: openai.APIError) -> str:
    if isinstance(exc, openai.APITimeoutError):
        return "the request timed out"
    if isinstance(exc, openai.APIConnectionError):
        return f"could not connect to the endpoint: {exc.__cause__ or exc}"
    if isinstance(exc, openai.APIStatusError):
        return f"HTTP {exc.status_code} from the endpoint: {exc.message}"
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
        environment = llm_environment or LLMEnvironment.read()
        try:
            selection = select_profile(config.llm.profile, environment.variables)
        except KeyError as exc:
            raise ValueError(f"config.llm.profile: {exc.args[0]}") from None
        kind = selection.profile.kind if selection.from_file or config.planner == "builtin" else config.planner
        variables = selection.variables
        if config.llm.cache == "read":  # replay sends no request: no key is needed
            variables = {**variables, "OPENAI_API_KEY": variables.get("OPENAI_API_KEY") or "replay-only"}
            variables.setdefault("AZURE_OPENAI_API_KEY", "replay-only")
        elif selection.from_file and (missing := selection.profile.missing_key(environment.variables)):
            raise ValueError(missing)
        if selection.from_file or config.llm.cache == "read":
            budget = _profile_budget(environment, selection.profile.name) if selection.from_file else None
            environment = LLMEnvironment(
                variables,
                budget or environment.budget_directory,
                environment.budget_database,
                selection.profile.name,
            )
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
    resume_from, executor)."""
    planner = make_planner(config, llm_environment, answers)
    try:
        return await refine.solve(instance, config, planner=planner, **options)
    finally:
        if isinstance(planner, LLMPlanner):
            await planner.aclose()
