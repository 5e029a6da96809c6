"""What an endpoint taught the planner about a model, kept for every later request to the same endpoint and model.

An endpoint that answers 400 ``unsupported_parameter`` or ``unsupported_value`` about a parameter (or a 400
about ``response_format``) gets the same request again with that parameter translated (``max_tokens`` and
``max_completion_tokens`` into each other) or dropped, once; the lesson is kept by endpoint and model. With a
budget directory (the server's or the worker's, shared by all its solve processes) it is kept in the file
``adaptations.json`` there, under ``flock``, so every later solve of that server starts with it; without
one (the CLI) it lasts as long as the planner.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from app.llm.budget import _locked

DROP = "drop"
RENAMES = {"max_tokens": "max_completion_tokens", "max_completion_tokens": "max_tokens"}
FILE_NAME = "adaptations.json"


class Adaptations:
    """The lessons for one endpoint and model: ``{parameter: "drop" | name it is sent as instead}``."""

    def __init__(self, directory: str | None, endpoint: str, model: str):
        self.key = f"{endpoint} {model}"
        self.path = Path(directory) / FILE_NAME if directory else None
        self._known: dict[str, str] = {}

    def lessons(self) -> dict[str, str]:
        if self.path is not None:
            with _locked(self.path) as fd:
                self._known = _read(fd).get(self.key, {})
        return dict(self._known)

    def learn(self, parameter: str, action: str) -> bool:
        """Keep ``parameter -> action``; True when it is new for this endpoint and model (log it then)."""
        if self.path is None:
            new = self._known.get(parameter) != action
            self._known[parameter] = action
            return new
        with _locked(self.path) as fd:
            everything = _read(fd)
            lessons = everything.setdefault(self.key, {})
            new = lessons.get(parameter) != action
            lessons[parameter] = action
            data = json.dumps(everything).encode()
            os.pwrite(fd, data, 0)
            os.ftruncate(fd, len(data))
            self._known = lessons
        return new


def apply(parameters: dict, lessons: dict[str, str]) -> dict:
    """The request ``parameters`` with each lesson applied (a copy)."""
    out = dict(parameters)
    for name, action in lessons.items():
        if name in out:
            value = out.pop(name)
            if action != DROP and action not in out:
                out[action] = value
    return out


def lesson_from(code: str | None, param: str | None, message: str, sent: dict) -> tuple[str, str] | None:
    """What a 400 teaches about the request ``sent``, or None when it is not about one of its parameters."""
    if "response_format" in sent and ("response_format" in (param or "") or "response_format" in message):
        return "response_format", DROP
    if code not in ("unsupported_parameter", "unsupported_value"):
        return None
    if param not in sent:  # some servers name it in the message only: the first quoted name that was sent
        param = next((name for name in sent if f"'{name}'" in message or f"`{name}`" in message), None)
    if param is None or param in ("model", "messages"):
        return None
    return param, RENAMES.get(param, DROP)


def _read(fd: int) -> dict:
    data = os.pread(fd, os.fstat(fd).st_size, 0)
    try:
        value = json.loads(data) if data else {}
    except ValueError:
        return {}
    return value if isinstance(value, dict) else {}
