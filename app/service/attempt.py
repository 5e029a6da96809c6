"""One attempt of a job, as the embedded runner and a distributed worker both run it: the solve in a
child process (``solve_process.run_job``), followed until it ends, killed when asked."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from multiprocessing.connection import Connection
from multiprocessing.context import BaseContext
from multiprocessing.process import BaseProcess

from app.llm.profiles import read_environment
from app.service.processes import Lifeline
from app.service.solve_process import run_job


class SolveAttempt:
    def __init__(
        self,
        context: BaseContext,
        lifeline: Lifeline,
        *,
        job_id: str,
        attempt: int,
        database_url: str,
        budget_directory: str | None,
    ):
        self.job_id = job_id
        self._budget_directory = budget_directory  # the LLM request budget shared by the parent's solves
        self.attempt = attempt
        self._context = context
        self._lifeline = lifeline
        self._database_url = database_url
        self._process: BaseProcess | None = None
        self._killed = False

    def kill(self) -> None:
        """Stop the solve at once (its outstanding planner calls with it); what it committed stays."""
        self._killed = True
        if self._process is not None and self._process.is_alive():
            self._process.kill()

    async def run(self, on_commit: Callable[[], None]) -> int | None:
        """Run the solve to its end, calling ``on_commit`` after every commit; return the exit code."""
        receiver, sender = self._context.Pipe(duplex=False)
        self._process = self._context.Process(
            target=run_job,
            args=(
                self.job_id,
                self.attempt,
                self._database_url,
                sender,
                self._lifeline.child_end,
                read_environment(self._budget_directory),
            ),
            name=f"solve-{self.job_id[:8]}",
            daemon=True,
        )
        try:
            try:
                await asyncio.to_thread(self._process.start)
            finally:
                sender.close()
            if self._killed:  # asked to stop while it was starting
                self._process.kill()
            await _follow(receiver, on_commit)
            await asyncio.to_thread(self._process.join)
        except asyncio.CancelledError:
            self.kill()
            raise
        return self._process.exitcode


async def _follow(receiver: Connection, on_commit: Callable[[], None]) -> None:
    """Call ``on_commit`` for every message from the process, until it closes the pipe."""
    loop = asyncio.get_running_loop()
    try:
        while True:
            readable = asyncio.Event()
            loop.add_reader(receiver.fileno(), readable.set)
            try:
                await readable.wait()
            finally:
                loop.remove_reader(receiver.fileno())
            try:
                receiver.recv()
            except (EOFError, OSError):
                return
            on_commit()
    finally:
        receiver.close()
