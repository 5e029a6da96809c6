"""Notifications that a job changed (an iteration was committed, or it finished).

The notification carries no data: a listener reads what is new from the database, so an event stream
never misses or repeats an iteration, whether it connected before, during or after the job.
``JobEvents`` is in-process (the embedded shape: the runner notifies); ``PostgresJobEvents`` also
forwards the PostgreSQL NOTIFYs that every change of a job's row sends, so a stream on any API process
follows a job that any worker runs.
"""

from __future__ import annotations

import asyncio
import logging
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager

from app.service.repository import JOB_CHANGES

log = logging.getLogger("tensor_coord.events")

LISTEN_CHECK_SECONDS = 10.0  # an idle listening connection is checked this often
RECONNECT_SECONDS = 1.0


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

    def notify_all(self) -> None:
        for job_id in list(self._listeners):
            self.notify(job_id)

    async def start(self) -> None:
        pass

    async def stop(self) -> None:
        pass


class PostgresJobEvents(JobEvents):
    """Listens on the JOB_CHANGES channel with one connection, reconnecting when it breaks."""

    def __init__(self, conninfo: str):
        super().__init__()
        self._conninfo = conninfo
        self._task: asyncio.Task | None = None
        self._listening = asyncio.Event()
        self._stopping = False

    async def start(self) -> None:
        self._task = asyncio.create_task(self._listen(), name="job-changes")
        await asyncio.wait(
            [self._task, asyncio.create_task(self._listening.wait())], return_when=asyncio.FIRST_COMPLETED, timeout=10
        )

    async def stop(self) -> None:
        self._stopping = True
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)

    async def _listen(self) -> None:
        import psycopg

        while not self._stopping:
            try:
                async with await psycopg.AsyncConnection.connect(self._conninfo, autocommit=True) as connection:
                    await connection.execute(f"LISTEN {JOB_CHANGES}")
                    self._listening.set()
                    self.notify_all()  # whatever changed while we were not listening
                    while True:
                        async for change in connection.notifies(timeout=LISTEN_CHECK_SECONDS):
                            self.notify(change.payload)
                        await connection.execute("SELECT 1")  # idle: is the connection still there?
            except (psycopg.Error, OSError) as exc:
                if self._stopping:  # psycopg may turn the cancellation into an error of its own
                    return
                log.warning("job change notifications interrupted (%s); reconnecting", exc)
                await asyncio.sleep(RECONNECT_SECONDS)
