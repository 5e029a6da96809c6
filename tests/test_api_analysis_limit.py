"""An analysis that runs past TENSORCOORD_ANALYSIS_TIMEOUT is refused with a 422 and its worker stopped;
the next analysis runs on a fresh worker. A rank search past its own time limit (`rank_time_limit`) is no
failure: the answer is the analysis with the best bound on R* found, flagged."""

import random

from conftest import thousand_agent_crowd

from app.core.domain import ACTIONS

# 100 agents of 60 random steps: seconds of rank search (its 10 s budget here), far past the 2 s limit below,
# which leaves a fresh worker's first small analysis room on a loaded machine
SLOW_PLANS = [[random.Random(i * 97 + t).choice(ACTIONS) for t in range(60)] for i in range(100)]


async def test_a_slow_analysis_is_refused_and_the_pool_recovers(make_client):
    async with make_client(analysis_workers=1, analysis_timeout=2.0) as client:
        slow = await client.post("/analyze", json={"plans": SLOW_PLANS})
        assert slow.status_code == 422
        detail = slow.json()["detail"][0]
        assert detail["loc"] == ["body", "plans"] and "TENSORCOORD_ANALYSIS_TIMEOUT" in detail["msg"]
        quick = await client.post("/analyze", json={"plans": {"a": ["move-E", "wait"], "b": ["move-N"]}})
        assert quick.status_code == 200 and quick.json()["cp_rank"] >= 2


async def test_a_thousand_agent_plan_past_its_rank_time_limit_gets_the_best_bound(make_client):
    instance, plans = thousand_agent_crowd()
    body = {"plans": plans, "instance": instance, "params": {"rank_time_limit": 1e-6, "tau": 0.5}}
    async with make_client(analysis_workers=1) as client:
        response = await client.post("/analyze", json=body)
    assert response.status_code == 200, response.text
    out = response.json()
    assert out["n_agents"] == 1000 and out["budget_exhausted"] is True and out["cp_rank_exact"] is False
    assert out["cp_rank"] > 1000 and out["relative_error"] <= 0.1 and out["cp"] is None
    assert f"R* <= {out['cp_rank']}" in out["cp_rank_message"]
    assert out["conflict_free"] is True and out["vertex_conflicts"] == 0
