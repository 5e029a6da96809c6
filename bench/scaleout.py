"""Scale-out of the distributed shape: the same N solves with 1 worker and with 2 workers, each ratio
against the 1-worker run measured in the same run.

Each solve is an LLM job (``openai`` planner, against the test OpenAI-protocol server answering after a
fixed delay, as a remote model does), so a solve mostly waits on the network; each worker runs one solve at
a time (``--concurrency 1``). A throwaway PostgreSQL cluster is started from the installed server binaries
(``tests/postgres.py``), unless ``--database-url`` names a database to use (its tables are emptied).

Measured, per worker count:
- throughput: N / (time from the first submission to the last job finished); the ratio 2 workers / 1
  worker is the scale-out (goal: close to 2);
- time from submit to running, p50 and p99 over the N jobs (it includes the wait in the queue);
- pick-up latency: one job submitted to idle workers, ``--pickups`` times: time from submit to running,
  p50 and p99 (LISTEN/NOTIFY wakes a worker, no polling interval).

Writes ``docs/results/bench_scaleout.json`` and ``docs/results/bench_scaleout.md``.

    python bench/scaleout.py [--jobs 12] [--iterations 4] [--delay 0.3] [--pickups 20]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from openai_server import CORRIDOR, CORRIDOR_BOOK, OpenAIServer, book_script
from postgres import PostgresCluster, _free_port, find_bin_dir

from app.service.db import make_engine, upgrade_database

RESULTS = ROOT / "docs" / "results"
FINISHED = ("succeeded", "failed", "cancelled")


def job_body(iterations: int) -> dict:
    return {
        "instance": CORRIDOR,
        "config": {"planner": "openai", "max_iterations": iterations, "repair": "none", "llm": {"retries": 0}},
    }


def percentile(samples: list[float], q: float) -> float:
    ordered = sorted(samples)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


def seconds(later: str, earlier: str) -> float:
    return (datetime.fromisoformat(later) - datetime.fromisoformat(earlier)).total_seconds()


def wait_for(condition, what: str, timeout: float = 300.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.05)
    raise SystemExit(f"{what}: not within {timeout} s")


class Deployment:
    """One API process and ``workers`` worker processes on ``database_url``."""

    def __init__(self, database_url: str, workers: int, llm_url: str, log_dir: Path):
        env = {
            **os.environ,
            "TENSORCOORD_DATABASE_URL": database_url,
            "TENSORCOORD_ANALYSIS_WORKERS": "0",
            "TENSORCOORD_LOG_LEVEL": "warning",
            "PYTHONPATH": str(ROOT),
        }
        worker_env = {**env, "OPENAI_BASE_URL": llm_url, "OPENAI_API_KEY": "sk-bench", "TENSORCOORD_LLM_MODEL": "m"}
        port = _free_port()
        self.base_url = f"http://127.0.0.1:{port}"
        self.processes = [self._start(["serve", "--host", "127.0.0.1", "--port", str(port)], env, log_dir / "api.log")]
        self.processes += [
            self._start(["worker", "--concurrency", "1"], worker_env, log_dir / f"worker{i}.log")
            for i in range(workers)
        ]
        self.workers = workers

    @staticmethod
    def _start(args: list[str], env: dict, log: Path) -> subprocess.Popen:
        return subprocess.Popen(
            [sys.executable, "-m", "app.cli", *args],
            cwd=ROOT,
            env=env,
            stdout=open(log, "ab"),
            stderr=subprocess.STDOUT,
        )

    def wait_ready(self) -> None:
        def ready():
            try:
                return httpx.get(f"{self.base_url}/health", timeout=2).json()["queue"]["workers"] == self.workers
            except (httpx.HTTPError, KeyError, TypeError):
                return False

        wait_for(ready, f"the API and {self.workers} worker(s)")

    def stop(self) -> None:
        for process in self.processes:
            process.send_signal(signal.SIGTERM)
        for process in self.processes:
            try:
                process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                process.kill()


def run_jobs(client: httpx.Client, bodies: list[dict]) -> tuple[float, list[dict]]:
    started = time.monotonic()
    ids = [client.post("/solve", json=body).json()["job_id"] for body in bodies]
    jobs = []
    for job_id in ids:
        jobs.append(
            wait_for(
                lambda i=job_id: (j := client.get(f"/jobs/{i}").json())["status"] in FINISHED and j, f"job {job_id}"
            )
        )
    elapsed = time.monotonic() - started
    failed = [job["error"] for job in jobs if job["status"] != "succeeded"]
    if failed:
        raise SystemExit(f"jobs failed: {failed[:3]}")
    return elapsed, jobs


def measure(database_url: str, workers: int, args, llm_url: str, log_dir: Path) -> dict:
    deployment = Deployment(database_url, workers, llm_url, log_dir)
    try:
        deployment.wait_ready()
        with httpx.Client(base_url=deployment.base_url, timeout=60) as client:
            run_jobs(client, [job_body(1)] * workers)  # warm-up: every worker's solve process pool is started
            elapsed, jobs = run_jobs(client, [job_body(args.iterations)] * args.jobs)
            waits = [seconds(job["started_at"], job["created_at"]) for job in jobs]
            pickups = []
            for _ in range(args.pickups):
                _, [job] = run_jobs(client, [job_body(1)])
                pickups.append(seconds(job["started_at"], job["created_at"]))
    finally:
        deployment.stop()
    return {
        "workers": workers,
        "jobs": args.jobs,
        "seconds": round(elapsed, 3),
        "jobs_per_second": round(args.jobs / elapsed, 4),
        "submit_to_running_p50_s": round(percentile(waits, 0.5), 4),
        "submit_to_running_p99_s": round(percentile(waits, 0.99), 4),
        "pickup_idle_p50_s": round(percentile(pickups, 0.5), 4),
        "pickup_idle_p99_s": round(percentile(pickups, 0.99), 4),
    }


def fresh_database(cluster: PostgresCluster | None, url: str | None, name: str) -> str:
    if cluster is not None:
        return upgrade_database(cluster.create_database(name))
    upgrade_database(url)
    from sqlalchemy import text

    engine = make_engine(url)
    with engine.begin() as connection:
        connection.execute(text("TRUNCATE jobs, iterations, planner_calls, procrastinate_jobs CASCADE"))
    engine.dispose()
    return url


def write(results: dict) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "bench_scaleout.json").write_text(json.dumps(results, indent=2) + "\n")
    one, two = results["runs"]
    lines = [
        "# Scale-out: the same solves with 1 and 2 workers",
        "",
        f"{results['jobs']} LLM solves of {results['iterations']} iterations each (two agents, the test "
        f"OpenAI-protocol server answering after {results['llm_delay_s']} s), one solve at a time per worker; "
        f"PostgreSQL {results['postgres']}, {results['cpus']} CPUs. Written by `python bench/scaleout.py`.",
        "",
        "| workers | seconds | jobs/s | submit to running p50 (s) | p99 (s) | pick-up when idle p50 (s) | p99 (s) |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for run in results["runs"]:
        lines.append(
            f"| {run['workers']} | {run['seconds']} | {run['jobs_per_second']} | "
            f"{run['submit_to_running_p50_s']} | {run['submit_to_running_p99_s']} | "
            f"{run['pickup_idle_p50_s']} | {run['pickup_idle_p99_s']} |"
        )
    lines += ["", f"Throughput ratio, 2 workers / 1 worker: **{results['throughput_ratio']}** (ideal 2)."]
    (RESULTS / "bench_scaleout.md").write_text("\n".join(lines) + "\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=12)
    parser.add_argument("--iterations", type=int, default=4)
    parser.add_argument("--delay", type=float, default=0.3, help="seconds the LLM server takes per answer")
    parser.add_argument("--pickups", type=int, default=20)
    parser.add_argument("--database-url", help="a PostgreSQL database to use instead of a throwaway cluster")
    args = parser.parse_args()

    cluster = None
    if args.database_url is None:
        bin_dir = find_bin_dir()
        if bin_dir is None:
            raise SystemExit("no PostgreSQL server binaries: apt-get install postgresql, or pass --database-url")
        cluster = PostgresCluster(bin_dir).start()
    try:
        with OpenAIServer(book_script(CORRIDOR_BOOK), delay=args.delay) as llm, tempfile.TemporaryDirectory() as logs:
            runs = []
            for workers in (1, 2):
                url = fresh_database(cluster, args.database_url, f"scaleout_{workers}")
                runs.append(measure(url, workers, args, llm.base_url, Path(logs)))
                print(json.dumps(runs[-1]), flush=True)
        version = (
            subprocess.run(
                [str(cluster.bin_dir / "postgres"), "--version"], capture_output=True, text=True
            ).stdout.split()[2]
            if cluster
            else "external"
        )
    finally:
        if cluster is not None:
            cluster.stop()
    results = {
        "jobs": args.jobs,
        "iterations": args.iterations,
        "llm_delay_s": args.delay,
        "pickups": args.pickups,
        "postgres": version,
        "cpus": os.cpu_count(),
        "runs": runs,
        "throughput_ratio": round(runs[1]["jobs_per_second"] / runs[0]["jobs_per_second"], 3),
        "submit_to_running_p50_ratio": round(
            runs[1]["submit_to_running_p50_s"] / runs[0]["submit_to_running_p50_s"], 3
        ),
    }
    write(results)
    print(f"throughput ratio 2 workers / 1 worker: {results['throughput_ratio']}")


if __name__ == "__main__":
    main()
