"""One LLM request budget shared by every process that opens the same directory: at most ``max_in_flight``
requests at once, at most ``requests_per_minute`` started in any 60 seconds, and a pause for all of them when
the provider answers 429.

The server (or a worker) makes the directory once and hands it to every solve process it starts, so the
limits hold for all its solves together, whatever process each runs in. The state lives in files under
``flock``: slot ``k`` is held by an exclusive lock on ``slot-k``; the starts of the last minute and the pause
are in ``rate``. The kernel drops a process's locks when it dies, so a killed solve never keeps a slot.
Waiting is polling with short sleeps, so waiting requests never block an event loop or hold a thread.
"""

from __future__ import annotations

import asyncio
import fcntl
import os
import tempfile
import time
from array import array
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

from pydantic import BaseModel, Field

WINDOW_SECONDS = 60.0
DEFAULT_PAUSE_SECONDS = 2.0  # after a 429 that does not say how long to wait
MAX_PAUSE_SECONDS = 300.0
_POLL_FIRST, _POLL_MAX = 0.005, 0.1


class LLMBudgetSettings(BaseModel):
    """Where the shared state is and the two limits (``None``: no limit)."""

    directory: str
    max_in_flight: int | None = Field(default=None, ge=1)
    requests_per_minute: int | None = Field(default=None, ge=1)


def make_budget_directory() -> str:
    """A new, private directory for one server's (or worker's) budget; remove it with ``shutil.rmtree``."""
    return tempfile.mkdtemp(prefix="tensor-coord-llm-budget-")


class LLMBudget:
    def __init__(self, settings: LLMBudgetSettings):
        self.settings = settings
        self.directory = Path(settings.directory)
        self._rate_path = self.directory / "rate"

    @asynccontextmanager
    async def request(self) -> AsyncIterator[float]:
        """Hold one in-flight slot, then wait until the rate and any pause allow a start; gives the start's
        time (``time.time()``, as counted for the per-minute limit)."""
        slot = await self._take_slot()
        try:
            yield await self._wait_for_start()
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

    async def _wait_for_start(self) -> float:
        """Record this request's start once neither the pause nor the per-minute limit holds it back."""
        rpm = self.settings.requests_per_minute
        while True:
            with _locked(self._rate_path) as fd:
                now = time.time()
                paused, starts = _read_rate(fd)
                starts = array("d", (t for t in starts if t > now - WINDOW_SECONDS))
                wait = paused - now
                if rpm is not None and len(starts) >= rpm:
                    wait = max(wait, starts[len(starts) - rpm] + WINDOW_SECONDS - now)
                if wait <= 0:
                    if rpm is not None:
                        starts.append(now)
                    _write_rate(fd, paused, starts)
                    return now
            await asyncio.sleep(min(wait, 1.0))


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


def _read_rate(fd: int) -> tuple[float, array]:
    """The pause (a Unix time) and the recent starts; an empty file is no pause and no starts."""
    data = os.pread(fd, os.fstat(fd).st_size, 0)
    values = array("d")
    values.frombytes(data[: len(data) // 8 * 8])
    if not values:
        return 0.0, array("d")
    return values[0], values[1:]


def _write_rate(fd: int, paused: float, starts: array) -> None:
    data = array("d", [paused]).tobytes() + starts.tobytes()
    os.pwrite(fd, data, 0)
    os.ftruncate(fd, len(data))
