"""Benchmark of the web service, each ratio against a baseline measured in the same run.

1. ``POST /analyze`` of a ``very-hard`` joint plan over HTTP (a real uvicorn process on loopback, analyses
   in its worker processes) against the core ``analyze`` call alone in this process. Goal: median ratio at
   most 2.
2. Responsiveness: the p99 latency of ``GET /health`` while 20 ``/analyze`` calls of 50-agent plans
   (shortest paths on a 20x20 grid, T = 40, with the instance) and 20 solves (``hard`` preset, default
   config) run at once, against its p99 when the service is idle. Goal: ratio under 5.
3. A burst, as a new user would try it: 590 requests sent at once (40 solves, 150 analyses of
   ``very-hard`` joint plans, 400 reads of stored runs: job lists, jobs, iteration lists and records, figures of
   iterations and of final plans) against the one server, while a separate client probes ``GET /health`` every 20 ms
   until the last of the 40 jobs has finished. Reported: errors, jobs succeeded, and the probe's p50, p99
   and maximum latency. Goal: no error, every job succeeded, probe p99 at most 250 ms.

Writes ``docs/results/bench_service.json`` and ``docs/results/bench_service_burst.md``.

    python bench/service.py [--repeats 30] [--only analyze|health|burst]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from app.core.domain import parse_instance
from app.core.instances import preset
from app.core.loop.refine import solve
from app.core.models import SolveConfig
from app.core.tensor.analysis import analyze

RESULTS = ROOT / "docs" / "results" / "bench_service.json"
BURST_REPORT = ROOT / "docs" / "results" / "bench_service_burst.md"
BURST_SOLVES, BURST_ANALYSES, BURST_READS = 40, 150, 400
BURST_PROBE_GOAL_S = 0.250


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def start_server(database: Path) -> tuple[subprocess.Popen, str]:
    port = free_port()
    env = {
        **os.environ,
        "TENSORCOORD_DATABASE_URL": f"sqlite:///{database}",
        "TENSORCOORD_LOG_LEVEL": "warning",
        "TENSORCOORD_MAX_CONCURRENT_JOBS": "4",
    }
    process = subprocess.Popen([sys.executable, "-m", "app.service", "--port", str(port)], cwd=ROOT, env=env)
    base_url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 180  # a loaded machine starts it slowly
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"{base_url}/health", timeout=1).status_code == 200:
                return process, base_url
        except httpx.HTTPError:
            time.sleep(0.1)
    process.kill()
    raise SystemExit("the server did not start")


def median_seconds(call, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def p99(samples: list[float]) -> float:
    ordered = sorted(samples)
    return ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))]


def very_hard_plan() -> dict:
    import asyncio

    instance = preset("very-hard", 0)
    result = asyncio.run(solve(instance, SolveConfig(method="independent", repair="none")))
    return {"plans": result.final_plans, "instance": instance.to_json()}


def fifty_agent_plan() -> dict:
    """Shortest-path plans (each agent planned alone) of 50 agents on a 20x20 grid, T = 40, with the instance."""
    import asyncio

    rng = random.Random(0)
    cells = [[x, y] for x in range(20) for y in range(20)]
    rng.shuffle(cells)
    instance = parse_instance(
        {
            "name": "fifty",
            "grid": {"width": 20, "height": 20},
            "horizon": 40,
            "agents": [{"id": f"a{i}", "start": cells[i], "goal": cells[50 + i]} for i in range(50)],
        }
    )
    result = asyncio.run(solve(instance, SolveConfig(method="independent", repair="none")))
    return {"plans": result.final_plans, "instance": instance.to_json()}


def bench_analyze(client: httpx.Client, repeats: int) -> dict:
    body = very_hard_plan()
    assert client.post("/analyze", json=body).status_code == 200  # warm: worker processes started
    analyze(body["plans"], body["instance"])
    core = median_seconds(lambda: analyze(body["plans"], body["instance"]), repeats)
    http = median_seconds(lambda: client.post("/analyze", json=body).raise_for_status(), repeats)
    return {"core_median_s": core, "http_median_s": http, "ratio": http / core, "goal": 2.0}


def health_latencies(client: httpx.Client, stop: threading.Event | None = None, count: int = 300) -> list[float]:
    samples = []
    while (stop is None and len(samples) < count) or (stop is not None and not stop.is_set()):
        start = time.perf_counter()
        client.get("/health").raise_for_status()
        samples.append(time.perf_counter() - start)
        time.sleep(0.005)
    return samples


def bench_responsiveness(base_url: str, client: httpx.Client) -> dict:
    idle = health_latencies(client)
    plan = fifty_agent_plan()

    def one_analysis(seed: int) -> None:
        with httpx.Client(base_url=base_url, timeout=600) as c:
            c.post("/analyze", json={**plan, "params": {"seed": seed}}).raise_for_status()

    def one_solve(seed: int) -> None:
        with httpx.Client(base_url=base_url, timeout=600) as c:
            job_id = c.post("/solve", json={"preset": "hard", "seed": seed}).json()["job_id"]
            while c.get(f"/jobs/{job_id}").json()["status"] in ("queued", "running"):
                time.sleep(0.2)

    stop = threading.Event()
    started = time.perf_counter()
    with ThreadPoolExecutor(max_workers=40) as pool:
        work = [pool.submit(one_analysis, s) for s in range(20)] + [pool.submit(one_solve, s) for s in range(20)]
        prober = threading.Thread(target=lambda: loaded.extend(health_latencies(client, stop)))
        loaded: list[float] = []
        prober.start()
        for future in work:
            future.result()
        stop.set()
        prober.join()
    return {
        "idle_p99_s": p99(idle),
        "loaded_p99_s": p99(loaded),
        "ratio": p99(loaded) / p99(idle),
        "goal": 5.0,
        "loaded_samples": len(loaded),
        "load_seconds": time.perf_counter() - started,
    }


# ---------------------------------------------------------------- the burst


def percentile(samples: list[float], q: float) -> float:
    ordered = sorted(samples)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


async def _probe(base_url: str, stop: asyncio.Event, samples: list[float], failures: list[str]) -> None:
    async with httpx.AsyncClient(base_url=base_url, timeout=60, limits=httpx.Limits(keepalive_expiry=2.0)) as probe:
        while not stop.is_set():
            start = time.perf_counter()
            try:
                status = (await probe.get("/health")).status_code
            except httpx.HTTPError as exc:
                status = type(exc).__name__
            samples.append(time.perf_counter() - start)
            if status != 200:
                failures.append(f"GET /health: {status}")
            await asyncio.sleep(0.02)


async def _stored_runs(client: httpx.AsyncClient) -> list[dict]:
    """A few finished runs for the reads of the burst to read (stored before it starts)."""
    ids = [
        (await client.post("/solve", json={"preset": "very-hard", "seed": s, "config": {"noise": 0.3}})).json()[
            "job_id"
        ]
        for s in range(4)
    ]
    return [await _finished(client, job_id) for job_id in ids]


async def _finished(client: httpx.AsyncClient, job_id: str) -> dict:
    while True:
        job = (await client.get(f"/jobs/{job_id}")).json()
        if job["status"] not in ("queued", "running"):
            return job
        await asyncio.sleep(0.25)


def _read_paths(runs: list[dict]) -> list[str]:
    paths = []
    kinds = (
        "/jobs?limit=50",
        "{job}",
        "{job}/iterations",
        "{job}/iterations/{k}",
        "{job}/figures/grid?iteration={k}",
        "{job}/figures/conflict_scores?iteration={k}",
        "{job}/figures/tensor_3d",
        "{job}/figures/grid?iteration=final",
    )
    for n in range(BURST_READS):
        run = runs[n % len(runs)]
        k = 1 + (n // len(runs)) % run["progress"]["iteration"]
        paths.append(kinds[n % len(kinds)].format(job=f"/jobs/{run['id']}", k=k))
    return paths


async def _burst(base_url: str, plan: dict) -> dict:
    # idle connections are dropped before the server's own keep-alive timeout (5 s) can close them under a request
    limits = httpx.Limits(max_connections=None, max_keepalive_connections=None, keepalive_expiry=2.0)
    async with httpx.AsyncClient(base_url=base_url, timeout=900, limits=limits) as client:
        runs = await _stored_runs(client)
        errors: list[str] = []
        job_ids: list[str] = []

        async def request(method: str, path: str, expected: int, **kwargs) -> httpx.Response | None:
            try:
                response = await client.request(method, path, **kwargs)
            except httpx.HTTPError as exc:
                errors.append(f"{method} {path}: {type(exc).__name__}")
                return None
            if response.status_code != expected:
                errors.append(f"{method} {path}: {response.status_code}")
            return response

        async def one_solve(i: int) -> None:
            body = {"preset": ("easy", "medium", "hard")[i % 3], "seed": i}
            response = await request("POST", "/solve", 202, json=body)
            if response is not None and response.status_code == 202:
                job_ids.append(response.json()["job_id"])

        async def one_analysis(i: int) -> None:
            await request("POST", "/analyze", 200, json={**plan, "params": {"seed": i}})

        samples: list[float] = []
        stop = asyncio.Event()
        probe = asyncio.create_task(_probe(base_url, stop, samples, errors))
        await asyncio.sleep(0.5)
        started = time.perf_counter()
        work = (
            [one_solve(i) for i in range(BURST_SOLVES)]
            + [one_analysis(i) for i in range(BURST_ANALYSES)]
            + [request("GET", path, 200) for path in _read_paths(runs)]
        )
        random.Random(0).shuffle(work)
        await asyncio.gather(*work)
        answered = time.perf_counter() - started
        jobs = [await _finished(client, job_id) for job_id in job_ids]
        finished = time.perf_counter() - started
        stop.set()
        await probe
    return {
        "requests": len(work),
        "solves": BURST_SOLVES,
        "analyses": BURST_ANALYSES,
        "reads": BURST_READS,
        "errors": len(errors),
        "error_examples": sorted(set(errors))[:10],
        "jobs_succeeded": sum(job["status"] == "succeeded" for job in jobs),
        "all_answered_s": answered,
        "all_jobs_finished_s": finished,
        "probe": {
            "samples": len(samples),
            "p50_s": percentile(samples, 0.5),
            "p99_s": percentile(samples, 0.99),
            "max_s": max(samples),
        },
        "goal_p99_s": BURST_PROBE_GOAL_S,
    }


def bench_burst(base_url: str) -> dict:
    return asyncio.run(_burst(base_url, very_hard_plan()))


def write_burst_report(burst: dict) -> None:
    probe = burst["probe"]
    verdict = "met" if probe["p99_s"] <= burst["goal_p99_s"] and not burst["errors"] else "not met"
    BURST_REPORT.write_text(
        "# Burst against one server\n\n"
        "Written by `python bench/service.py` (section 3 of its docstring says what the burst is).\n\n"
        f"- requests sent at once: {burst['requests']} ({burst['solves']} solves, {burst['analyses']} analyses, "
        f"{burst['reads']} reads)\n"
        f"- errors: {burst['errors']}; jobs succeeded: {burst['jobs_succeeded']} of {burst['solves']}\n"
        f"- every request answered after {burst['all_answered_s']:.1f} s; every job finished after "
        f"{burst['all_jobs_finished_s']:.1f} s\n"
        f"- `GET /health` probe ({probe['samples']} probes): p50 {probe['p50_s'] * 1e3:.0f} ms, "
        f"p99 {probe['p99_s'] * 1e3:.0f} ms, max {probe['max_s'] * 1e3:.0f} ms "
        f"(goal: p99 at most {burst['goal_p99_s'] * 1e3:.0f} ms: {verdict})\n"
        f"- machine: {os.cpu_count()} CPUs\n"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument(
        "--only", choices=["analyze", "health", "burst"], help="run one part (the others keep their stored results)"
    )
    args = parser.parse_args()
    results = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {}
    with tempfile.TemporaryDirectory() as tmp:
        process, base_url = start_server(Path(tmp) / "bench.db")
        try:
            with httpx.Client(base_url=base_url, timeout=600) as client:
                if args.only in (None, "analyze"):
                    results["analyze"] = r = bench_analyze(client, args.repeats)
                    print(
                        f"POST /analyze very-hard: core {r['core_median_s'] * 1e3:.1f} ms, "
                        f"HTTP {r['http_median_s'] * 1e3:.1f} ms, ratio {r['ratio']:.2f} (goal <= 2)"
                    )
                if args.only in (None, "health"):
                    results["health"] = r = bench_responsiveness(base_url, client)
                    print(
                        f"GET /health p99: idle {r['idle_p99_s'] * 1e3:.2f} ms, under load "
                        f"{r['loaded_p99_s'] * 1e3:.2f} ms, ratio {r['ratio']:.2f} (goal < 5; "
                        f"{r['loaded_samples']} probes over {r['load_seconds']:.1f} s)"
                    )
            if args.only in (None, "burst"):
                results["burst"] = r = bench_burst(base_url)
                write_burst_report(r)
                p = r["probe"]
                print(
                    f"burst of {r['requests']}: {r['errors']} errors, {r['jobs_succeeded']}/{r['solves']} jobs "
                    f"succeeded; /health probe p50 {p['p50_s'] * 1e3:.0f} ms, p99 {p['p99_s'] * 1e3:.0f} ms, "
                    f"max {p['max_s'] * 1e3:.0f} ms (goal p99 <= {r['goal_p99_s'] * 1e3:.0f} ms)"
                )
        finally:
            process.send_signal(signal.SIGTERM)
            process.wait(timeout=30)
    results["cpus"] = os.cpu_count()
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {RESULTS.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
