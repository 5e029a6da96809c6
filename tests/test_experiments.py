"""POST /experiments: a grid of jobs through the service, its table per cell and its CSV."""

from __future__ import annotations

import asyncio
import csv
import io

from conftest import both_backends, wait_for_job
from test_api import error_locs


async def finished(client, experiment_id: str) -> dict:
    for _ in range(600):
        document = (await client.get(f"/experiments/{experiment_id}")).json()
        if document["progress"]["finished"] == document["progress"]["jobs"]:
            return document
        await asyncio.sleep(0.1)
    raise AssertionError("the experiment did not finish")


async def test_a_grid_is_one_job_per_combination_and_a_table_per_cell(client):
    body = {"presets": ["easy"], "seeds": [0, 1], "methods": ["tensor_coord", "independent"], "config": {"noise": 0.3}}
    accepted = await client.post("/experiments", json=body)
    assert accepted.status_code == 202, accepted.text
    started = accepted.json()
    assert accepted.headers["location"] == f"/experiments/{started['id']}" and started["progress"]["jobs"] == 4
    document = await finished(client, started["id"])
    jobs = [await wait_for_job(client, job_id) for job_id in document["job_ids"]]
    assert sorted((j["config"]["method"], j["config"]["seed"]) for j in jobs) == [
        ("independent", 0),
        ("independent", 1),
        ("tensor_coord", 0),
        ("tensor_coord", 1),
    ]
    assert all(j["config"]["repair"] == "none" and j["config"]["noise"] == 0.3 for j in jobs)
    cells = {c["method"]: c for c in document["cells"]}
    assert set(cells) == {"tensor_coord", "independent"}
    for method, c in cells.items():
        mine = [j for j in jobs if j["config"]["method"] == method]
        assert (c["problem"], c["profile"], c["jobs"], c["finished"]) == ("easy", None, 2, 2)
        assert c["success_rate"] == sum(j["summary"]["success"] for j in mine) / 2
        assert c["mean_iterations"] == sum(j["summary"]["iterations"] for j in mine) / 2
        first = [(await client.get(f"/jobs/{j['id']}/iterations")).json()["data"][0]["n_conflicts"] for j in mine]
        assert c["conflicts_per_iteration"][0] == sum(first) / 2
        assert c["cost_usd"] is None and c["wall_seconds"] is not None
    assert len(cells["independent"]["conflicts_per_iteration"]) == 1
    table = (await client.get(f"/experiments/{started['id']}.csv")).text
    rows = list(csv.DictReader(io.StringIO(table)))
    assert len(rows) == 4 and {r["job_id"] for r in rows} == set(document["job_ids"])
    assert all(r["status"] == "succeeded" and r["problem"] == "easy" for r in rows)
    page = await client.get(document["links"]["dashboard"])
    assert page.status_code == 200 and "/static/js/experiment.js" in page.text
    assert (await client.get("/static/js/experiment.js")).status_code == 200


async def test_bad_grids_are_422_naming_the_field(client):
    both = await client.post("/experiments", json={"presets": ["easy"], "instances": [{}]})
    assert both.status_code == 422 and error_locs(both) == [["body"]]
    seeded = await client.post("/experiments", json={"presets": ["easy"], "config": {"seed": 3}})
    assert seeded.status_code == 422 and "config.seed" in seeded.json()["detail"][0]["msg"]
    unknown = await client.post("/experiments", json={"presets": ["easy"], "profiles": ["nope"]})
    assert unknown.status_code == 422 and error_locs(unknown) == [["body", "config", "llm", "profile"]]
    preset = await client.post("/experiments", json={"presets": ["gigantic"]})
    assert preset.status_code == 422
    assert (await client.get("/experiments/ab12")).status_code == 404
    assert (await client.get("/experiments/ab12.csv")).status_code == 404


@both_backends
async def test_an_idempotency_key_gives_a_repeated_post_the_same_experiment(client):
    body = {"presets": ["easy"], "seeds": [0, 1], "methods": ["independent"]}
    headers = {"Idempotency-Key": "grid-7"}
    first = await client.post("/experiments", json=body, headers=headers)
    again = await client.post("/experiments", json={**body, "config": {}}, headers=headers)  # the same body
    assert first.status_code == 202 and again.status_code == 200, again.text
    assert again.json()["id"] == first.json()["id"] and again.headers["location"] == first.headers["location"]
    assert again.json()["job_ids"] == first.json()["job_ids"]
    other = await client.post("/experiments", json={**body, "seeds": [2]}, headers=headers)
    assert other.status_code == 409 and error_locs(other) == [["header", "Idempotency-Key"]]
    unkeyed = await client.post("/experiments", json=body)
    assert unkeyed.status_code == 202 and unkeyed.json()["id"] != first.json()["id"]
    await finished(client, first.json()["id"])
    await finished(client, unkeyed.json()["id"])
    assert (await client.get("/jobs")).json()["count"] == 2 + 2


async def test_an_experiment_the_queue_did_not_take_whole_is_not_kept(client, monkeypatch):
    runner = client.app.state.services.runner
    submit, taken = runner.submit, []

    async def breaks_after_one(job_id: str) -> None:
        if taken:
            raise ConnectionError("the queue went away")
        taken.append(job_id)
        await submit(job_id)

    body = {"presets": ["easy"], "seeds": [0, 1, 2], "methods": ["independent"]}
    headers = {"Idempotency-Key": "grid-8"}
    monkeypatch.setattr(runner, "submit", breaks_after_one)
    refused = await client.post("/experiments", json=body, headers=headers)
    assert refused.status_code == 503
    monkeypatch.setattr(runner, "submit", submit)
    retried = await client.post("/experiments", json=body, headers=headers)
    assert retried.status_code == 202, retried.text  # made anew: nothing of the first one was kept
    document = await finished(client, retried.json()["id"])
    assert {j["id"] for j in (await client.get("/jobs")).json()["data"]} == set(document["job_ids"])
