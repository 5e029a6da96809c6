"""Benchmark of the web service, each ratio against a baseline measured in the same run.

1. ``POST /analyze`` of a ``very-hard`` joint plan over HTTP (a real uvicorn process on loopback, analyses
   in its worker processes) against the core ``analyze`` call alone in this process. Goal: median ratio at
   most 2.
2. Responsiveness: the p99 latency of ``GET /health`` while 20 ``/analyze`` calls of 50-agent plans
   (shortest paths on a 20x20 grid, T = 40, with the instance) and 20 solves (``hard`` preset, default
   config) run at once, against its p99 when the service is idle. Goal: ratio under 5.

Writes ``docs/results/bench_service.json``.

    python bench/service.py [--repeats 30]
"""

from __future__ import annotations

import argparse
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

from app.core.analysis import analyze  # noqa: E402
from app.core.domain import parse_instance  # noqa: E402
from app.core.instances import preset  # noqa: E402
from app.core.models import SolveConfig  # noqa: E402
from app.core.refine import solve  # noqa: E402

RESULTS = ROOT / "docs" / "results" / "bench_service.json"


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def start_server(database: Path) -> tuple[subprocess.Popen, str]:
    port = free_port()
    env = {**os.environ, "TENSORCOORD_DATABASE_URL": f"sqlite:///{database}", "TENSORCOORD_LOG_LEVEL": "warning",
           "TENSORCOORD_MAX_CONCURRENT_JOBS": "4"}
    process = subprocess.Popen([sys.executable, "-m", "app.service", "--port", str(port)], cwd=ROOT, env=env)
    base_url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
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
    instance = parse_instance({
        "name": "fifty", "grid": {"width": 20, "height": 20}, "horizon": 40,
        "agents": [{"id": f"a{i}", "start": cells[i], "goal": cells[50 + i]} for i in range(50)],
    })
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        process, base_url = start_server(Path(tmp) / "bench.db")
        try:
            with httpx.Client(base_url=base_url, timeout=600) as client:
                analyze_result = bench_analyze(client, args.repeats)
                print(f"POST /analyze very-hard: core {analyze_result['core_median_s'] * 1e3:.1f} ms, "
                      f"HTTP {analyze_result['http_median_s'] * 1e3:.1f} ms, ratio {analyze_result['ratio']:.2f} "
                      f"(goal <= 2)")
                health = bench_responsiveness(base_url, client)
                print(f"GET /health p99: idle {health['idle_p99_s'] * 1e3:.2f} ms, under load "
                      f"{health['loaded_p99_s'] * 1e3:.2f} ms, ratio {health['ratio']:.2f} (goal < 5; "
                      f"{health['loaded_samples']} probes over {health['load_seconds']:.1f} s)")
        finally:
            process.send_signal(signal.SIGTERM)
            process.wait(timeout=30)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({"analyze": analyze_result, "health": health, "cpus": os.cpu_count()}, indent=2) + "\n")
    print(f"wrote {RESULTS.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
