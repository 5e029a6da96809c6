"""The request budget of the distributed shape, in a real PostgreSQL: max_in_flight over several worker
processes, a slot of a holder that died freed after its lease, a 429 pause seen by every worker."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys

import pytest
from conftest import REPO_ROOT
from openai_server import OpenAIServer, Reply

from app.llm.pg_budget import PostgresBudget
from app.service.db import libpq_url

WORKER = """
import asyncio, sys
from app.core.models import LLMSettings, SolveConfig
from app.llm.planner import make_planner
from app.llm.settings import LLMEnvironment
from test_llm_planner import problem

async def main(profiles, dsn):
    environment = LLMEnvironment(profiles=profiles, budget_database=dsn)
    planner = make_planner(SolveConfig(llm=LLMSettings(profile="shared", retries=0)), environment)
    try:
        await asyncio.gather(*(planner.plan(problem()) for _ in range(3)))
    finally:
        await planner.aclose()

asyncio.run(main(sys.argv[1], sys.argv[2]))
"""


def test_max_in_flight_holds_over_three_worker_processes(postgres_url, tmp_path):
    with OpenAIServer(lambda request: Reply(content=json.dumps({"actions": ["wait"] * 6}), delay=0.3)) as server:
        profiles = tmp_path / "profiles.toml"
        profiles.write_text(f'[profiles.shared]\nbase_url = "{server.base_url}"\nmodel = "m"\nmax_in_flight = 2\n')
        env = {"PYTHONPATH": f"{REPO_ROOT}:{REPO_ROOT / 'tests'}", "PATH": "/usr/bin:/bin"}
        workers = [
            subprocess.Popen(
                [sys.executable, "-c", WORKER, str(profiles), libpq_url(postgres_url)], env=env, cwd=REPO_ROOT
            )
            for _ in range(3)
        ]
        assert [w.wait(timeout=300) for w in workers] == [0, 0, 0]
        # each plan: a wrong answer (all-wait misses the task) and its follow-up
        assert len(server.requests) == 3 * 3 * 2
        assert server.max_in_flight == 2


async def test_a_dead_holders_slot_is_freed_after_its_lease(postgres_url):
    dsn = libpq_url(postgres_url)
    dead = PostgresBudget(dsn, "lease", max_in_flight=1, requests_per_minute=None, lease_seconds=0.5)
    held = dead.request()
    await held.__aenter__()  # taken and never given back
    await dead._connection.close()
    alive = PostgresBudget(dsn, "lease", max_in_flight=1, requests_per_minute=None)
    try:
        async with asyncio.timeout(30):
            async with alive.request():
                pass
    finally:
        await alive.aclose()


async def test_a_pause_holds_back_every_worker_of_the_budget(postgres_url):
    dsn = libpq_url(postgres_url)
    one = PostgresBudget(dsn, "paused", max_in_flight=None, requests_per_minute=None)
    other = PostgresBudget(dsn, "paused", max_in_flight=None, requests_per_minute=None)
    unrelated = PostgresBudget(dsn, "elsewhere", max_in_flight=None, requests_per_minute=None)
    try:
        async with one.request():
            pass
        one.slow_down(30.0)
        await asyncio.gather(*one._pauses)
        assert await other._try_start(None) > 20
        assert await unrelated._try_start(None) <= 0
    finally:
        for budget in (one, other, unrelated):
            await budget.aclose()


@pytest.mark.parametrize("rpm", [2])
async def test_requests_per_minute_hold_over_workers(postgres_url, rpm):
    dsn = libpq_url(postgres_url)
    budgets = [PostgresBudget(dsn, "rpm", max_in_flight=None, requests_per_minute=rpm) for _ in range(3)]
    try:
        waits = [await budget._try_start(rpm) for budget in budgets]
        assert waits[:rpm] == [0.0] * rpm and waits[rpm] > 50  # the third start waits for the minute
    finally:
        for budget in budgets:
            await budget.aclose()
