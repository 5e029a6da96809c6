"""API key on and off, CORS, request size limits, and LLM keys never leaving the environment."""

from __future__ import annotations

import httpx
from conftest import both_backends, wait_for_job

KEY = "k-test-123"


async def test_without_a_key_setting_nothing_needs_one(client):
    assert (await client.get("/jobs")).status_code == 200
    assert (await client.get("/openapi.json")).status_code == 200
    assert "securitySchemes" not in (await client.get("/openapi.json")).json().get("components", {})


async def test_with_a_key_every_endpoint_but_health_needs_it(make_client):
    async with make_client(api_key=KEY) as client:
        assert (await client.get("/health")).status_code == 200
        for method, path in [
            ("GET", "/jobs"),
            ("POST", "/solve"),
            ("GET", "/presets"),
            ("POST", "/analyze"),
            ("GET", "/jobs/x"),
            ("GET", "/version"),
            ("GET", "/openapi.json"),
            ("GET", "/docs"),
        ]:
            response = await client.request(method, path)
            assert response.status_code == 401, path
            assert response.headers["www-authenticate"] == "Bearer"
            assert response.json()["detail"][0]["loc"] == ["header", "Authorization"]
        wrong = await client.get("/jobs", headers={"Authorization": "Bearer nope"})
        assert wrong.status_code == 401
        assert (await client.get("/jobs", headers={"Authorization": KEY})).status_code == 401

        auth = {"Authorization": f"Bearer {KEY}"}
        assert (await client.get("/jobs", headers=auth)).status_code == 200
        solve = await client.post("/solve", json={"preset": "easy"}, headers=auth)
        assert solve.status_code == 202
        client.headers.update(auth)
        await wait_for_job(client, solve.json()["job_id"])
        schema = (await client.get("/openapi.json")).json()
        assert schema["paths"]["/solve"]["post"]["security"] == [{"bearer": []}]
        assert "security" not in schema["paths"]["/health"]["get"]


async def test_cors_is_off_by_default(client):
    response = await client.get("/health", headers={"Origin": "https://example.org"})
    assert "access-control-allow-origin" not in response.headers


async def test_cors_allows_the_configured_origins(make_client):
    async with make_client(cors_origins="https://a.example, https://b.example", api_key=KEY) as client:
        preflight = await client.options(
            "/solve",
            headers={
                "Origin": "https://a.example",
                "Access-Control-Request-Method": "POST",
                "Access-Control-Request-Headers": "authorization,content-type",
            },
        )
        assert preflight.status_code == 200
        assert preflight.headers["access-control-allow-origin"] == "https://a.example"
        other = await client.get("/health", headers={"Origin": "https://c.example"})
        assert "access-control-allow-origin" not in other.headers


async def test_a_body_over_the_limit_is_413(make_client):
    async with make_client(max_body_bytes=2048) as client:
        big = {"plans": [["wait"] * 400]}
        response = await client.post("/analyze", json=big)
        assert response.status_code == 413
        assert response.json()["detail"][0]["type"] == "too_large"

        async def chunks():  # no Content-Length: counted while it streams
            yield b'{"plans": [["wait"'
            for _ in range(400):
                yield b', "wait"'
            yield b"]]}"

        streamed = await client.post("/analyze", content=chunks(), headers={"content-type": "application/json"})
        assert streamed.status_code == 413
        assert set(streamed.json()) == {"detail"}
        assert (await client.post("/analyze", json={"plans": [["wait"] * 10]})).status_code == 200


async def test_a_bad_content_length_is_400(client):
    request = client.build_request("POST", "/analyze", content=b"{}", headers={"content-type": "application/json"})
    request.headers["content-length"] = "abc"
    response = await client.send(request)
    assert response.status_code == 400


@both_backends
async def test_llm_keys_are_never_stored_or_returned(make_client, monkeypatch, db_rows, database_url):
    from openai_server import OpenAIServer

    secret = "sk-secret-never-show-0123456789"
    answer = '{"actions": ["wait"]}'
    with OpenAIServer(lambda request: answer) as server:
        monkeypatch.setenv("OPENAI_BASE_URL", server.base_url)
        monkeypatch.setenv("OPENAI_API_KEY", secret)
        monkeypatch.setenv("TENSORCOORD_LLM_MODEL", "test-model")
        async with make_client() as client:
            body = {"preset": "easy", "config": {"planner": "openai", "max_iterations": 2, "llm": {"retries": 0}}}
            job = await wait_for_job(client, (await client.post("/solve", json=body)).json()["job_id"])
            assert job["status"] == "succeeded", job["error"]
            texts = [httpx.Response(200, json=job).text]
            for k in range(1, job["progress"]["iteration"] + 1):
                record = await client.get(f"/jobs/{job['id']}/iterations/{k}")
                texts.append(record.text)
                assert record.json()["planner_calls"][0]["planner"] == "openai"
        sent = {name.lower(): value for name, value in server.headers[0].items()}
        assert secret in sent["authorization"]  # the key did reach the LLM endpoint
    assert all(secret not in text for text in texts)
    tables = ["jobs", "iterations", "planner_calls"]
    if database_url.startswith("postgresql"):  # the queue's tables too: a job there holds our job id only
        tables += ["procrastinate_jobs", "procrastinate_events"]
    dump = "\n".join(str(row) for table in tables for row in db_rows(f"select * from {table}"))
    assert "test-model" in dump or "openai" in dump
    assert secret not in dump


async def test_llm_settings_are_read_by_the_server_when_a_job_starts(make_client, monkeypatch):
    """The solve process gets the server's LLM settings with the job: variables set after the server (and its
    fork server) started still reach the planner, with nothing copied into the child's environment."""
    from openai_server import OpenAIServer

    for name in ("OPENAI_BASE_URL", "OPENAI_API_KEY", "TENSORCOORD_LLM_MODEL"):
        monkeypatch.delenv(name, raising=False)
    with OpenAIServer(lambda request: '{"actions": ["wait"]}') as server:
        async with make_client() as client:
            first = await client.post("/solve", json={"preset": "easy", "config": {"max_iterations": 1}})
            assert (await wait_for_job(client, first.json()["job_id"]))["status"] == "succeeded"
            monkeypatch.setenv("OPENAI_BASE_URL", server.base_url)
            monkeypatch.setenv("OPENAI_API_KEY", "sk-late-0123456789")
            monkeypatch.setenv("TENSORCOORD_LLM_MODEL", "late-model")
            body = {"preset": "easy", "config": {"planner": "openai", "max_iterations": 1, "llm": {"retries": 0}}}
            job = await wait_for_job(client, (await client.post("/solve", json=body)).json()["job_id"])
            assert job["status"] == "succeeded", job["error"]
            record = (await client.get(f"/jobs/{job['id']}/iterations/1")).json()
        assert [call["planner"] for call in record["planner_calls"]] == ["openai"] * len(
            record["analysis"]["agent_ids"]
        )
        assert server.requests, [call["error"] for call in record["planner_calls"]]
        assert {request["model"] for request in server.requests} == {"late-model"}
