"""Record and replay of LLM answers: a content-addressed store the planner asks before it sends a request.

The key of a request is the sha256 of its endpoint kind, its base URL (scheme, host, port and path), the
model, the request parameters that change the answer as configured (before any adaptation to the endpoint)
and the messages; the value is the answer's text, its usage and its finish reason. ``config.llm.cache``:

- ``off`` (default): the store is not used;
- ``read``: answers come from the store only; a miss fails the solve, naming the call (no request is sent,
  no key is needed);
- ``write``: always ask, and store the answer;
- ``readwrite``: the stored answer if there is one, else ask and store.

A replayed answer costs nothing. The store itself is infrastructure (the service keeps it in its database:
:class:`app.service.answers.DatabaseAnswerStore`); the planner is handed one.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal, Protocol
from urllib.parse import urlsplit

CacheMode = Literal["off", "read", "write", "readwrite"]


@dataclass(frozen=True)
class StoredAnswer:
    text: str | None
    prompt_tokens: int | None = None
    completion_tokens: int | None = None
    cached_tokens: int | None = None
    finish_reason: str | None = None


class AnswerStore(Protocol):
    """Where answers are kept; both methods block (call them off the event loop)."""

    def get(self, key: str) -> StoredAnswer | None: ...

    def put(self, key: str, request: Mapping[str, Any], answer: StoredAnswer) -> None: ...


class AnswerMissing(RuntimeError):
    """``cache: "read"`` and the store has no answer for a request: the solve fails, naming the call."""


def request_identity(
    kind: str, base_url: str, model: str, params: Mapping[str, Any], messages: list[dict]
) -> dict[str, Any]:
    """What identifies a request's answer: the base URL reduced to scheme, host, port and path."""
    url = urlsplit(str(base_url))
    port = url.port or {"http": 80, "https": 443}.get(url.scheme)
    endpoint = f"{url.scheme}://{url.hostname}:{port}{url.path.rstrip('/')}"
    return {"kind": kind, "base_url": endpoint, "model": model, "params": dict(params), "messages": messages}


def answer_key(identity: Mapping[str, Any]) -> str:
    """The sha256 (hex) of the request identity in canonical JSON."""
    canonical = json.dumps(identity, sort_keys=True, separators=(",", ":"), ensure_ascii=False)
    return hashlib.sha256(canonical.encode()).hexdigest()
