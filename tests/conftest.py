"""Shared fixtures for the service: the app in process (httpx over ASGI, lifespan run) and a real
uvicorn server process on a free loopback port, on a temporary SQLite file.

The ``client`` and ``make_client`` fixtures run on a copy of one migrated SQLite file (the embedded shape).
Tests of what PostgreSQL does differently (storage, the queue, distribution) run on both backends with
``@both_backends``: the PostgreSQL case gets the distributed shape, with a procrastinate worker in the test's
event loop. The PostgreSQL cluster is started once per session from the installed server binaries
(``tests/postgres.py``); without them the PostgreSQL cases are skipped, unless
TENSORCOORD_TEST_REQUIRE_POSTGRES=1 (as in ``.ci/run``) makes that an error.

Tiers, as markers: ``unit`` (every test not marked otherwise), ``service`` (every test on a database or a
server, and the modules marked so), ``postgres`` (every test that needs the PostgreSQL cluster), ``browser`` (headless
Chromium) and ``slow``. A plain ``pytest`` runs unit and service; ``-m ""`` runs everything."""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import time
import uuid
from collections.abc import AsyncIterator, Iterator
from contextlib import asynccontextmanager, closing, contextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest
from postgres import PostgresCluster, find_bin_dir
from sqlalchemy import text

from app.service import Settings, create_app, upgrade_database
from app.service.db import make_engine

REPO_ROOT = Path(__file__).resolve().parents[1]
TEMPLATE_DATABASE = "tensor_coord_template"
BACKENDS = ["sqlite", "postgresql"]
TIERS = ("service", "postgres", "browser")
SERVICE_FIXTURES = {"database_path", "database_url", "live_server", "llm_server"}  # a database or a server

both_backends = pytest.mark.parametrize("database_url", BACKENDS, indirect=True)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Mark every test on a database or a server ``service``, every test that needs the PostgreSQL cluster
    ``postgres``, and every test of no tier ``unit``."""
    for item in items:
        if SERVICE_FIXTURES.intersection(item.fixturenames):
            item.add_marker(pytest.mark.service)
        callspec = getattr(item, "callspec", None)
        on_postgres = callspec is not None and callspec.params.get("database_url") == "postgresql"
        if on_postgres or "postgres" in item.fixturenames:
            item.add_marker(pytest.mark.postgres)
        if not any(item.get_closest_marker(tier) for tier in TIERS):
            item.add_marker(pytest.mark.unit)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def sqlite_url(path: Path) -> str:
    return f"sqlite:///{path}"


def thousand_agent_crowd(horizon: int = 148) -> tuple[dict, dict[str, list[str]]]:
    """1000 agents on a 64 x 64 grid, each in its own 2 x 2 square, going round it (N, E, S, W) or waiting
    four steps, block by block: conflict-free and successful (each ends on its start, its goal). Above
    ``T K = N`` (T >= 143) the rank search needs ALS: no exact decomposition at R = N is known without it."""
    agents, plans = [], {}
    square = ["move-N", "move-E", "move-S", "move-W"]
    for k in range(1000):
        cell = [2 * (k % 32), 2 * (k // 32)]
        agents.append({"id": f"a{k}", "start": cell, "goal": cell})
        plans[f"a{k}"] = [a for block in range(horizon // 4) for a in (square if (block + k) % 3 else ["wait"] * 4)]
    return {"name": "crowd", "grid": {"width": 64, "height": 64}, "horizon": horizon, "agents": agents}, plans


@pytest.fixture
def database_path(tmp_path: Path) -> Path:
    """Where the test's SQLite file goes; nothing is there yet."""
    return tmp_path / "service.db"


@pytest.fixture(scope="session")
def sqlite_template(tmp_path_factory) -> Path:
    """A SQLite file migrated once per session, copied for each test that needs a migrated database."""
    path = tmp_path_factory.mktemp("template") / "migrated.db"
    upgrade_database(sqlite_url(path))
    return path


def copy_sqlite(source: Path, target: Path) -> Path:
    """``target``: a copy of the SQLite file ``source`` (SQLite's backup, so nothing in a WAL file is missed)."""
    with closing(sqlite3.connect(source)) as origin, closing(sqlite3.connect(target)) as copy:
        origin.backup(copy)
    return target


@pytest.fixture
def migrated_database_path(database_path: Path, sqlite_template: Path) -> Path:
    """The test's SQLite file, migrated (a copy of the session's template)."""
    return copy_sqlite(sqlite_template, database_path)


@pytest.fixture(scope="session")
def postgres() -> Iterator[PostgresCluster | None]:
    """A throwaway PostgreSQL cluster with a migrated template database, or None without the binaries."""
    bin_dir = find_bin_dir()
    if bin_dir is None:
        if os.environ.get("TENSORCOORD_TEST_REQUIRE_POSTGRES") == "1":
            raise RuntimeError("no PostgreSQL server binaries (initdb) found; install Debian's postgresql package")
        yield None
        return
    cluster = PostgresCluster(bin_dir).start()
    try:
        upgrade_database(cluster.create_database(TEMPLATE_DATABASE))
        yield cluster
    finally:
        cluster.stop()


@contextmanager
def migrated_database(postgres: PostgresCluster | None) -> Iterator[str]:
    """A fresh PostgreSQL database, migrated (a copy of the template), dropped at the end."""
    if postgres is None:
        pytest.skip("no PostgreSQL server binaries installed")
    name = f"test_{uuid.uuid4().hex[:12]}"
    url = postgres.create_database(name, template=TEMPLATE_DATABASE)
    try:
        yield url
    finally:
        postgres.drop_database(name)


@pytest.fixture
def postgres_url(postgres) -> Iterator[str]:
    """A fresh migrated PostgreSQL database for one test."""
    with migrated_database(postgres) as url:
        yield url


@pytest.fixture
def database_url(request) -> str:
    """The test's database: a migrated SQLite file, or with ``@both_backends`` also a PostgreSQL database (the
    distributed shape)."""
    if getattr(request, "param", "sqlite") == "sqlite":
        return sqlite_url(request.getfixturevalue("migrated_database_path"))
    return request.getfixturevalue("postgres_url")


@pytest.fixture
def db_rows(database_url: str):
    """``db_rows("select ... where id = :id", id=...)``: rows of a query on the test's database."""
    engine = make_engine(database_url)

    def query(sql: str, **params: Any) -> list[tuple]:
        with engine.connect() as connection:
            return [tuple(row) for row in connection.execute(text(sql), params)]

    yield query
    engine.dispose()


@pytest.fixture
def make_settings(database_url: str):
    """``make_settings(**overrides)``: settings on the test database; analyses in a thread by default."""

    def make(**overrides: Any) -> Settings:
        values: dict[str, Any] = {"database_url": database_url, "analysis_workers": 0, "job_retry_after": 5}
        values.update(overrides)
        return Settings(**values)

    return make


@asynccontextmanager
async def app_client(
    settings: Settings, *, with_worker: bool = True, **client_options: Any
) -> AsyncIterator[httpx.AsyncClient]:
    """An httpx client on a new app, its lifespan running (database migrated, job runner started); in the
    distributed shape a worker runs in the same event loop (its solves in child processes, as always)
    unless ``with_worker`` is False."""
    app = create_app(settings)
    async with _stopped_in_time(app.router.lifespan_context(app)):
        worker = None
        if settings.distributed and with_worker:
            from app.service.queue import run_worker

            stop_worker = asyncio.Event()
            worker = asyncio.create_task(
                run_worker(settings, settings.max_concurrent_jobs, install_signal_handlers=False, stop=stop_worker)
            )
        try:
            transport = httpx.ASGITransport(app=app)
            async with httpx.AsyncClient(transport=transport, base_url="http://testserver", **client_options) as client:
                client.app = app  # type: ignore[attr-defined]
                if worker is not None:
                    await _worker_registered(client, worker)
                yield client
        finally:
            if worker is not None:
                stop_worker.set()
                await _in_time(worker, "the worker")


STOP_TIMEOUT_SECONDS = 60.0


async def _worker_registered(client: httpx.AsyncClient, worker: asyncio.Task) -> None:
    """Wait until the test's worker has sent its first heartbeat, so the test starts with a worker seen."""
    deadline = asyncio.get_running_loop().time() + STOP_TIMEOUT_SECONDS
    while not worker.done() and asyncio.get_running_loop().time() < deadline:
        queue = (await client.get("/health")).json().get("queue") or {}
        if queue.get("workers", 0) >= 1:
            return
        await asyncio.sleep(0.05)
    raise AssertionError(f"the test's worker did not register ({worker!r})")


async def _in_time(awaitable, what: str, *, errors: bool = False) -> None:
    """Await ``awaitable`` (its errors raised when ``errors``); a hang fails the test with the stacks of
    every task instead of blocking the run."""
    task = asyncio.ensure_future(awaitable)
    done, _ = await asyncio.wait([task], timeout=STOP_TIMEOUT_SECONDS)
    if not done:
        for other in asyncio.all_tasks():
            other.print_stack(limit=12)
        raise AssertionError(f"{what} did not stop within {STOP_TIMEOUT_SECONDS} s")
    if errors and not task.cancelled():
        task.result()


@asynccontextmanager
async def _stopped_in_time(lifespan):
    await lifespan.__aenter__()
    try:
        yield
    finally:
        await _in_time(lifespan.__aexit__(None, None, None), "the application's lifespan", errors=True)


@pytest.fixture
async def client(make_settings) -> AsyncIterator[httpx.AsyncClient]:
    async with app_client(make_settings()) as c:
        yield c


@pytest.fixture
def make_client(make_settings):
    """``async with make_client(**setting_overrides) as client:`` for tests that need other settings."""

    def make(**overrides: Any):
        return app_client(make_settings(**overrides))

    return make


async def wait_for_job(client: httpx.AsyncClient, job_id: str, timeout: float = 60.0) -> dict:
    """Poll until the job has finished; return its JSON."""
    deadline = time.monotonic() + timeout
    while True:
        job = (await client.get(f"/jobs/{job_id}")).json()
        if job["status"] in ("succeeded", "failed", "cancelled"):
            return job
        if time.monotonic() > deadline:
            raise AssertionError(f"job {job_id} still {job['status']} after {timeout} s")
        await asyncio.sleep(0.05)


def child_processes(pid: int) -> set[int]:
    """The live (not zombie) child processes of ``pid``, read from /proc."""
    children = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):  # it ended meanwhile
            continue
        if fields[0] != "Z" and int(fields[1]) == pid:
            children.add(int(stat.parent.name))
    return children


def descendants(pid: int) -> set[int]:
    """Every live process below ``pid``: its children, theirs, and so on."""
    found, todo = set(), [pid]
    while todo:
        below = child_processes(todo.pop()) - found
        found |= below
        todo.extend(below)
    return found


def wait_until_gone(pids: set[int], what: str, timeout: float = 60.0) -> None:
    """Return once none of ``pids`` is alive (a zombie counts as ended); fail after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        alive = {pid for pid in pids if _alive(pid)}
        if not alive:
            return
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: processes {sorted(alive)} still running after {timeout} s")
        time.sleep(0.02)


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


class LiveServer:
    """``python -m app.service`` in a child process on 127.0.0.1:<free port>."""

    def __init__(self, database_path: Path, env: dict[str, str] | None = None, log_path: Path | None = None):
        self.database_path = database_path
        self.port = free_port()
        self.base_url = f"http://127.0.0.1:{self.port}"
        self.extra_env = env or {}
        self.log_path = log_path or database_path.with_suffix(".log")
        self.process: subprocess.Popen | None = None

    def start(self, timeout: float = 90.0) -> LiveServer:  # the import alone takes seconds on a busy machine
        env = {
            **os.environ,
            "TENSORCOORD_DATABASE_URL": sqlite_url(self.database_path),
            "TENSORCOORD_ANALYSIS_WORKERS": "0",
            "TENSORCOORD_LOG_LEVEL": "warning",
            **self.extra_env,
        }
        log = open(self.log_path, "ab")
        self.process = subprocess.Popen(
            [sys.executable, "-m", "app.service", "--host", "127.0.0.1", "--port", str(self.port)],
            cwd=REPO_ROOT,
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"the server exited with {self.process.returncode}: {self.log_path.read_text()}")
            try:
                if httpx.get(f"{self.base_url}/health", timeout=1.0).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        self.stop()
        raise RuntimeError(f"the server did not answer /health within {timeout} s")

    def kill(self) -> None:
        """SIGKILL: no shutdown code runs."""
        if self.process and self.process.poll() is None:
            self.process.send_signal(signal.SIGKILL)
            self.process.wait(timeout=10)

    def stop(self) -> None:
        if self.process and self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.kill()


@pytest.fixture
def llm_server(monkeypatch):
    """The test OpenAI-protocol server in this process's environment (solve processes inherit it); it answers
    every request, 0.1 s later, with text that is no plan (the planner asks again, then falls back)."""
    from openai_server import OpenAIServer, Reply

    with OpenAIServer(lambda request: Reply(content="no plan here", delay=0.1)) as server:
        monkeypatch.setenv("OPENAI_BASE_URL", server.base_url)
        monkeypatch.setenv("OPENAI_API_KEY", "test-key")
        yield server


@pytest.fixture
def live_server(database_path: Path):
    """A running server process (stopped at the end); ``.base_url``, ``.kill()``, ``.start()`` again."""
    server = LiveServer(database_path).start()
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture(scope="session", autouse=True)
def compiled_lacam() -> None:
    """The repair's compiled searches loaded (compiled, tens of seconds, when no cache on disk holds them yet)
    before any test, as the service does at its start: else the first repair to need them would spend its time
    limit compiling."""
    from app.core.mapf.repair import warm_up

    warm_up()
