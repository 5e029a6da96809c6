"""One server per SQLite file: the embedded server that runs a database's jobs holds an exclusive lock
on ``<database file>.lock`` for its whole life, and a second server on the same file refuses to start.

The lock is ``flock(2)``: the kernel drops it when the holder ends, however it ends (SIGKILL included),
so a restarted server takes over at once and never shares a job with a dead one. The file holds the
holder's pid and host, for the error message. The lock is for one machine (SQLite's own limit too);
several servers or machines need PostgreSQL (the distributed shape).
"""

from __future__ import annotations

import fcntl
import os
import socket
from pathlib import Path

from app.service.db import sqlite_file


class DatabaseInUse(RuntimeError):
    """Another live server runs the jobs of this SQLite database."""


class DatabaseLock:
    def __init__(self, database: Path):
        self.database = database
        self.path = database.with_name(database.name + ".lock")
        self._fd: int | None = None

    @classmethod
    def for_url(cls, url: str) -> DatabaseLock | None:
        """The lock of a SQLite file URL; None for other databases (in memory, PostgreSQL)."""
        database = sqlite_file(url) if url.startswith("sqlite") else None
        return cls(database) if database is not None else None

    def acquire(self) -> None:
        """Take the lock or raise DatabaseInUse naming the server that holds it."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise DatabaseInUse(
                f"the database {self.database} is in use by another tensor-coord server ({holder}); run one "
                "server per SQLite file, or use PostgreSQL (TENSORCOORD_DATABASE_URL=postgresql+psycopg://...) "
                "to run several"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()}\n".encode(), 0)
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = None
