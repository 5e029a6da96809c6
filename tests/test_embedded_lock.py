"""Two embedded servers on one SQLite file: the second refuses to start with one clear line, so a job is
never run twice; once the first is gone (even by SIGKILL) a new server starts at once and takes over."""

from __future__ import annotations

import socket
import time

import httpx
import pytest
from conftest import LiveServer, sqlite_url

from app.service.lock import DatabaseInUse, DatabaseLock

LONG_SOLVE = {"preset": "very-hard", "seed": 1, "config": {"max_iterations": 6, "noise": 1.0, "repair": "none"}}


def test_a_second_server_on_the_same_file_refuses_to_start(database_path):
    first = LiveServer(database_path).start()
    try:
        with httpx.Client(base_url=first.base_url, timeout=30) as client:
            job_id = client.post("/solve", json=LONG_SOLVE).json()["job_id"]
            second = LiveServer(database_path, log_path=database_path.with_suffix(".second.log"))
            with pytest.raises(RuntimeError, match="exited with 2"):
                second.start()
            lines = second.log_path.read_text().strip().splitlines()
            assert lines == [
                f"tensor-coord: the database {database_path} is in use by another tensor-coord server "
                f"(pid {first.process.pid} on {socket.gethostname()}); run one server per "
                "SQLite file, or use PostgreSQL (TENSORCOORD_DATABASE_URL=postgresql+psycopg://...) "
                "to run several"
            ]
            deadline = time.monotonic() + 120
            while (job := client.get(f"/jobs/{job_id}").json())["status"] != "succeeded":
                assert time.monotonic() < deadline, job
                time.sleep(0.1)
            assert job["attempts"] == 1
        first.kill()
        third = LiveServer(database_path).start()  # the kernel dropped the dead server's lock
        third.stop()
    finally:
        first.stop()


def test_the_lock_is_taken_once_and_released(tmp_path):
    url = sqlite_url(tmp_path / "db.sqlite")
    holder, other = DatabaseLock.for_url(url), DatabaseLock.for_url(url)
    holder.acquire()
    with pytest.raises(DatabaseInUse, match="in use by another tensor-coord server"):
        other.acquire()
    holder.release()
    other.acquire()
    other.release()
    assert DatabaseLock.for_url("sqlite://") is None
    assert DatabaseLock.for_url("postgresql+psycopg://u@h/db") is None


async def test_an_app_on_a_locked_file_does_not_start(database_path):
    from app.service import Settings, create_app

    lock = DatabaseLock.for_url(sqlite_url(database_path))
    lock.acquire()
    try:
        app = create_app(Settings(database_url=sqlite_url(database_path), analysis_workers=0))
        with pytest.raises(DatabaseInUse):
            async with app.router.lifespan_context(app):
                pass
    finally:
        lock.release()
