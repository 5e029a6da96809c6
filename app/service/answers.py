"""The recorded LLM answers in the service's database (table ``llm_answers``): the answer store the solves'
LLM planners are handed (:mod:`app.llm.answers`), and its export and import as JSON lines."""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator, Mapping
from typing import Any

from sqlalchemy import Engine
from sqlalchemy.exc import IntegrityError
from sqlmodel import Session, col, select

from app.llm.answers import StoredAnswer, answer_key
from app.service.models import LLMAnswer

_ANSWER_FIELDS = ("text", "prompt_tokens", "completion_tokens", "cached_tokens", "finish_reason")


class DatabaseAnswerStore:
    def __init__(self, engine: Engine):
        self.engine = engine

    def get(self, key: str) -> StoredAnswer | None:
        with Session(self.engine) as session:
            row = session.get(LLMAnswer, key)
            return None if row is None else StoredAnswer(**{name: getattr(row, name) for name in _ANSWER_FIELDS})

    def put(self, key: str, request: Mapping[str, Any], answer: StoredAnswer) -> None:
        """Store (or replace) the answer of ``key``."""
        fields = {name: getattr(answer, name) for name in _ANSWER_FIELDS}
        with Session(self.engine) as session:
            row = session.get(LLMAnswer, key)
            if row is None:
                session.add(LLMAnswer(key=key, request=dict(request), **fields))
            else:
                for name, value in fields.items():
                    setattr(row, name, value)
            try:
                session.commit()
            except IntegrityError:  # another solve recorded the same request meanwhile: one answer is enough
                session.rollback()

    def export_lines(self) -> Iterator[str]:
        """Every recorded answer as one JSON object per line, oldest first."""
        with Session(self.engine) as session:
            for row in session.exec(select(LLMAnswer).order_by(col(LLMAnswer.created_at), col(LLMAnswer.key))):
                yield json.dumps(
                    {"key": row.key, "request": row.request, **{name: getattr(row, name) for name in _ANSWER_FIELDS}},
                    ensure_ascii=False,
                )

    def import_lines(self, lines: Iterable[str]) -> int:
        """Store the answers of JSON lines as :meth:`export_lines` writes them; returns how many. A line whose key
        is not the sha256 of its request raises ``ValueError`` naming the line."""
        count = 0
        for number, line in enumerate(lines, 1):
            if not line.strip():
                continue
            try:
                entry = json.loads(line)
                request, key = entry["request"], entry["key"]
                answer = StoredAnswer(**{name: entry.get(name) for name in _ANSWER_FIELDS})
            except (ValueError, KeyError, TypeError) as exc:
                raise ValueError(f"line {number}: not a recorded answer ({exc})") from None
            if answer_key(request) != key:
                raise ValueError(f"line {number}: the key is not the sha256 of the request")
            self.put(key, request, answer)
            count += 1
        return count
