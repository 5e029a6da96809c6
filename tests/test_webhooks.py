"""Webhooks: a signed POST of the job summary when a job ends, retried with backoff, recorded, surviving a
restart, never sent twice by two dispatchers, and never to loopback/private/link-local addresses unless
allowed."""

from __future__ import annotations

import asyncio
import json
import sqlite3
import time
from datetime import timedelta
from itertools import pairwise

import pytest
from conftest import LiveServer, both_backends, sqlite_url, wait_for_job
from webhook_receiver import WebhookReceiver

from app.client import Client
from app.core.domain import DomainError
from app.service.db import make_engine, upgrade_database
from app.service.models import Job, JobStatus
from app.service.repository import Repository
from app.service.webhooks import (
    SIGNATURE_HEADER,
    WebhookDispatcher,
    check_callback_url,
    refused_target,
    retry_delay,
    verify_signature,
)

SECRET = "whsec-test-0123456789"
FAST = {"webhook_allow_private": True, "webhook_retry_delay": 0.2, "webhook_poll_interval": 0.05}


@both_backends
async def test_signed_summary_retried_until_the_receiver_accepts(make_client):
    with WebhookReceiver([500, 503]) as receiver:
        async with make_client(**FAST) as client:
            body = {"preset": "easy", "callback_url": receiver.url, "callback_secret": SECRET}
            job_id = (await client.post("/solve", json=body)).json()["job_id"]
            job = await wait_for_job(client, job_id)
            received = await asyncio.to_thread(receiver.wait_for, 3)
            deliveries = await _settled_deliveries(client, job_id, 3)
            listed = (await client.get("/jobs")).json()["data"][0]

    assert job["status"] == "succeeded" and job["callback_url"] == receiver.url
    assert "callback_secret" not in job
    for request in received:
        assert verify_signature(SECRET, request.headers[SIGNATURE_HEADER.lower()], request.body)
        assert not verify_signature("another-secret", request.headers[SIGNATURE_HEADER.lower()], request.body)
        assert request.headers["x-tensorcoord-event"] == "job.succeeded"
    assert len({r.body for r in received}) == 1, "every attempt sends the same body"
    summary = json.loads(received[0].body)
    assert summary == listed and summary["status"] == "succeeded" and summary["summary"]["converged"] is True
    assert [(d["attempt"], d["status"], d["response_status"]) for d in deliveries] == [
        (1, "failed", 500),
        (2, "failed", 503),
        (3, "delivered", 200),
    ]
    gaps = [_parse(after["scheduled_at"]) - _parse(before["attempted_at"]) for before, after in pairwise(deliveries)]
    assert gaps == [timedelta(seconds=0.2), timedelta(seconds=0.6)]  # the retry delay, then 3 times it (the default)


@both_backends
async def test_failed_and_cancelled_jobs_send_their_end_too(make_client, monkeypatch):
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)  # the openai planner cannot start: the job fails
    monkeypatch.delenv("OPENAI_BASE_URL", raising=False)
    with WebhookReceiver() as receiver:
        async with make_client(**FAST) as client:
            bad_llm = {"planner": "openai", "llm": {"model": "m"}}
            failing = {"preset": "easy", "config": bad_llm, "callback_url": receiver.url}
            long = {
                "preset": "very-hard",
                "config": {"max_iterations": 30, "noise": 1.0, "repair": "none"},
                "callback_url": receiver.url,
            }
            failed_id = (await client.post("/solve", json=failing)).json()["job_id"]
            await wait_for_job(client, failed_id)
            cancelled_id = (await client.post("/solve", json=long)).json()["job_id"]
            await client.post(f"/jobs/{cancelled_id}/cancel")
            received = await asyncio.to_thread(receiver.wait_for, 2)
    events = {json.loads(r.body)["id"]: r.headers["x-tensorcoord-event"] for r in received}
    assert events == {failed_id: "job.failed", cancelled_id: "job.cancelled"}
    assert SIGNATURE_HEADER.lower() not in received[0].headers, "no secret, no signature"


@pytest.mark.parametrize(
    "url",
    [
        "http://127.0.0.1:9000/hook",
        "http://localhost/hook",
        "http://10.1.2.3/hook",
        "http://192.168.0.7/hook",
        "http://169.254.169.254/latest/meta-data",
        "http://[::1]/hook",
        "http://[::ffff:127.0.0.1]/hook",
        "http://0.0.0.0/hook",
        "http://no-such-host.invalid/hook",
    ],
)
async def test_refused_callback_targets_are_a_422_at_callback_url(client, url):
    response = await client.post("/solve", json={"preset": "easy", "callback_url": url})
    assert response.status_code == 422
    assert response.json()["detail"][0]["loc"] == ["body", "callback_url"]
    assert (await client.get("/jobs")).json()["count"] == 0


METADATA_TARGETS = [
    "http://169.254.169.254/latest/meta-data",
    "http://169.254.0.1:8080/hook",
    "http://[fd00:ec2::254]/latest/meta-data",
    "http://[::ffff:169.254.169.254]/latest/meta-data",
    "http://[fe80::1]/hook",
]


@pytest.mark.parametrize("url", METADATA_TARGETS)
async def test_link_local_and_metadata_targets_are_refused_even_when_private_ones_are_allowed(make_settings, url):
    settings = make_settings(webhook_allow_private=True)
    assert "TENSORCOORD_WEBHOOK_ALLOWED_HOSTS" in await refused_target(url, settings)
    with pytest.raises(DomainError) as refused:
        await check_callback_url(url, settings)
    assert refused.value.field == "callback_url"
    assert await refused_target("http://10.1.2.3/hook", settings) is None  # private: allowed
    assert await refused_target("http://127.0.0.1:9000/hook", settings) is None


async def test_a_listed_host_is_allowed_whatever_it_resolves_to(make_settings):
    listed = make_settings(webhook_allowed_hosts="169.254.169.254, [FD00:EC2::254],localhost")
    assert listed.webhook_allowed_hosts == ["169.254.169.254", "fd00:ec2::254", "localhost"]
    for url in ("http://169.254.169.254/latest", "http://[fd00:ec2::254]/latest", "http://localhost:9/hook"):
        assert await refused_target(url, listed) is None
        await check_callback_url(url, listed)
    assert await refused_target("http://169.254.169.1/latest", listed) is not None  # only the listed host
    assert await refused_target("http://localhost:9/hook", make_settings()) is not None


async def test_malformed_callback_fields_are_422(client):
    for body, field in (
        ({"callback_url": "ftp://example.com/x"}, "callback_url"),
        ({"callback_url": "https://example.com/x", "callback_secret": "short"}, "callback_secret"),
    ):
        response = await client.post("/solve", json={"preset": "easy", **body})
        assert response.status_code == 422
        assert field in response.json()["detail"][0]["loc"]
    response = await client.post("/solve", json={"preset": "easy", "callback_secret": SECRET})
    assert response.status_code == 422 and "callback_url" in response.json()["detail"][0]["msg"]


def test_the_default_schedule_is_at_least_five_attempts_over_ten_minutes(make_settings):
    settings = make_settings()
    delays = [retry_delay(k, settings) for k in range(1, settings.webhook_max_attempts + 1)]
    assert delays[-1] is None and settings.webhook_max_attempts >= 5
    assert sum(delays[:-1]) >= 600


def test_a_restart_between_two_attempts_loses_nothing(database_path):
    env = {
        "TENSORCOORD_WEBHOOK_ALLOW_PRIVATE": "true",
        "TENSORCOORD_WEBHOOK_RETRY_DELAY": "3",
        "TENSORCOORD_WEBHOOK_POLL_INTERVAL": "0.1",
    }
    with WebhookReceiver([500]) as receiver:
        server = LiveServer(database_path, env=env).start()
        client = Client(server.base_url, max_retries=30, backoff=0.1, max_backoff=1.0)
        try:
            job = client.solve(preset="easy", callback_url=receiver.url, callback_secret=SECRET)
            deadline = time.monotonic() + 60
            while _rows(database_path, "select status from webhook_deliveries") != [("failed",), ("pending",)]:
                assert time.monotonic() < deadline, "the first attempt was not recorded"
                time.sleep(0.02)
            server.kill()
            assert len(receiver.received) == 1, "the kill came too late to test anything"
            killed_at = time.time()
            server.start()
            received = receiver.wait_for(2)
            deliveries = job.deliveries()
        finally:
            client.close()
            server.stop()
    assert received[1].at > killed_at
    assert verify_signature(SECRET, received[1].headers[SIGNATURE_HEADER.lower()], received[1].body)
    assert [(d.attempt, d.status.value) for d in deliveries.data] == [(1, "failed"), (2, "delivered")]


async def test_two_dispatchers_on_one_database_send_each_delivery_once(database_path, make_settings):
    url = upgrade_database(sqlite_url(database_path))
    settings = make_settings(webhook_allow_private=True)
    engines = [make_engine(url), make_engine(url)]
    repositories = [Repository(engine) for engine in engines]
    with WebhookReceiver() as receiver:
        for k in range(30):
            job = Job(
                id=f"job{k:02d}",
                source="preset",
                preset="easy",
                instance_name="easy",
                n_agents=1,
                max_iterations=1,
                instance={},
                config={},
                callback_url=receiver.url,
            )
            repositories[0].add_job(job)
            repositories[0].finish(job.id, JobStatus.failed, "for the test")
        dispatchers = [WebhookDispatcher(repository, settings) for repository in repositories]
        for dispatcher in dispatchers:
            dispatcher.start()
        try:
            received = await asyncio.to_thread(receiver.wait_for, 30)
            await _all_delivered(database_path, 30)  # then none can be claimed, so sent, again
        finally:
            for dispatcher in dispatchers:
                await dispatcher.stop()
            for engine in engines:
                engine.dispose()
    ids = [r.headers["x-tensorcoord-delivery"] for r in receiver.received]
    assert len(ids) == 30 and len(set(ids)) == 30 and len(received) == 30
    assert _rows(database_path, "select count(*) from webhook_deliveries where status = 'delivered'") == [(30,)]


async def _settled_deliveries(client, job_id: str, count: int) -> list[dict]:
    deadline = time.monotonic() + 30
    while True:
        data = (await client.get(f"/jobs/{job_id}/deliveries")).json()["data"]
        if len(data) == count and all(d["status"] != "pending" for d in data):
            return data
        assert time.monotonic() < deadline, data
        await asyncio.sleep(0.05)


async def _all_delivered(database_path, count: int) -> None:
    deadline = time.monotonic() + 30
    query = "select count(*) from webhook_deliveries where status = 'delivered'"
    while _rows(database_path, query) != [(count,)]:
        assert time.monotonic() < deadline, _rows(database_path, "select id, status from webhook_deliveries")
        await asyncio.sleep(0.02)


def _parse(value: str):
    from datetime import datetime

    return datetime.fromisoformat(value)


def _rows(database_path, query: str):
    with sqlite3.connect(database_path) as db:
        return db.execute(query).fetchall()
