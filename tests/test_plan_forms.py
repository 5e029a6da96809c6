"""Plans at scale: the run-length form (docs/domain.md), lacam3's solution text, GET /jobs/{id}/plans in every
form, and GET /jobs/{id} and `solve --json` giving run-length strings above the size setting."""

from __future__ import annotations

import io
import json
from contextlib import redirect_stdout

import pytest
from conftest import thousand_agent_crowd, wait_for_job

from app.api_models import JobPublic, result_document
from app.client import AsyncClient
from app.core.domain import ACTIONS, DomainError, parse_instance
from app.core.lacam_result import lacam_result
from app.core.loop import refine
from app.core.models import SolveConfig, SolveResult
from app.core.plan_text import decode_plans, decode_runs, encode_runs
from app.core.simulate import simulate


def test_run_length_form_round_trips_every_action():
    actions = ["move-E"] * 3 + ["move-N", "wait", "wait", "pick-up", "move-W", "put-down", "move-S"]
    assert encode_runs(actions) == "3E1N2H1P1W1D1S"
    assert decode_runs("3E1N2H1P1W1D1S") == actions and decode_runs("3EN2HPWDS") == actions
    assert encode_runs([]) == "" and decode_runs("") == []
    assert decode_runs(encode_runs(list(ACTIONS) * 2)) == list(ACTIONS) * 2
    assert decode_runs("12H") == ["wait"] * 12


@pytest.mark.parametrize("text", ["3X", "E3", "0E", "3e", "3E 2N"])
def test_a_bad_run_length_plan_names_the_agent_and_the_character(text):
    with pytest.raises(DomainError) as error:
        decode_plans({"r0": text})
    assert error.value.field == "plans.r0" and "character" in error.value.message


def test_lacam_solution_lists_every_agent_per_timestep_with_y_from_the_top():
    instance = parse_instance(
        {
            "name": "two",
            "grid": {"width": 4, "height": 3},
            "horizon": 3,
            "agents": [{"id": "r0", "start": [0, 0], "goal": [2, 0]}, {"id": "r1", "start": [3, 2], "goal": [3, 1]}],
        }
    )
    text = lacam_result(instance, {"r0": ["move-E", "move-E", "wait"], "r1": ["move-S", "wait", "wait"]})
    solution = text.split("solution=\n", 1)[1].splitlines()  # up to the makespan, as lacam3 writes it
    assert solution == ["0:(0,2),(3,0),", "1:(1,2),(3,1),", "2:(2,2),(3,1),"]


def test_the_compact_document_of_a_thousand_agents_is_a_fraction_of_the_action_lists():
    """A synthetic 1000-agent result (no solve): its compact --json form holds the same plans in run-length
    strings, without positions, and is several times smaller than the action-list form."""
    instance_json, plans = thousand_agent_crowd()
    instance = parse_instance(instance_json)
    analysis, _ = refine._evaluate(instance, plans, SolveConfig(), skip_cp="synthetic")
    result = SolveResult(
        instance=instance_json,
        config=SolveConfig(),
        final_plans=plans,
        converged=True,
        repaired=False,
        best_iteration=1,
        final_analysis=analysis,
        repair=None,
        iterations=[],
    )
    lists = json.dumps(result_document(result, "default"))
    compact = result_document(result, "default", compact=True)
    assert compact["plans_form"] == "rle" and compact["final_analysis"]["positions"] is None
    assert decode_plans(compact["final_plans"]) == plans
    assert [decode_runs(a) for a in compact["final_analysis"]["actions"]] == list(plans.values())
    assert len(json.dumps(compact)) * 5 < len(lists)


async def test_above_the_setting_a_job_gives_run_length_plans_and_every_form_on_request(make_client):
    async with make_client(compact_plans_above=1) as client:
        job_id = (await client.post("/solve", json={"preset": "medium"})).json()["job_id"]
        job = await wait_for_job(client, job_id)
        forms = {
            f: (await client.get(f"/jobs/{job_id}/plans", params={"format": f})).json()
            for f in ("actions", "rle", "paths")
        }
        page = (await client.get(f"/jobs/{job_id}/plans", params={"offset": 1, "limit": 1})).json()
        lacam = await client.get(f"/jobs/{job_id}/plans", params={"format": "lacam"})
        bad = await client.get(f"/jobs/{job_id}/plans", params={"format": "csv"})
        async with AsyncClient(str(client.base_url), transport=client._transport) as typed_client:
            typed = await typed_client.job(job_id)
            typed_page = await typed_client.plans(job_id, "rle", offset=0, limit=1)

    assert job["plans_form"] == "rle" and all(isinstance(p, str) for p in job["final_plans"].values())
    assert job["links"]["plans"] == f"/jobs/{job_id}/plans"
    actions = forms["actions"]["plans"]
    assert decode_plans(job["final_plans"]) == actions == typed.plans()
    assert forms["rle"]["plans"] == job["final_plans"]
    assert typed_page.format == "rle" and list(typed_page.plans.items()) == list(job["final_plans"].items())[:1]
    instance = parse_instance(job["instance"])
    positions = simulate(instance, actions).positions.tolist()
    assert list(forms["paths"]["plans"].values()) == positions
    ids = instance.agent_ids
    assert page == {"format": "actions", "plans": {ids[1]: actions[ids[1]]}, "count": len(ids), "offset": 1}
    # the preset's agents have pickups, which lacam3's format cannot carry (test_lacam_result has the text itself)
    assert lacam.status_code == 409 and "pickups" in lacam.text
    assert bad.status_code == 422 and "format" in bad.text


async def test_below_the_setting_the_plans_stay_action_lists(client):
    job_id = (await client.post("/solve", json={"preset": "easy"})).json()["job_id"]
    job = JobPublic.model_validate(await wait_for_job(client, job_id))
    assert job.plans_form == "actions" and job.plans() == job.final_plans


def test_solve_json_above_compact_above_writes_run_length_plans(monkeypatch):
    from app.cli import main

    documents = []
    for above in ("1", "100000"):
        out = io.StringIO()
        with redirect_stdout(out):
            assert main(["solve", "--preset", "hard", "--json", "--compact-above", above]) == 0
        documents.append(json.loads(out.getvalue()))
    document, lists = documents
    assert document["plans_form"] == "rle" and all(isinstance(p, str) for p in document["final_plans"].values())
    assert lists["plans_form"] == "actions" and decode_plans(document["final_plans"]) == lists["final_plans"]
    assert all(r["analysis"]["positions"] is None for r in document["iterations"])
    assert all(isinstance(a, str) for a in document["iterations"][0]["analysis"]["actions"])
    first, listed = document["iterations"][0]["analysis"], lists["iterations"][0]["analysis"]
    ids = listed["agent_ids"]
    assert listed["conflicts"], "the first iteration of hard has conflicts"
    assert first["conflicts"] == [
        [c["kind"][0], ids.index(c["agents"][0]), ids.index(c["agents"][1]), c["t"], *c["cell"]]
        for c in listed["conflicts"]
    ]
