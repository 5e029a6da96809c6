"""Record and replay of LLM answers: the request key, the store in a real SQLite database, export and import
as JSON lines, a replay with no key that sends no request and gives the same plans, and a miss that fails."""

from __future__ import annotations

import json

import pytest
from conftest import sqlite_url, wait_for_job
from openai_server import OpenAIServer, last_user_message
from test_refine import A_PLAN, B_MEETS, CROSSING

from app.cli import main
from app.core.models import LLMSettings, SolveConfig
from app.llm.answers import AnswerMissing, answer_key, request_identity
from app.llm.planner import solve_with_planner
from app.llm.settings import LLMEnvironment
from app.service.answers import DatabaseAnswerStore
from app.service.db import make_engine, upgrade_database

PROFILE = """
[profiles.recorded]
base_url = "{url}"
model = "recorded-model"
api_key_env = "RECORDING_KEY"
price_input_per_mtok = 1.0
price_output_per_mtok = 4.0
"""


def answer(request: dict) -> str:
    """The colliding plans, every time: the loop runs all its iterations, each with new constraints."""
    return json.dumps({"actions": A_PLAN if "You are Robot a." in last_user_message(request) else B_MEETS})


def test_the_key_is_the_request_with_the_base_url_reduced():
    messages = [{"role": "user", "content": "plan"}]
    one = request_identity("openai", "http://127.0.0.1/v1/", "m", {"temperature": 0.2}, messages)
    same = request_identity("openai", "http://127.0.0.1:80/v1", "m", {"temperature": 0.2}, messages)
    assert one == same and answer_key(one) == answer_key(same) and len(answer_key(one)) == 64
    other = request_identity("openai", "http://127.0.0.1/v1", "m", {"temperature": 0.3}, messages)
    assert answer_key(other) != answer_key(one)


def database(path) -> tuple[str, DatabaseAnswerStore]:
    url = sqlite_url(path)
    upgrade_database(url)
    return url, DatabaseAnswerStore(make_engine(url))


async def solve_with_cache(mode: str, store: DatabaseAnswerStore, environment: LLMEnvironment):
    config = SolveConfig(max_iterations=3, repair="none", llm=LLMSettings(profile="recorded", cache=mode, retries=0))
    return await solve_with_planner(CROSSING, config, llm_environment=environment, answers=store)


async def test_a_recorded_solve_replays_elsewhere_without_a_key_and_sends_nothing(tmp_path, monkeypatch, capsys):
    with OpenAIServer(answer) as server:
        profiles = tmp_path / "profiles.toml"
        profiles.write_text(PROFILE.format(url=server.base_url))
        variables = {"profiles": str(profiles)}
        _, recording = database(tmp_path / "recording.db")
        recorded = await solve_with_cache(
            "write", recording, LLMEnvironment(**variables, keys={"RECORDING_KEY": "secret-key"})
        )
        sent = len(server.requests)
        assert len(recorded.iterations) == 3 and sent == 2 + 1 + 1  # both agents, then the yielding one
        assert recorded.iterations[0].cost_usd > 0

        exported = tmp_path / "answers.jsonl"
        assert main(["llm-cache", "export", str(exported), "--url", sqlite_url(tmp_path / "recording.db")]) == 0
        assert len(exported.read_text().splitlines()) == sent and "secret-key" not in exported.read_text()
        fresh = sqlite_url(tmp_path / "fresh.db")
        assert main(["llm-cache", "import", str(exported), "--url", fresh]) == 0
        assert "imported 4 recorded answers" in capsys.readouterr().err

        monkeypatch.delenv("RECORDING_KEY", raising=False)
        replayed = await solve_with_cache("read", DatabaseAnswerStore(make_engine(fresh)), LLMEnvironment(**variables))
        assert len(server.requests) == sent  # nothing reached the endpoint
    assert replayed.final_plans == recorded.final_plans
    assert [r.plans for r in replayed.iterations] == [r.plans for r in recorded.iterations]
    calls = [c for r in replayed.iterations for c in r.planner_calls]
    assert all(c.replayed and c.cost_usd == 0.0 for c in calls)
    assert [c.prompt_tokens for c in calls] == [c.prompt_tokens for r in recorded.iterations for c in r.planner_calls]


async def test_readwrite_asks_only_what_is_not_recorded(tmp_path):
    with OpenAIServer(answer) as server:
        profiles = tmp_path / "profiles.toml"
        profiles.write_text(PROFILE.format(url=server.base_url))
        environment = LLMEnvironment(profiles=str(profiles), keys={"RECORDING_KEY": "k"})
        _, store = database(tmp_path / "answers.db")
        first = await solve_with_cache("readwrite", store, environment)
        asked = len(server.requests)
        again = await solve_with_cache("readwrite", store, environment)
        assert asked == 4 and len(server.requests) == asked
    assert again.final_plans == first.final_plans


async def test_a_miss_in_read_mode_fails_naming_the_call(tmp_path):
    profiles = tmp_path / "profiles.toml"
    profiles.write_text(PROFILE.format(url="http://127.0.0.1:9/v1"))
    _, store = database(tmp_path / "empty.db")
    # both agents are asked at once: whichever misses first is named
    with pytest.raises(AnswerMissing, match="agent [ab], iteration 1: config.llm.cache is 'read' and no answer"):
        await solve_with_cache("read", store, LLMEnvironment(profiles=str(profiles)))


async def test_a_job_that_misses_a_recorded_answer_fails(client, tmp_path, monkeypatch):
    profiles = tmp_path / "profiles.toml"
    profiles.write_text(PROFILE.format(url="http://127.0.0.1:9/v1"))
    monkeypatch.setenv("TENSORCOORD_LLM_PROFILES", str(profiles))
    config = {"max_iterations": 1, "llm": {"profile": "recorded", "cache": "read"}}
    accepted = await client.post("/solve", json={"instance": CROSSING.to_json(), "config": config})
    job = await wait_for_job(client, accepted.json()["job_id"])
    assert job["status"] == "failed" and "no answer is recorded for its request" in job["error"]
    assert "iteration 1" in job["error"]
