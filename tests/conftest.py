"""Shared fixtures for the service: the app in process (httpx over ASGI, lifespan run) and a real
uvicorn server process on a free loopback port, both on a temporary SQLite file."""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import sys
import time
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any, AsyncIterator

import httpx
import pytest

from app.service import Settings, create_app

REPO_ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def sqlite_url(path: Path) -> str:
    return f"sqlite:///{path}"


@pytest.fixture
def database_path(tmp_path: Path) -> Path:
    return tmp_path / "service.db"


@pytest.fixture
def make_settings(database_path: Path):
    """``make_settings(**overrides)``: settings on the test database; analyses in a thread by default."""

    def make(**overrides: Any) -> Settings:
        values: dict[str, Any] = {"database_url": sqlite_url(database_path), "analysis_workers": 0}
        values.update(overrides)
        return Settings(**values)

    return make


@asynccontextmanager
async def app_client(settings: Settings, **client_options: Any) -> AsyncIterator[httpx.AsyncClient]:
    """An httpx client on a new app, its lifespan running (database migrated, job runner started)."""
    app = create_app(settings)
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://testserver", **client_options) as client:
            client.app = app  # type: ignore[attr-defined]
            yield client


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


class LiveServer:
    """``python -m app.service`` in a child process on 127.0.0.1:<free port>."""

    def __init__(self, database_path: Path, env: dict[str, str] | None = None, log_path: Path | None = None):
        self.database_path = database_path
        self.port = free_port()
        self.base_url = f"http://127.0.0.1:{self.port}"
        self.extra_env = env or {}
        self.log_path = log_path or database_path.with_suffix(".log")
        self.process: subprocess.Popen | None = None

    def start(self, timeout: float = 90.0) -> "LiveServer":  # the import alone takes seconds on a busy machine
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
