"""GET /metrics in the Prometheus text format, read back with prometheus_client's own parser, and the JSON logs."""

from __future__ import annotations

import json

import httpx
from conftest import LiveServer, wait_for_job
from prometheus_client.parser import text_string_to_metric_families

LLM_SOLVE = {
    "preset": "easy",
    "config": {
        "planner": "openai",
        "max_iterations": 1,
        "repair": "none",
        "llm": {"model": "test-model", "retries": 0},
    },
}


def samples(text: str) -> dict[tuple[str, tuple], float]:
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
    }


async def test_metrics_after_a_few_solves(make_client, llm_server):
    async with make_client() as client:
        builtin_ids = [
            (await client.post("/solve", json={"preset": "medium", "seed": k})).json()["job_id"] for k in range(3)
        ]
        llm_id = (await client.post("/solve", json=LLM_SOLVE)).json()["job_id"]
        jobs = [await wait_for_job(client, job_id) for job_id in [*builtin_ids, llm_id]]
        plans = jobs[0]["final_plans"]
        assert (await client.post("/analyze", json={"plans": plans})).status_code == 200
        response = await client.get("/metrics")
    assert response.status_code == 200 and response.headers["content-type"].startswith("text/plain")
    values = samples(response.text)
    iterations = sum(job["summary"]["iterations"] for job in jobs)
    builtin_calls = 3 * sum(job["summary"]["iterations"] for job in jobs[:3])  # medium: 3 agents

    assert values[("tensorcoord_jobs", (("status", "succeeded"),))] == 4
    assert values[("tensorcoord_queue_depth", ())] == 0
    solves_timed = values[("tensorcoord_solve_duration_seconds_count", (("status", "succeeded"),))]
    last_bucket = (("le", "+Inf"), ("status", "succeeded"))
    solves_in_last_bucket = values[("tensorcoord_solve_duration_seconds_bucket", last_bucket)]
    assert solves_timed == solves_in_last_bucket == 4
    iterations_timed = values[("tensorcoord_iteration_duration_seconds_count", ())]
    assert iterations_timed == iterations
    assert values[("tensorcoord_planner_calls_total", (("model", ""), ("planner", "builtin")))] == builtin_calls
    llm = (("model", "test-model"), ("planner", "openai"))
    assert values[("tensorcoord_planner_calls_total", llm)] == 2  # easy: 2 agents
    invalid = (("kind", "invalid_answer"), *llm)  # every answer is no plan, twice: each call falls back
    assert values[("tensorcoord_planner_fallbacks_total", invalid)] == 2
    assert values[("tensorcoord_planner_errors_total", invalid)] == 2
    assert not any(name == "tensorcoord_planner_errors_total" and key != invalid for name, key in values)
    assert values[("tensorcoord_planner_tokens_total", (("kind", "prompt"), *llm))] == 2 * 2 * 10  # 2 requests each
    assert values[("tensorcoord_planner_latency_seconds_count", llm)] == 2
    analyses_timed = values[("tensorcoord_analysis_duration_seconds_count", (("outcome", "ok"),))]
    assert analyses_timed == 1
    assert values[("tensorcoord_webhook_deliveries_total", (("outcome", "delivered"),))] == 0
    assert (
        values[("tensorcoord_http_requests_total", (("method", "POST"), ("route", "/solve"), ("status", "202")))] == 4
    )
    assert jobs[3]["usage"] == {
        "planner_calls": 2,
        "prompt_tokens": 40,
        "completion_tokens": 20,
        "reasoning_tokens": 0,
        "cached_tokens": 0,
        "planner_fallbacks": 2,
        "planner_errors": {"invalid_answer": 2},
        "cost_usd": None,
        "cached_calls": 0,
    }


def test_json_logs_carry_the_request_and_job_ids(database_path, tmp_path):
    log_path = tmp_path / "server.log"
    env = {"TENSORCOORD_LOG_FORMAT": "json", "TENSORCOORD_LOG_LEVEL": "info"}
    server = LiveServer(database_path, env=env, log_path=log_path).start()
    try:
        with httpx.Client(base_url=server.base_url, timeout=30) as client:
            accepted = client.post("/solve", json={"preset": "easy"}, headers={"X-Request-ID": "req-solve-1"})
            assert accepted.headers["x-request-id"] == "req-solve-1"
            job_id = accepted.json()["job_id"]
            while client.get(f"/jobs/{job_id}").json()["status"] != "succeeded":
                pass
            generated = client.get(f"/jobs/{job_id}").headers["x-request-id"]
    finally:
        server.stop()
    lines = [json.loads(line) for line in log_path.read_text().splitlines() if line.strip()]
    assert all({"time", "level", "logger", "message", "request_id", "job_id"} <= line.keys() for line in lines)
    solve = [line for line in lines if line["request_id"] == "req-solve-1"]
    assert solve and solve[0]["logger"] == "tensor_coord.access" and "POST /solve 202" in solve[0]["message"]
    reads = [line for line in lines if line["request_id"] == generated]
    assert reads and reads[0]["job_id"] == job_id
    in_the_solve_process = [line for line in lines if line["logger"] == "tensor_coord.solve"]
    assert in_the_solve_process and all(line["job_id"] == job_id for line in in_the_solve_process)
