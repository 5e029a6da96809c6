"""The distributed shape as a user runs it: PostgreSQL, one `tensor-coord serve` process and two
`tensor-coord worker` processes, LLM jobs against a slow OpenAI-protocol server; one worker is killed
with SIGKILL in the middle of a job, a job is cancelled while a worker runs it, and event streams on the
API follow iterations that the workers commit."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest
from conftest import REPO_ROOT, child_processes, descendants, free_port, migrated_database, wait_until_gone
from openai_server import CORRIDOR, CORRIDOR_BOOK, OpenAIServer, book_script
from sqlalchemy import text

from app.service.db import make_engine

ITERATIONS = 6
LLM_DELAY_SECONDS = 0.3
JOBS = 4


def llm_job(iterations: int = ITERATIONS) -> dict:
    return {
        "instance": CORRIDOR,
        "config": {"planner": "openai", "max_iterations": iterations, "repair": "none", "llm": {"retries": 0}},
    }


class Process:
    """A `tensor-coord` command in a child process, its output in a log file."""

    def __init__(self, name: str, args: list[str], env: dict[str, str], log_dir: Path):
        self.env = env
        self.log_path = log_dir / f"{name}.log"
        self.popen = subprocess.Popen(
            [sys.executable, "-m", "app.cli", *args],
            cwd=REPO_ROOT,
            env=env,
            stdout=open(self.log_path, "ab"),
            stderr=subprocess.STDOUT,
        )

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def kill(self) -> None:
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGKILL)
            self.popen.wait(timeout=10)

    def stop(self) -> None:
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)
            try:
                self.popen.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.kill()


def wait_until(condition, what: str, timeout: float = 120.0, interval: float = 0.05):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"{what}: not within {timeout} s")


def solve_processes(pid: int) -> set[int]:
    """The processes below ``pid`` but its multiprocessing helpers (the fork server and the resource tracker, its
    children whose command lines name them); the solves the fork server starts are its children."""
    helpers = {child for child in child_processes(pid) if _is_helper(child)}
    return descendants(pid) - helpers


def _is_helper(pid: int) -> bool:
    try:
        command = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:  # it ended meanwhile
        return False
    return b"forkserver" in command or b"resource_tracker" in command


def follow_events(base_url: str, job_id: str, seen: list[str]) -> None:
    """Collect the ids of a job's server-sent events until its `end`."""
    with httpx.Client(base_url=base_url, timeout=None) as client:
        with client.stream("GET", f"/jobs/{job_id}/events") as stream:
            for line in stream.iter_lines():
                if line.startswith("id: "):
                    seen.append(line[4:])


@pytest.fixture(scope="module")
def postgres_url(postgres):
    """One migrated database for the tests of this module (they share the processes below)."""
    with migrated_database(postgres) as url:
        yield url


@pytest.fixture(scope="module")
def cluster(postgres_url, tmp_path_factory):
    """An API process and two workers (with their own LLM environment) on the migrated database."""
    tmp_path = tmp_path_factory.mktemp("cluster")
    with OpenAIServer(book_script(CORRIDOR_BOOK), delay=LLM_DELAY_SECONDS) as llm:
        env = {
            **os.environ,
            "TENSORCOORD_DATABASE_URL": postgres_url,
            "TENSORCOORD_ANALYSIS_WORKERS": "0",
            "TENSORCOORD_LOG_LEVEL": "info",
            "TENSORCOORD_JOB_RETRY_AFTER": "2",
        }
        worker_env = {
            **env,
            "OPENAI_BASE_URL": llm.base_url,
            "OPENAI_API_KEY": "sk-worker-only",
            "TENSORCOORD_LLM_MODEL": "test-model",
        }
        port = free_port()
        api = Process("api", ["serve", "--host", "127.0.0.1", "--port", str(port)], env, tmp_path)
        workers = [Process(f"worker{i}", ["worker", "--concurrency", "2"], worker_env, tmp_path) for i in (1, 2)]
        base_url = f"http://127.0.0.1:{port}"
        try:

            def ready():
                try:
                    health = httpx.get(f"{base_url}/health", timeout=2).json()
                except httpx.HTTPError:
                    return False
                return health["queue"]["workers"] == 2

            wait_until(ready, "the API and both workers up")
            yield base_url, api, workers, llm
        finally:
            for process in (*workers, api):
                process.stop()


def test_two_workers_one_killed_every_job_succeeds_once(cluster, postgres_url):
    base_url, api, workers, llm = cluster
    with httpx.Client(base_url=base_url, timeout=30) as client:
        ids = [client.post("/solve", json=llm_job()).json()["job_id"] for _ in range(JOBS)]
        streams = {job_id: [] for job_id in ids}
        threads = [
            threading.Thread(target=follow_events, args=(base_url, job_id, streams[job_id]), daemon=True)
            for job_id in ids
        ]
        for thread in threads:
            thread.start()

        def a_job_mid_way_on_worker1():
            for job_id in ids:
                if f"job {job_id}: attempt 1" in workers[0].log():
                    if 1 <= client.get(f"/jobs/{job_id}").json()["progress"]["iteration"] < ITERATIONS - 1:
                        return job_id

        victim = wait_until(a_job_mid_way_on_worker1, "a job running on worker 1")
        workers[0].kill()
        committed_before = client.get(f"/jobs/{victim}").json()["progress"]["iteration"]

        jobs = [
            wait_until(
                lambda i=job_id: (
                    (j := client.get(f"/jobs/{i}").json())["status"] in ("succeeded", "failed", "cancelled") and j
                ),
                f"job {job_id} finished",
            )
            for job_id in ids
        ]
        for thread in threads:
            thread.join(timeout=30)
        health = client.get("/health").json()

    assert [job["status"] for job in jobs] == ["succeeded"] * JOBS, [job["error"] for job in jobs]
    attempts = {job["id"]: job["attempts"] for job in jobs}
    assert attempts[victim] == 2 and all(n <= 2 for n in attempts.values())
    assert f"job {victim}: attempt 2" in workers[1].log()
    engine = make_engine(postgres_url)
    with engine.connect() as db:
        for job_id in ids:
            numbers = [
                n
                for (n,) in db.execute(
                    text("select number from iterations where job_id = :i order by number"), {"i": job_id}
                )
            ]
            assert numbers == list(range(1, ITERATIONS + 1))
            twice = db.execute(
                text(
                    "select iteration, agent_id from planner_calls where job_id = :i "
                    "group by iteration, agent_id having count(*) > 1"
                ),
                {"i": job_id},
            ).all()
            assert twice == [], "an agent was planned twice in one iteration"
            assert streams[job_id] == [str(k) for k in range(1, ITERATIONS + 1)] + ["end"]
    engine.dispose()
    assert committed_before >= 1
    assert health["database"] == "ok" and health["queue"]["workers"] == 1 and health["queue"]["jobs_waiting"] == 0
    keys = {value for headers in llm.headers for name, value in headers.items() if name.lower() == "authorization"}
    assert keys == {"Bearer sk-worker-only"}, "the LLM key comes from the workers' environment"
    workers[0] = Process("worker1-again", ["worker", "--concurrency", "2"], workers[1].env, workers[1].log_path.parent)


def test_cancel_reaches_the_worker_running_the_job(cluster, postgres_url):
    base_url, api, workers, llm = cluster
    with httpx.Client(base_url=base_url, timeout=30) as client:
        job_id = client.post("/solve", json=llm_job(iterations=50)).json()["job_id"]
        wait_until(lambda: client.get(f"/jobs/{job_id}").json()["progress"]["iteration"] >= 1, "the job running")
        cancelled = client.post(f"/jobs/{job_id}/cancel").json()
        assert cancelled["status"] == "cancelled"
        runner = next(w for w in workers if f"job {job_id}: attempt 1" in w.log())

        engine = make_engine(postgres_url)
        with engine.connect() as db:

            def queue_job_over():
                status = db.execute(
                    text("select status from procrastinate_jobs where args->>'job_id' = :i"), {"i": job_id}
                ).scalar()
                db.rollback()
                return status in ("succeeded", "failed", "aborted")

            wait_until(queue_job_over, "the worker's task ended")
            # the job's solve was the runner's only one: once no process below the runner but its helpers is
            # left, nothing can commit any more
            wait_until_gone(solve_processes(runner.popen.pid), "the cancelled job's solve")
            stored = db.execute(text("select count(*) from iterations where job_id = :i"), {"i": job_id}).scalar()
        engine.dispose()
        job = client.get(f"/jobs/{job_id}").json()
    assert job["status"] == "cancelled" and job["progress"]["iteration"] == stored == cancelled["progress"]["iteration"]
    assert "Traceback" not in runner.log()


def test_a_worker_without_postgresql_exits_with_one_line(tmp_path):
    env = {**os.environ, "TENSORCOORD_DATABASE_URL": f"sqlite:///{tmp_path / 'x.db'}"}
    result = subprocess.run(
        [sys.executable, "-m", "app.cli", "worker"], cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "needs a PostgreSQL database" in result.stderr
