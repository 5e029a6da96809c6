"""One LLM request budget shared by every process that opens the same directory: at most ``max_in_flight``
requests at once, at most ``requests_per_minute`` started in any 60 seconds, at most ``tokens_per_minute``
tokens for the requests started in any 60 seconds, and a pause for all of them when the provider answers 429.

A request is counted for its expected tokens when it starts (what its prompt and its answer's token limit may
spend, :func:`app.llm.requests.expected_tokens`), then for the tokens its answer reports. It starts once the
tokens of the last minute leave room for it; a request larger than the whole limit waits for an empty minute.

The server (or a worker) makes the directory once and hands it to every solve process it starts, so the
limits hold for all its solves together, whatever process each runs in. The state lives in files under
``flock``: slot ``k`` is held by an exclusive lock on ``slot-k``; the starts of the last minute (each with its
tokens) and the pause are in ``rate``. The kernel drops a process's locks when it dies, so a killed solve never
keeps a slot. Waiting is polling with short sleeps, so waiting requests never block an event loop or hold a
thread.
"""

from __future__ import annotations

import asyncio
import fcntl
import os
import tempfile
import time
from array import array
from collections.abc import AsyncIterator, Sequence
from contextlib import asynccontextmanager
from dataclasses import dataclass
from pathlib import Path

from pydantic import BaseModel, Field

WINDOW_SECONDS = 60.0
DEFAULT_PAUSE_SECONDS = 2.0  # after a 429 that does not say how long to wait
MAX_PAUSE_SECONDS = 300.0
_POLL_FIRST, _POLL_MAX = 0.005, 0.1


class LLMBudgetSettings(BaseModel):
    """Where the shared state is and the limits (``None``: no limit)."""

    directory: str
    max_in_flight: int | None = Field(default=None, ge=1)
    requests_per_minute: int | None = Field(default=None, ge=1)
    tokens_per_minute: int | None = Field(default=None, ge=1)


@dataclass
class Start:
    """One request's start: its time (``time.time()``, as the per-minute limits count it) and the tokens it is
    counted for; set ``used`` to the tokens its answer reports, and it is counted for those instead."""

    time: float
    tokens: int
    used: int | None = None


def rate_wait(
    now: float, starts: Sequence[tuple[float, int]], *, rpm: int | None, tpm: int | None, tokens: int
) -> float:
    """Seconds until a request of ``tokens`` may start (0 or less: now), given the starts of the last minute as
    (time, tokens) in order: until the oldest of the last ``rpm`` starts is a minute old, and until the starts
    younger than a minute leave room for ``tokens`` under ``tpm``."""
    wait = 0.0
    if rpm is not None and len(starts) >= rpm:
        wait = starts[len(starts) - rpm][0] + WINDOW_SECONDS - now
    if tpm is not None:
        newer = tokens  # this request's tokens and those of every start after the one looked at
        for started, spent in reversed(starts):
            newer += spent
            if newer > tpm:  # this start, and every older one, must leave the window first
                wait = max(wait, started + WINDOW_SECONDS - now)
                break
    return wait


def make_budget_directory() -> str:
    """A new, private directory for one server's (or worker's) budget; remove it with ``shutil.rmtree``."""
    return tempfile.mkdtemp(prefix="tensor-coord-llm-budget-")


class LLMBudget:
    def __init__(self, settings: LLMBudgetSettings):
        self.settings = settings
        self.directory = Path(settings.directory)
        self._rate_path = self.directory / "rate"

    @asynccontextmanager
    async def request(self, tokens: int = 0) -> AsyncIterator[Start]:
        """Hold one in-flight slot, then wait until the rates and any pause allow the start of a request of
        ``tokens`` (expected); gives its :class:`Start`, whose ``used`` corrects its tokens at the end."""
        slot = await self._take_slot()
        try:
            start = await self._wait_for_start(tokens)
            try:
                yield start
            finally:
                if start.used is not None and start.used != start.tokens:
                    self._correct(start)
        finally:
            if slot is not None:
                os.close(slot)

    def slow_down(self, seconds: float) -> None:
        """No request of this budget starts for ``seconds`` (from now; a longer pause already set stays)."""
        until = time.time() + min(max(seconds, 0.0), MAX_PAUSE_SECONDS)
        with _locked(self._rate_path) as fd:
            paused, starts = _read_rate(fd)
            _write_rate(fd, max(paused, until), starts)

    def paused_for(self) -> float:
        with _locked(self._rate_path) as fd:
            paused, _ = _read_rate(fd)
        return max(0.0, paused - time.time())

    def wait_for(self, tokens: int = 0) -> float:
        """Seconds until a request of ``tokens`` may start, as the pause and the per-minute limits stand now."""
        with _locked(self._rate_path) as fd:
            now = time.time()
            paused, starts = _read_rate(fd)
        starts = [(t, k) for t, k in starts if t > now - WINDOW_SECONDS]
        rpm, tpm = self.settings.requests_per_minute, self.settings.tokens_per_minute
        return max(0.0, paused - now, rate_wait(now, starts, rpm=rpm, tpm=tpm, tokens=tokens))

    async def _take_slot(self) -> int | None:
        limit = self.settings.max_in_flight
        if limit is None:
            return None
        paths = [self.directory / f"slot-{k}" for k in range(limit)]
        pause = _POLL_FIRST
        while True:
            for path in paths:
                fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    return fd
                except BlockingIOError:
                    os.close(fd)
                except BaseException:
                    os.close(fd)
                    raise
            await asyncio.sleep(pause)
            pause = min(_POLL_MAX, pause * 2)

    async def _wait_for_start(self, tokens: int) -> Start:
        """Record this request's start once neither the pause nor the per-minute limits hold it back."""
        rpm, tpm = self.settings.requests_per_minute, self.settings.tokens_per_minute
        while True:
            with _locked(self._rate_path) as fd:
                now = time.time()
                paused, starts = _read_rate(fd)
                starts = [(t, k) for t, k in starts if t > now - WINDOW_SECONDS]
                wait = max(paused - now, rate_wait(now, starts, rpm=rpm, tpm=tpm, tokens=tokens))
                if wait <= 0:
                    if rpm is not None or tpm is not None:
                        starts.append((now, tokens))
                    _write_rate(fd, paused, starts)
                    return Start(time=now, tokens=tokens)
            await asyncio.sleep(min(wait, 1.0))

    def _correct(self, start: Start) -> None:
        """Count ``start`` for ``start.used`` tokens from now on (while it is in the last minute)."""
        with _locked(self._rate_path) as fd:
            paused, starts = _read_rate(fd)
            if (start.time, start.tokens) in starts:
                starts[starts.index((start.time, start.tokens))] = (start.time, start.used or 0)
                _write_rate(fd, paused, starts)


class _locked:
    """The file at ``path``, opened and locked exclusively for a short read-modify-write."""

    def __init__(self, path: Path):
        self.path = path

    def __enter__(self) -> int:
        self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o600)
        fcntl.flock(self.fd, fcntl.LOCK_EX)
        return self.fd

    def __exit__(self, *exc) -> None:
        os.close(self.fd)


def _read_rate(fd: int) -> tuple[float, list[tuple[float, int]]]:
    """The pause (a Unix time) and the recent starts as (time, tokens), in order; an empty file is no pause and
    no starts."""
    data = os.pread(fd, os.fstat(fd).st_size, 0)
    if len(data) < 8:
        return 0.0, []
    values = array("d")
    values.frombytes(data[: 8 + (len(data) - 8) // 16 * 16])
    return values[0], [(values[k], int(values[k + 1])) for k in range(1, len(values), 2)]


def _write_rate(fd: int, paused: float, starts: list[tuple[float, int]]) -> None:
    values = array("d", [paused])
    for started, tokens in starts:
        values.extend((started, float(tokens)))
    data = values.tobytes()
    os.pwrite(fd, data, 0)
    os.ftruncate(fd, len(data))
