"""Child processes for the CPU-heavy work (solves and analyses), so the server's event loop stays
responsive however many run: they start from a fork server that has the core preloaded, run at a lower
CPU priority than the server, and end when their owner in the server closes its lifeline or the server
process dies (even by SIGKILL), so a restarted server never shares a job with a leftover process."""

from __future__ import annotations

import multiprocessing
import os
import threading
from multiprocessing.connection import Connection
from multiprocessing.context import BaseContext

NICENESS = 10
PRELOAD = ["app.service.solve_process"]


def process_context() -> BaseContext:
    if "forkserver" in multiprocessing.get_all_start_methods():
        context = multiprocessing.get_context("forkserver")
        context.set_forkserver_preload(PRELOAD)
        return context
    return multiprocessing.get_context("spawn")


class Lifeline:
    """A pipe whose writing end only the server holds: children see end-of-file when it closes or dies."""

    def __init__(self, context: BaseContext):
        self.child_end, self._server_end = context.Pipe(duplex=False)

    def close(self) -> None:
        self._server_end.close()


def _exit_when_cut(lifeline: Connection) -> None:
    try:
        lifeline.recv()
    except (EOFError, OSError):
        pass
    os._exit(0)


def prepare_child(lifeline: Connection) -> None:
    """First thing in every child: lower priority, and exit as soon as the lifeline is cut."""
    threading.Thread(target=_exit_when_cut, args=(lifeline,), name="lifeline", daemon=True).start()
    try:
        os.nice(NICENESS)
    except OSError:
        pass
