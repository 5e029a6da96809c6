"""The request budget of the distributed shape, in a real PostgreSQL: max_in_flight and tokens_per_minute over
several worker processes, a slot of a holder that died freed after its lease, a 429 pause seen by every
worker."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys

import pytest
from conftest import REPO_ROOT
from openai_server import OpenAIServer, Reply, answer_two_robots

from app.llm.pg_budget import PostgresBudget
from app.llm.requests import expected_tokens
from app.service.db import libpq_url

WORKER = """
import asyncio, sys
from app.core.models import LLMSettings, SolveConfig
from app.llm.planner import make_planner
from app.llm.settings import LLMEnvironment
from test_llm_planner import problem

async def main(profiles, dsn, profile, plans):
    environment = LLMEnvironment(profiles=profiles, budget_database=dsn)
    planner = make_planner(SolveConfig(llm=LLMSettings(profile=profile, retries=0)), environment)
    try:
        await asyncio.gather(*(planner.plan(problem()) for _ in range(plans)))
    finally:
        await planner.aclose()

asyncio.run(main(sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])))
"""


def run_workers(server: OpenAIServer, tmp_path, postgres_url: str, profile: str, plans: int) -> list[int]:
    """Three worker processes, each planning ``plans`` agents at once with ``profile`` (a TOML table's body)."""
    profiles = tmp_path / "profiles.toml"
    profiles.write_text(f'[profiles.shared]\nbase_url = "{server.base_url}"\nmodel = "m"\n{profile}\n')
    env = {"PYTHONPATH": f"{REPO_ROOT}:{REPO_ROOT / 'tests'}", "PATH": "/usr/bin:/bin"}
    arguments = [str(profiles), libpq_url(postgres_url), "shared", str(plans)]
    workers = [subprocess.Popen([sys.executable, "-c", WORKER, *arguments], env=env, cwd=REPO_ROOT) for _ in range(3)]
    return [w.wait(timeout=300) for w in workers]


def test_max_in_flight_holds_over_three_worker_processes(postgres_url, tmp_path):
    with OpenAIServer(lambda request: Reply(content=json.dumps({"actions": ["wait"] * 6}), delay=0.3)) as server:
        assert run_workers(server, tmp_path, postgres_url, "max_in_flight = 2", plans=3) == [0, 0, 0]
        # each plan: a wrong answer (all-wait misses the task) and its follow-up
        assert len(server.requests) == 3 * 3 * 2
        assert server.max_in_flight == 2


async def test_tokens_per_minute_hold_over_three_worker_processes(postgres_url, tmp_path):
    def reply(request) -> Reply:
        return Reply(content=answer_two_robots(request), prompt_tokens=40, completion_tokens=20, delay=0.5)

    with OpenAIServer(reply) as server:
        profile = "max_completion_tokens = 2000\ntokens_per_minute = 5500"
        assert await asyncio.to_thread(run_workers, server, tmp_path, postgres_url, profile, 2) == [0, 0, 0]
    expected = [expected_tokens(request) for request in server.requests]
    assert len(server.requests) == 3 * 2  # each plan: one right answer
    assert 2 * max(expected) + 6 * 60 <= 5500 < 3 * min(expected)  # two requests fit at once, three never do
    assert server.max_in_flight == 2
    # all six in one minute: each counts for the 60 tokens its answer reported, not its expected ones
    assert sum(expected) > 5500
    budget = PostgresBudget(
        libpq_url(postgres_url), "shared", max_in_flight=None, requests_per_minute=None, tokens_per_minute=5500
    )
    try:
        assert await budget.wait_for(max(expected)) == 0
    finally:
        await budget.aclose()


async def test_a_worker_sees_the_tokens_another_workers_answer_reported(postgres_url):
    dsn = libpq_url(postgres_url)
    one, other = (
        PostgresBudget(dsn, "tpm", max_in_flight=None, requests_per_minute=None, tokens_per_minute=6000)
        for _ in range(2)
    )
    try:
        async with one.request(2000) as start:
            assert await other.wait_for(4000) == 0  # 2000 in flight leave room for 4000
            assert await other.wait_for(4001) > 50
            start.used = 5000  # the answer spent more than its token limit promised
        assert await other.wait_for(1000) == 0
        assert await other.wait_for(1001) > 50
    finally:
        await one.aclose()
        await other.aclose()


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
