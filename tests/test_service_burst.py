"""A burst of 50 solves: all accepted at once, run a few at a time, every iteration of every job stored."""

from __future__ import annotations

import asyncio

from conftest import both_backends, wait_for_job

PRESETS = ("easy", "medium", "hard")


@both_backends
async def test_a_burst_of_50_jobs_completes_with_every_iteration_stored(make_client, db_rows):
    async with make_client(max_concurrent_jobs=4) as client:
        bodies = [{"preset": PRESETS[i % 3], "seed": i, "config": {"max_iterations": 3}} for i in range(50)]
        responses = await asyncio.gather(*(client.post("/solve", json=body) for body in bodies))
        assert [r.status_code for r in responses] == [202] * 50
        ids = [r.json()["job_id"] for r in responses]
        jobs = [await wait_for_job(client, job_id, timeout=150) for job_id in ids]
    assert [job["status"] for job in jobs] == ["succeeded"] * 50
    for job in jobs:
        iterations = db_rows("select number from iterations where job_id = :id order by number", id=job["id"])
        assert [n for (n,) in iterations] == list(range(1, job["summary"]["iterations"] + 1))
        [(calls,)] = db_rows("select count(*) from planner_calls where job_id = :id", id=job["id"])
        [(replanned,)] = db_rows("select sum(n_replanned) from iterations where job_id = :id", id=job["id"])
        assert calls == replanned >= job["n_agents"]  # every agent plans in iteration 1, then the yielding ones
