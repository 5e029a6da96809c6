"""An analysis that runs past TENSORCOORD_ANALYSIS_TIMEOUT is refused with a 422 and its worker stopped;
the next analysis runs on a fresh worker."""

import random

import pytest

from app.core.domain import ACTIONS

pytestmark = pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)  # analyses store nothing

SLOW_PLANS = [[random.Random(i * 97 + t).choice(ACTIONS) for t in range(40)] for i in range(50)]


async def test_a_slow_analysis_is_refused_and_the_pool_recovers(make_client):
    async with make_client(analysis_workers=1, analysis_timeout=0.5) as client:
        slow = await client.post("/analyze", json={"plans": SLOW_PLANS})
        assert slow.status_code == 422
        detail = slow.json()["detail"][0]
        assert detail["loc"] == ["body", "plans"] and "TENSORCOORD_ANALYSIS_TIMEOUT" in detail["msg"]
        quick = await client.post("/analyze", json={"plans": {"a": ["move-E", "wait"], "b": ["move-N"]}})
        assert quick.status_code == 200 and quick.json()["cp_rank"] >= 2
