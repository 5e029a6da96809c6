"""Idempotency-Key on POST /solve: the same key and body give the same job; another body is a 409."""

from __future__ import annotations

import asyncio

from conftest import both_backends, wait_for_job

BODY = {"preset": "easy", "seed": 4, "config": {"max_iterations": 2}}


@both_backends
async def test_the_same_key_and_body_give_the_same_job(client):
    headers = {"Idempotency-Key": "order-17"}
    first = await client.post("/solve", json=BODY, headers=headers)
    again = await client.post("/solve", json=BODY, headers=headers)
    assert first.status_code == 202 and again.status_code == 200
    assert again.json()["job_id"] == first.json()["job_id"]
    assert again.headers["location"] == first.headers["location"]
    await wait_for_job(client, first.json()["job_id"])
    after = await client.post("/solve", json=BODY, headers=headers)
    assert after.status_code == 200 and after.json()["status"] == "succeeded"
    assert (await client.get("/jobs")).json()["count"] == 1


async def test_defaults_written_out_are_the_same_body(client):
    headers = {"Idempotency-Key": "defaults"}
    first = await client.post("/solve", json={"preset": "easy"}, headers=headers)
    spelled = await client.post(
        "/solve", json={"preset": "easy", "seed": 0, "config": {"max_iterations": 5}}, headers=headers
    )
    assert spelled.status_code == 200 and spelled.json()["job_id"] == first.json()["job_id"]


async def test_the_same_key_with_another_body_is_409(client):
    headers = {"Idempotency-Key": "order-18"}
    assert (await client.post("/solve", json=BODY, headers=headers)).status_code == 202
    other = await client.post("/solve", json={**BODY, "seed": 5}, headers=headers)
    assert other.status_code == 409
    assert other.json()["detail"][0]["loc"] == ["header", "Idempotency-Key"]


async def test_without_a_key_every_post_is_a_new_job(client):
    ids = {(await client.post("/solve", json=BODY)).json()["job_id"] for _ in range(3)}
    assert len(ids) == 3


@both_backends
async def test_concurrent_requests_with_one_key_make_one_job(client):
    headers = {"Idempotency-Key": "burst"}
    responses = await asyncio.gather(*(client.post("/solve", json=BODY, headers=headers) for _ in range(8)))
    assert {r.json()["job_id"] for r in responses} == {responses[0].json()["job_id"]}
    assert sorted(r.status_code for r in responses).count(202) == 1


async def test_a_bad_key_is_422(client):
    response = await client.post("/solve", json=BODY, headers={"Idempotency-Key": "x" * 201})
    assert response.status_code == 422
    assert response.json()["detail"][0]["loc"] == ["header", "Idempotency-Key"]
