"""In-process notifications that a job changed (an iteration was committed, or it finished).

The notification carries no data: a listener reads what is new from the database, so an event stream
never misses or repeats an iteration, whether it connected before, during or after the job.
"""

from __future__ import annotations

import asyncio
from collections import defaultdict
from contextlib import contextmanager
from typing import Iterator


class JobEvents:
    def __init__(self) -> None:
        self._listeners: dict[str, set[asyncio.Event]] = defaultdict(set)

    @contextmanager
    def listen(self, job_id: str) -> Iterator[asyncio.Event]:
        """An event set whenever ``job_id`` changes; clear it after reading the changes."""
        changed = asyncio.Event()
        self._listeners[job_id].add(changed)
        try:
            yield changed
        finally:
            self._listeners[job_id].discard(changed)
            if not self._listeners[job_id]:
                del self._listeners[job_id]

    def notify(self, job_id: str) -> None:
        """Call on the event loop (``loop.call_soon_threadsafe(events.notify, job_id)`` from a thread)."""
        for changed in self._listeners.get(job_id, ()):
            changed.set()
