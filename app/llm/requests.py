"""What one chat request carries, by kind of endpoint (the table "LLM endpoints" in docs/configuration.md).

=============== ========================= =========== ======================== ===================
kind            token limit               temperature structured output        seed, effort
=============== ========================= =========== ======================== ===================
openai          ``max_completion_tokens`` yes         on (``json_schema``)     yes, when set
  reasoning     ``max_completion_tokens`` no          on                       yes, when set
azure           ``max_completion_tokens`` as openai   on                       yes, when set
compatible      ``max_tokens``            yes         off unless set           yes, when set
=============== ========================= =========== ======================== ===================

Every parameter then goes through the endpoint's lessons (:mod:`app.llm.adaptations`).
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

from app.core.domain import ACTIONS
from app.llm.settings import ResolvedLLM

TOKENS_PER_STEP = 6  # '"move-E", ' is 4 to 5 tokens in OpenAI's tokenizers; a margin on top
TOKENS_OVERHEAD = 100  # the braces, the key, a fence or a sentence around the JSON
REASONING_ROOM = {"minimal": 1024, "low": 2048, None: 4096, "medium": 4096, "high": 8192}


def answer_budget(settings: ResolvedLLM, steps: int) -> int:
    """The first token budget of an answer of ``steps`` actions: the configured one, else about 6 tokens a step
    plus 100, and for reasoning models room for their hidden reasoning (:data:`REASONING_ROOM`, by effort);
    never above the cap."""
    if settings.max_completion_tokens is not None:
        return min(settings.max_completion_tokens, settings.token_cap)
    budget = TOKENS_PER_STEP * steps + TOKENS_OVERHEAD
    if settings.reasoning:
        budget += REASONING_ROOM[settings.reasoning_effort]
    return min(budget, settings.token_cap)


CHARACTERS_PER_TOKEN = 4  # English text and JSON in OpenAI's tokenizers, about
TOKENS_PER_MESSAGE = 4  # the role and the separators around each message


def expected_tokens(parameters: dict[str, Any]) -> int:
    """What one request may spend, counted against a tokens-per-minute limit before it is sent: its prompt,
    estimated from its characters (the messages and the answer's schema), plus its answer's token limit."""
    characters = sum(len(str(m.get("content") or "")) for m in parameters.get("messages", []))
    characters += len(json.dumps(parameters["response_format"])) if "response_format" in parameters else 0
    prompt = -(-characters // CHARACTERS_PER_TOKEN) + TOKENS_PER_MESSAGE * len(parameters.get("messages", []))
    limit = parameters.get("max_completion_tokens") or parameters.get("max_tokens") or 0
    return prompt + int(limit)


def reported_tokens(completion: Any) -> int | None:
    """The tokens an answer reports it spent (prompt and completion), or None when it reports none."""
    usage = getattr(completion, "usage", None)
    counts = [getattr(usage, name, None) for name in ("prompt_tokens", "completion_tokens")]
    counts = [n for n in counts if isinstance(n, int)]
    return sum(counts) if counts else None


def request_seed(solve_seed: int, agent: str, iteration: int) -> int:
    """The ``seed`` of every request for ``agent`` in ``iteration`` of a solve seeded ``solve_seed``: the same
    three give the same seed, any other gives another (``agent`` is ``*`` for the joint request)."""
    digest = hashlib.blake2b(f"{solve_seed}:{agent}:{iteration}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big") % 2**31


def _actions_schema() -> dict[str, Any]:
    return {"type": "array", "items": {"type": "string", "enum": list(ACTIONS)}}


def plan_schema() -> dict[str, Any]:
    """The answer of one agent: ``{"actions": [...]}`` over the action enum."""
    return {
        "type": "object",
        "properties": {"actions": _actions_schema()},
        "required": ["actions"],
        "additionalProperties": False,
    }


def joint_schema(agent_ids: list[str]) -> dict[str, Any]:
    """The joint answer: ``{"plans": {"<id>": [...], ...}}``, one action array per agent id."""
    plans = {
        "type": "object",
        "properties": {aid: _actions_schema() for aid in agent_ids},
        "required": list(agent_ids),
        "additionalProperties": False,
    }
    return {"type": "object", "properties": {"plans": plans}, "required": ["plans"], "additionalProperties": False}


def request_parameters(
    settings: ResolvedLLM, messages: list[dict], *, budget: int, seed: int, schema: dict[str, Any] | None
) -> dict[str, Any]:
    """The parameters of one chat request to an endpoint of ``settings.style``, before the endpoint's lessons."""
    parameters: dict[str, Any] = {"model": settings.model, "messages": messages, "seed": seed}
    parameters["max_tokens" if settings.style == "compatible" else "max_completion_tokens"] = budget
    if settings.temperature is not None:
        parameters["temperature"] = settings.temperature
    if settings.reasoning_effort is not None:
        parameters["reasoning_effort"] = settings.reasoning_effort
    if settings.structured_output and schema is not None:
        parameters["response_format"] = {
            "type": "json_schema",
            "json_schema": {"name": "plan", "strict": True, "schema": schema},
        }
    return parameters
