"""Nothing lost: a server killed with SIGKILL mid-solve resumes its jobs at the next start."""

from __future__ import annotations

import sqlite3
import time

import httpx
from conftest import LiveServer, descendants, wait_until_gone

ITERATIONS = 15
LONG_SOLVE = {  # the built-in planner ignoring every constraint never converges: every iteration runs
    "preset": "very-hard",
    "seed": 1,
    "config": {"max_iterations": ITERATIONS, "noise": 1.0, "repair": "none"},
}


def rows(database_path, query: str, *args):
    with sqlite3.connect(database_path) as db:
        return db.execute(query, args).fetchall()


def test_a_killed_server_resumes_its_jobs(database_path):
    server = LiveServer(database_path, env={"TENSORCOORD_MAX_CONCURRENT_JOBS": "1"}).start()
    try:
        with httpx.Client(base_url=server.base_url, timeout=30) as client:
            running_id = client.post("/solve", json=LONG_SOLVE).json()["job_id"]
            queued_id = client.post("/solve", json={"preset": "hard", "seed": 2}).json()["job_id"]
            deadline = time.monotonic() + 60
            while client.get(f"/jobs/{running_id}").json()["progress"]["iteration"] < 2:
                assert time.monotonic() < deadline, "the solve did not start"
                time.sleep(0.02)
        children = descendants(server.process.pid)  # the solve process and its helpers
        assert children, "the solve runs in a child process of the server"
        server.kill()
    finally:
        server.stop()

    status = dict(rows(database_path, "select id, status from jobs"))
    assert status == {running_id: "running", queued_id: "queued"}, "the kill came too late to test anything"
    # the solve process ends with the server, at most finishing the commit it was making: none is left behind
    # to go on committing
    wait_until_gone(children, "the killed server's child processes")
    before = dict(rows(database_path, "select number, created_at from iterations where job_id = ?", running_id))
    assert 2 <= len(before) < ITERATIONS

    restarted = LiveServer(database_path).start()
    try:
        with httpx.Client(base_url=restarted.base_url, timeout=30) as client:
            deadline = time.monotonic() + 120
            while {client.get(f"/jobs/{i}").json()["status"] for i in (running_id, queued_id)} != {"succeeded"}:
                assert time.monotonic() < deadline, "the jobs did not finish after the restart"
                time.sleep(0.1)
            job = client.get(f"/jobs/{running_id}").json()
            iterations = client.get(f"/jobs/{running_id}/iterations").json()
    finally:
        restarted.stop()

    assert job["attempts"] == 2 and job["summary"]["iterations"] == ITERATIONS
    assert [it["index"] for it in iterations["data"]] == list(range(1, ITERATIONS + 1))
    after = dict(rows(database_path, "select number, created_at from iterations where job_id = ?", running_id))
    assert all(after[k] == created for k, created in before.items()), "committed iterations were redone"
    calls = rows(database_path, "select count(*) from planner_calls where job_id = ?", running_id)[0][0]
    replanned = rows(database_path, "select sum(n_replanned) from iterations where job_id = ?", running_id)[0][0]
    assert calls == replanned and calls >= ITERATIONS, "one planner call per agent replanned, none lost or redone"
