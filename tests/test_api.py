"""The API in process (httpx over ASGI with the lifespan run): solves, jobs, analyses, presets, imports,
validation errors and the error shape."""

from __future__ import annotations

import asyncio

import pytest
from conftest import both_backends, wait_for_job

from app.core.instances import MOVINGAI_DIR

INSTANCE = {
    "name": "two",
    "grid": {"width": 5, "height": 5, "obstacles": [[2, 2]]},
    "horizon": 12,
    "agents": [
        {"id": "r0", "start": [0, 0], "goal": [4, 0]},
        {"id": "r1", "start": [4, 0], "goal": [0, 0]},
    ],
}


def error_locs(response) -> list[list]:
    return [item["loc"] for item in response.json()["detail"]]


async def test_health_and_version(client):
    health = (await client.get("/health")).json()
    assert health["status"] == "ok" and health["database"] == "ok"
    assert health["jobs_running"] == health["jobs_waiting"] == 0
    if client.app.state.settings.distributed:  # the test's worker runs in the same event loop
        assert health["shape"] == "distributed" and health["queue"]["workers"] == 1
    else:
        assert health["shape"] == "embedded" and health["queue"] is None
    version = (await client.get("/version")).json()
    assert version["name"] == "tensor-coord" and version["version"]


@both_backends
async def test_solve_a_preset_to_the_end(client):
    response = await client.post("/solve", json={"preset": "hard", "seed": 3, "config": {"max_iterations": 4}})
    assert response.status_code == 202
    body = response.json()
    assert body["status"] == "queued" and response.headers["location"] == f"/jobs/{body['job_id']}"
    assert body["links"]["events"] == f"/jobs/{body['job_id']}/events"

    job = await wait_for_job(client, body["job_id"])
    assert job["status"] == "succeeded", job["error"]
    summary = job["summary"]
    assert summary["iterations"] == job["progress"]["iteration"] >= 1
    assert job["progress"]["max_iterations"] == 4
    assert summary["conflict_free"] is True and summary["conflicts"] == 0
    assert set(summary) >= {"converged", "iterations", "conflicts", "cc", "repaired"}
    assert set(job["final_plans"]) == {a["id"] for a in job["instance"]["agents"]}
    assert job["source"] == {"kind": "preset", "preset": "hard", "seed": 3}

    iterations = (await client.get(f"/jobs/{job['id']}/iterations")).json()
    assert iterations["count"] == summary["iterations"]
    assert [it["index"] for it in iterations["data"]] == list(range(1, iterations["count"] + 1))
    first = (await client.get(iterations["data"][0]["link"])).json()
    assert iterations["data"][0]["cp_rank_exact"] is first["analysis"]["cp_rank_exact"] is True
    assert first["index"] == 1
    assert len(first["planner_calls"]) == 4 and first["planner_calls"][0]["planner"] == "builtin"
    assert {"cc", "cp_rank", "rho", "tucker"} <= set(first["analysis"])
    assert len(first["analysis"]["positions"]) == 4


async def test_cp_factors_are_kept_only_when_asked(client, db_rows):
    """Each analysis' CP factors (agents x R*, R* >= N) are in a result and stored only with keep_cp_factors;
    the default documents never carry them."""
    for keep in (False, True):
        config = {"max_iterations": 2, "repair": "none", "keep_cp_factors": keep}
        job = await wait_for_job(
            client, (await client.post("/solve", json={"instance": INSTANCE, "config": config})).json()["job_id"]
        )
        assert job["status"] == "succeeded", job["error"]
        base = f"/jobs/{job['id']}/iterations/1"
        full = (await client.get(base, params={"detail": "full"})).json()
        assert (await client.get(base)).json()["analysis"]["cp"] is None
        stored = db_rows("select cp from iterations where job_id = :id", id=job["id"])
        assert stored and all((cp is not None) is keep for (cp,) in stored)
        if keep:
            cp = full["analysis"]["cp"]
            assert len(cp["U"]) == 2 and len(cp["weights"]) == full["analysis"]["cp_rank"]
        else:
            assert full["analysis"]["cp"] is None


async def test_planner_prompts_and_answers_are_given_on_request(client, llm_server):
    """An LLM iteration's default document lists its planner calls without their texts; detail=full and
    GET /jobs/{id}/iterations/{k}/planner-calls give them, as they were stored."""
    config = {"planner": "openai", "max_iterations": 1, "repair": "none", "llm": {"model": "test-model", "retries": 0}}
    job = await wait_for_job(
        client, (await client.post("/solve", json={"instance": INSTANCE, "config": config})).json()["job_id"]
    )
    assert job["status"] == "succeeded", job["error"]
    base = f"/jobs/{job['id']}/iterations/1"
    default = (await client.get(base)).json()["planner_calls"]
    assert [c["agent_id"] for c in default] == ["r0", "r1"]
    assert all("prompt" not in c and "response" not in c and c["model"] == "test-model" for c in default)
    listed = (await client.get(f"{base}/planner-calls")).json()
    assert listed["count"] == 2 and [c["agent_id"] for c in listed["data"]] == ["r0", "r1"]
    assert all("r0" in c["prompt"] or "r1" in c["prompt"] for c in listed["data"])
    assert all("no plan here" in c["response"] for c in listed["data"])
    assert {k: v for k, v in listed["data"][0].items() if k not in ("prompt", "response")} == default[0]
    assert (await client.get(base, params={"detail": "full"})).json()["planner_calls"] == listed["data"]
    mine = (await client.get(f"{base}/planner-calls", params={"agent": "r1"})).json()
    assert mine["count"] == 1 and mine["data"] == listed["data"][1:]
    missing = await client.get(f"/jobs/{job['id']}/iterations/9/planner-calls")
    assert missing.status_code == 404 and error_locs(missing) == [["path", "k"]]


@both_backends
async def test_solve_an_instance_and_read_the_rows_back(client, db_rows):
    response = await client.post("/solve", json={"instance": INSTANCE, "config": {"max_iterations": 3}})
    job = await wait_for_job(client, response.json()["job_id"])
    assert job["status"] == "succeeded"
    assert job["source"]["kind"] == "instance" and job["instance_name"] == "two"
    [(status,)] = db_rows("select status from jobs where id = :id", id=job["id"])
    [(iterations,)] = db_rows("select count(*) from iterations where job_id = :id", id=job["id"])
    [(calls,)] = db_rows("select count(*) from planner_calls where job_id = :id", id=job["id"])
    assert status == "succeeded"
    # both agents in the first iteration, then only the agent that yields
    assert iterations == job["summary"]["iterations"] and calls == 2 + (iterations - 1)
    summaries = (await client.get(f"/jobs/{job['id']}/iterations")).json()["data"]
    assert [s["n_replanned"] for s in summaries] == [2] + [1] * (iterations - 1)
    last = (await client.get(summaries[-1]["link"])).json()
    assert last["replanned"] == [c["agent_id"] for c in last["planner_calls"]] and len(last["replanned"]) == 1
    assert "priorities" in last and "raised" in last


@pytest.mark.parametrize(
    ("body", "loc"),
    [
        ({}, ["body"]),
        ({"preset": "hard", "instance": INSTANCE}, ["body"]),
        ({"preset": "nope"}, ["body", "preset"]),
        ({"preset": "hard", "seed": -1}, ["body", "seed"]),
        ({"instance": INSTANCE, "seed": 2}, ["body"]),
        ({"instance": {**INSTANCE, "horizon": 0}}, ["body", "instance", "horizon"]),
        (
            {"instance": {**INSTANCE, "agents": [INSTANCE["agents"][0], {**INSTANCE["agents"][1], "start": [9, 9]}]}},
            ["body", "instance", "agents", 1, "start"],
        ),
        ({"preset": "easy", "config": {"max_iterations": 0}}, ["body", "config", "max_iterations"]),
        ({"preset": "easy", "config": {"planner": "magic"}}, ["body", "config", "planner"]),
        ({"preset": "easy", "config": {"rank_time_limit": -1}}, ["body", "config", "rank_time_limit"]),
        ({"preset": "easy", "config": {"keep_cp_factors": "sometimes"}}, ["body", "config", "keep_cp_factors"]),
        ({"preset": "easy", "config": {"colour": "red"}}, ["body", "config", "colour"]),
        ({"preset": "easy", "config": {"tucker_ranks": [0, 1, 1]}}, ["body"]),
        ({"preset": "easy", "config": {"tucker_ranks": [9, 1, 1]}}, ["body", "config", "tucker_ranks"]),
        ({"preset": "easy", "extra": 1}, ["body", "extra"]),
        ({"preset": "easy", "config": {"planner": "openai"}}, ["body", "config", "llm", "model"]),
    ],
)
async def test_bad_solve_bodies_are_422_naming_the_field(client, body, loc, monkeypatch):
    monkeypatch.delenv("TENSORCOORD_LLM_MODEL", raising=False)
    response = await client.post("/solve", json=body)
    if loc[-1] == "model" and client.app.state.settings.distributed:
        # the model may be in the workers' environment, which the API cannot see: the worker decides
        assert response.status_code == 202
        await client.post(f"/jobs/{response.json()['job_id']}/cancel")
        return
    assert response.status_code == 422
    assert loc in error_locs(response)
    assert all(item["msg"] and item["type"] for item in response.json()["detail"])


async def test_malformed_json_is_422(client):
    response = await client.post("/solve", content=b"{not json", headers={"content-type": "application/json"})
    assert response.status_code == 422
    assert response.json()["detail"][0]["type"] == "json_invalid"


async def test_unknown_jobs_are_404_everywhere(client):
    for method, path in [
        ("GET", "/jobs/missing"),
        ("GET", "/jobs/missing/iterations"),
        ("GET", "/jobs/missing/iterations/1"),
        ("GET", "/jobs/missing/events"),
        ("POST", "/jobs/missing/cancel"),
        ("DELETE", "/jobs/missing"),
    ]:
        response = await client.request(method, path)
        assert response.status_code == 404, path
        assert error_locs(response) == [["path", "job_id"]]


async def test_iteration_beyond_the_last_is_404_and_bad_k_is_422(client):
    job = await wait_for_job(client, (await client.post("/solve", json={"preset": "easy"})).json()["job_id"])
    missing = await client.get(f"/jobs/{job['id']}/iterations/99")
    assert missing.status_code == 404 and error_locs(missing) == [["path", "k"]]
    assert (await client.get(f"/jobs/{job['id']}/iterations/0")).status_code == 422
    assert (await client.get(f"/jobs/{job['id']}/iterations/x")).status_code == 422


@both_backends
async def test_list_jobs_pages_and_filters(client):
    ids = [(await client.post("/solve", json={"preset": "easy", "seed": s})).json()["job_id"] for s in range(3)]
    for job_id in ids:
        await wait_for_job(client, job_id)
    page = (await client.get("/jobs", params={"limit": 2})).json()
    assert page["count"] == 3 and len(page["data"]) == 2
    rest = (await client.get("/jobs", params={"limit": 2, "offset": 2})).json()
    assert {j["id"] for j in page["data"] + rest["data"]} == set(ids)
    assert "instance" not in page["data"][0]
    assert (await client.get("/jobs", params={"status": "succeeded"})).json()["count"] == 3
    assert (await client.get("/jobs", params={"status": "queued"})).json()["count"] == 0
    for params, loc in [
        ({"status": "done"}, ["query", "status"]),
        ({"limit": 0}, ["query", "limit"]),
        ({"offset": -1}, ["query", "offset"]),
    ]:
        response = await client.get("/jobs", params=params)
        assert response.status_code == 422 and error_locs(response) == [loc]


async def test_cancel_a_finished_job_is_409(client):
    job = await wait_for_job(client, (await client.post("/solve", json={"preset": "easy"})).json()["job_id"])
    response = await client.post(f"/jobs/{job['id']}/cancel")
    assert response.status_code == 409
    assert response.json()["detail"][0]["type"] == "conflict"


@both_backends
async def test_cancel_a_running_job(client):
    slow = {"preset": "very-hard", "config": {"max_iterations": 50, "noise": 1.0, "repair": "none"}}
    job_id = (await client.post("/solve", json=slow)).json()["job_id"]
    while (await client.get(f"/jobs/{job_id}")).json()["progress"]["iteration"] < 1:
        pass
    response = await client.post(f"/jobs/{job_id}/cancel")
    assert response.status_code == 200
    job = response.json()
    assert job["status"] == "cancelled" and job["progress"]["iteration"] < 50
    assert (await client.post(f"/jobs/{job_id}/cancel")).status_code == 409


@both_backends
async def test_cancel_a_queued_job(make_client):
    slow = {"preset": "very-hard", "config": {"max_iterations": 50, "noise": 1.0, "repair": "none"}}
    async with make_client(max_concurrent_jobs=1) as client:
        first = (await client.post("/solve", json=slow)).json()["job_id"]
        second = (await client.post("/solve", json={"preset": "easy"})).json()["job_id"]
        response = await client.post(f"/jobs/{second}/cancel")
        assert response.json()["status"] == "cancelled" and response.json()["started_at"] is None
        await client.post(f"/jobs/{first}/cancel")


@both_backends
async def test_delete_removes_the_job_and_its_rows(client, db_rows):
    job = await wait_for_job(client, (await client.post("/solve", json={"preset": "medium"})).json()["job_id"])
    assert (await client.delete(f"/jobs/{job['id']}")).status_code == 204
    assert (await client.get(f"/jobs/{job['id']}")).status_code == 404
    for table in ("jobs", "iterations", "planner_calls"):
        column = "id" if table == "jobs" else "job_id"
        assert db_rows(f"select count(*) from {table} where {column} = :id", id=job["id"]) == [(0,)]


@both_backends
async def test_delete_a_running_job(client):
    slow = {"preset": "very-hard", "config": {"max_iterations": 50, "noise": 1.0, "repair": "none"}}
    job_id = (await client.post("/solve", json=slow)).json()["job_id"]
    assert (await client.delete(f"/jobs/{job_id}")).status_code == 204
    assert (await client.get(f"/jobs/{job_id}")).status_code == 404


@both_backends
async def test_events_replay_the_past_and_the_end(client):
    job = await wait_for_job(client, (await client.post("/solve", json={"preset": "hard", "seed": 1})).json()["job_id"])
    async with client.stream("GET", f"/jobs/{job['id']}/events") as stream:
        assert stream.headers["content-type"].startswith("text/event-stream")
        text = (await stream.aread()).decode()
    events = [line.split(": ", 1)[1] for line in text.splitlines() if line.startswith("event: ")]
    assert events == ["iteration"] * job["summary"]["iterations"] + ["end"]
    async with client.stream("GET", f"/jobs/{job['id']}/events", headers={"Last-Event-ID": "1"}) as stream:
        text = (await stream.aread()).decode()
    assert text.count("event: iteration") == job["summary"]["iterations"] - 1


async def test_an_idle_stream_gets_keep_alive_comments(make_client, monkeypatch):
    monkeypatch.setattr("fastapi.routing._PING_INTERVAL", 0.2)
    slow = {"preset": "very-hard", "config": {"max_iterations": 50, "noise": 1.0, "repair": "none"}}
    async with make_client(max_concurrent_jobs=1) as client:
        first = (await client.post("/solve", json=slow)).json()["job_id"]
        while (await client.get(f"/jobs/{first}")).json()["status"] != "running":
            await asyncio.sleep(0.05)
        waiting = (await client.post("/solve", json={"preset": "easy"})).json()["job_id"]
        stream = EventStream(client.app, f"/jobs/{waiting}/events")
        await stream.until(b": ping")  # the waiting job has nothing to say meanwhile, but the stream stays alive
        await client.post(f"/jobs/{waiting}/cancel")
        text = await stream.to_the_end()
        await client.post(f"/jobs/{first}/cancel")
    assert text.index(": ping") < text.index("event: end")
    assert "event: iteration" not in text


class EventStream:
    """A GET of the app read as it arrives (httpx's ASGI transport hands a response over only once it ends)."""

    def __init__(self, app, path: str):
        self.body = b""
        self._received = asyncio.Event()
        self._closed = asyncio.Event()
        self._request_sent = False
        scope = {
            "type": "http",
            "asgi": {"version": "3.0"},
            "http_version": "1.1",
            "method": "GET",
            "scheme": "http",
            "path": path,
            "raw_path": path.encode(),
            "query_string": b"",
            "root_path": "",
            "headers": [(b"host", b"testserver")],
            "server": ("testserver", 80),
            "client": ("127.0.0.1", 50000),
        }
        self._task = asyncio.create_task(app(scope, self._receive, self._send))

    async def _receive(self) -> dict:
        if not self._request_sent:
            self._request_sent = True
            return {"type": "http.request", "body": b"", "more_body": False}
        await self._closed.wait()
        return {"type": "http.disconnect"}

    async def _send(self, message: dict) -> None:
        if message["type"] == "http.response.body":
            self.body += message.get("body", b"")
            self._received.set()

    async def until(self, marker: bytes, timeout: float = 60.0) -> None:
        async with asyncio.timeout(timeout):
            while marker not in self.body:
                self._received.clear()
                await self._received.wait()

    async def to_the_end(self, timeout: float = 60.0) -> str:
        try:
            async with asyncio.timeout(timeout):
                await self._task
        finally:
            self._closed.set()
        return self.body.decode()


@both_backends
async def test_events_follow_a_running_job(client):
    body = {"preset": "very-hard", "config": {"max_iterations": 6, "noise": 1.0, "repair": "none"}}
    job_id = (await client.post("/solve", json=body)).json()["job_id"]
    seen = []
    async with client.stream("GET", f"/jobs/{job_id}/events") as stream:
        async for line in stream.aiter_lines():
            if line.startswith("id: "):
                seen.append(line[4:])
    assert seen == [str(k) for k in range(1, 7)] + ["end"]


async def test_analyze_with_an_instance(client):
    plans = {"r0": ["move-E"] * 4, "r1": ["move-W"] * 4}
    response = await client.post("/analyze", json={"plans": plans, "instance": INSTANCE, "params": {"seed": 1}})
    assert response.status_code == 200
    result = response.json()
    assert list(result)[:2] == ["cc", "cp_rank"]
    assert result["params"]["seed"] == 1
    assert result["conflicts"] and result["padded"] == {"r0": 8, "r1": 8}
    assert result["detector"] is not None


async def test_analyze_plans_alone_matches_the_core(client):
    from app.core.tensor.analysis import analyze

    plans = [["move-E", "move-E", "wait"], ["move-W", "wait", "move-N"]]
    result = (await client.post("/analyze", json={"plans": plans})).json()
    assert result == analyze(plans, cp_factors=False).model_dump(mode="json")
    assert result["conflicts"] is None and result["cp"] is None
    # the CP factors (agents x R*) on request, as the jobs API gives its full detail
    full = (await client.post("/analyze", params={"detail": "full"}, json={"plans": plans})).json()
    assert full == analyze(plans).model_dump(mode="json")
    assert len(full["cp"]["U"]) == 2 and len(full["cp"]["weights"]) == full["cp_rank"]
    bad = await client.post("/analyze", params={"detail": "all"}, json={"plans": plans})
    assert bad.status_code == 422 and bad.json()["detail"][0]["loc"] == ["query", "detail"]


@pytest.mark.parametrize(
    ("body", "loc"),
    [
        ({"plans": {"r0": ["jump"]}}, ["body", "plans", "r0", 0]),
        ({"plans": {"r0": ["wait"], "zz": ["wait"]}, "instance": INSTANCE}, ["body", "plans", "zz"]),
        ({"plans": {"r0": ["wait"] * 13, "r1": []}, "instance": INSTANCE}, ["body", "plans", "r0"]),
        ({"plans": [["wait"]], "instance": {"grid": {}}}, ["body", "instance", "grid", "width"]),
        ({"plans": {}}, ["body", "plans"]),
        ({"plans": [["wait"]], "params": {"gamma": 2}}, ["body", "params", "gamma"]),
        ({"plans": [["wait"]], "params": {"seed": -3}}, ["body", "params", "seed"]),
        ({"plans": [["wait"]], "params": {"rank_time_limit": 0}}, ["body", "params", "rank_time_limit"]),
        ({"plans": [["wait"]], "params": {"rank_time_limit": 601}}, ["body", "params", "rank_time_limit"]),
        ({"plans": "nope"}, ["body", "plans"]),
        ({"plans": {"r0": [1]}}, ["body", "plans", "r0", 0]),
        ({"plans": {"r0": ["wait", ["move-N"]]}}, ["body", "plans", "r0", 1]),  # unhashable steps
        ({"plans": [[{"action": "wait"}]]}, ["body", "plans", 0, 0]),
        ({"plans": [["wait"]], "params": {"tucker_ranks": [9, 9, 9]}}, ["body", "params"]),
    ],
)
async def test_bad_analyze_bodies_are_422(client, body, loc):
    response = await client.post("/analyze", json=body)
    assert response.status_code == 422
    assert error_locs(response) == [loc]


async def test_presets(client):
    presets = (await client.get("/presets")).json()
    assert [p["name"] for p in presets] == ["easy", "medium", "hard", "very-hard", "complex"]
    instance = (await client.get("/presets/very-hard", params={"seed": 2})).json()
    assert instance["name"] == "very-hard-seed2" and len(instance["agents"]) == 5
    assert instance == (await client.get("/presets/very-hard?seed=2")).json()
    missing = await client.get("/presets/impossible")
    assert missing.status_code == 404 and error_locs(missing) == [["path", "name"]]
    assert error_locs(await client.get("/presets/easy?seed=-1")) == [["query", "seed"]]


def movingai_files(name: str = "empty-8-8") -> dict:
    return {
        "map": ("m.map", (MOVINGAI_DIR / f"{name}.map").read_bytes()),
        "scen": ("m.scen", (MOVINGAI_DIR / f"{name}-random-1.scen").read_bytes()),
    }


async def test_movingai_import(client):
    response = await client.post("/instances/movingai", files=movingai_files(), data={"agents": "3"})
    assert response.status_code == 200, response.text
    instance = response.json()
    assert instance["grid"]["width"] == 8 and len(instance["agents"]) == 3
    assert instance["name"] == "m-k3"  # named after the scenario file, as tensor-coord import-movingai names it
    solve = await client.post("/solve", json={"instance": instance, "config": {"max_iterations": 2}})
    assert solve.status_code == 202
    await wait_for_job(client, solve.json()["job_id"])


async def test_movingai_import_adds_pickups(client):
    data = {"agents": "4", "pickups": "2", "seed": "3"}
    response = await client.post("/instances/movingai", files=movingai_files("random-32-32-20"), data=data)
    assert response.status_code == 200, response.text
    instance = response.json()
    assert instance["name"] == "m-k4-p2s3" and all(len(a["pickups"]) == 2 for a in instance["agents"])
    for bad in ({"pickups": "33"}, {"pickups": "-1"}, {"seed": "-1"}):
        response = await client.post("/instances/movingai", files=movingai_files(), data={"agents": "4", **bad})
        assert response.status_code == 422 and error_locs(response)[0] == ["body", *bad], response.text


async def test_bad_movingai_imports_are_422(client):
    files = movingai_files()
    cases = [
        ({"map": files["map"]}, {"agents": "3"}, ["body", "scen"]),
        (files, {}, ["body", "agents"]),
        (files, {"agents": "0"}, ["body", "agents"]),
        (files, {"agents": "100000"}, ["body", "agents"]),
        (files, {"agents": "3", "horizon": "x"}, ["body", "horizon"]),
        ({**files, "map": ("m.map", b"\xff\xfe garbage")}, {"agents": "3"}, ["body", "map"]),
        ({**files, "map": ("m.map", b"type octile\nheight 2\n")}, {"agents": "3"}, ["body", "map"]),
        (
            {**files, "scen": ("m.scen", b"version 1\n0\tm\t8\t8\t1\t1\t5\t5\t8\n0\tm\t8\t8\t1\t1\t6\t6\t9\n")},
            {"agents": "2"},
            ["body", "scen"],
        ),  # one start twice: was ["body", "agents", 1, "start"]
    ]
    for upload, data, loc in cases:
        response = await client.post("/instances/movingai", files=upload, data=data)
        assert response.status_code == 422, (loc, response.text)
        assert error_locs(response)[0][:2] == loc, response.json()


async def test_the_size_limits_are_settings(make_client):
    """Beyond TENSORCOORD_MAX_AGENTS, _MAX_GRID_CELLS and _MAX_AGENT_STEPS, a 422 that names the limit."""
    instance = {
        "grid": {"width": 8, "height": 8},
        "horizon": 10,
        "agents": [{"id": f"a{i}", "start": [i, 0], "goal": [i, 7]} for i in range(3)],
    }
    async with make_client(max_agents=2, max_grid_cells=60, max_agent_steps=20) as client:
        solve = await client.post("/solve", json={"instance": instance})
        assert solve.status_code == 422 and "8x8 is 64 cells, above the limit of 60 cells" in solve.text
        analyze = await client.post("/analyze", json={"plans": {f"a{i}": ["wait"] for i in range(3)}})
        assert analyze.status_code == 422 and "3 agents is above the limit of 2" in analyze.text
        data = {"agents": "2", "horizon": "10"}
        imported = await client.post("/instances/movingai", files=movingai_files(), data=data)
        assert imported.status_code == 422 and "above the limit of 60 cells" in imported.text
        imported = await client.post("/instances/movingai", files=movingai_files(), data={"agents": "3"})
        assert imported.status_code == 422 and "from 1 to the limit 2" in imported.text
    async with make_client(max_agent_steps=20) as client:
        solve = await client.post("/solve", json={"instance": instance})
        assert solve.status_code == 422 and error_locs(solve)[0] == ["body", "instance", "horizon"]
        assert "10 steps for 3 agents is above the limit of 20 agent-steps" in solve.text
        imported = await client.post("/instances/movingai", files=movingai_files(), data={"agents": "3"})
        assert imported.status_code == 200 and imported.json()["horizon"] == 20 // 3  # the derived T, capped
    async with make_client() as client:  # the defaults take them
        assert (await client.post("/solve", json={"instance": instance})).status_code == 202


async def test_every_error_has_the_one_shape(client):
    responses = [
        await client.get("/nowhere"),
        await client.put("/solve", json={}),
        await client.get("/jobs/x"),
        await client.post("/solve", json={}),
    ]
    assert [r.status_code for r in responses] == [404, 405, 404, 422]
    for response in responses:
        assert set(response.json()) == {"detail"}
        for item in response.json()["detail"]:
            assert set(item) == {"loc", "msg", "type"}


async def test_analyze_in_a_worker_process(make_client):
    async with make_client(analysis_workers=1) as client:
        plans = {"r0": ["move-E"] * 4, "r1": ["move-W"] * 4}
        response = await client.post("/analyze", json={"plans": plans, "instance": INSTANCE})
        assert response.status_code == 200 and response.json()["conflicts"]
        bad = await client.post("/analyze", json={"plans": {"r0": ["jump"]}})
        assert bad.status_code == 422 and error_locs(bad) == [["body", "plans", "r0", 0]]


async def test_health_is_503_when_the_database_does_not_answer(client, database_path):
    engine = client.app.state.services.repository.engine
    engine.dispose()
    database_path.unlink()
    while True:  # a directory where the database file was: no connection can open it
        try:
            database_path.mkdir()
            break
        except FileExistsError:  # a background task reconnected in between and made a new file
            database_path.unlink()
    engine.dispose()
    response = await client.get("/health")
    assert response.status_code == 503
    assert response.json()["status"] == "unavailable" and response.json()["database"] != "ok"


async def test_health_is_503_when_the_database_is_gone(postgres, postgres_url):
    from conftest import app_client

    from app.service import Settings

    # no worker: a procrastinate worker whose database is gone waits out its pool's 30 s timeout to stop
    async with app_client(Settings(database_url=postgres_url, analysis_workers=0), with_worker=False) as client:
        assert (await client.get("/health")).status_code == 200
        postgres.drop_database(postgres_url.rsplit("/", 1)[1])
        response = await client.get("/health")
        assert response.status_code == 503
        assert response.json()["database"] != "ok" and response.json()["status"] == "unavailable"
        jobs = await client.get("/jobs")
        assert jobs.status_code == 503 and jobs.json()["detail"][0]["type"] == "unavailable"
