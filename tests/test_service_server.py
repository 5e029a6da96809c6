"""The service as users run it: a uvicorn process on a free loopback port, driven over real HTTP."""

from __future__ import annotations

import sqlite3

import httpx


def wait_for_job_sync(client: httpx.Client, job_id: str) -> dict:
    import time

    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        job = client.get(f"/jobs/{job_id}").json()
        if job["status"] in ("succeeded", "failed", "cancelled"):
            return job
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} did not finish")


def test_solve_and_follow_it_over_http(live_server, database_path):
    with httpx.Client(base_url=live_server.base_url, timeout=30) as client:
        assert client.get("/health").json()["status"] == "ok"
        assert client.get("/docs").status_code == 200
        accepted = client.post("/solve", json={"preset": "hard", "seed": 2})
        assert accepted.status_code == 202
        job_id = accepted.json()["job_id"]
        with client.stream("GET", f"/jobs/{job_id}/events") as stream:
            kinds = [line[7:] for line in stream.iter_lines() if line.startswith("event: ")]
        job = wait_for_job_sync(client, job_id)
        assert job["status"] == "succeeded"
        assert kinds == ["iteration"] * job["summary"]["iterations"] + ["end"]
        analysis = client.post("/analyze", json={"plans": job["final_plans"], "instance": job["instance"]}).json()
        assert analysis["conflict_free"] is True and analysis["cc"] == job["summary"]["cc"]

        too_big = client.post(
            "/analyze", content=b"x" * (5 * 1024 * 1024), headers={"content-type": "application/json"}
        )
        assert too_big.status_code == 413
        assert too_big.json()["detail"][0]["type"] == "too_large"
    with sqlite3.connect(database_path) as db:
        assert db.execute("select status, iterations_done from jobs").fetchall() == [
            ("succeeded", job["summary"]["iterations"])
        ]
