"""lacam3's result.txt: plans exported in it, position paths and result files read back for analysis."""

import pytest

from app.cli import main
from app.core.domain import DomainError, parse_instance, parse_joint_plan, parse_lacam_result
from app.core.instances import MOVINGAI_DIR
from app.core.lacam_result import lacam_result
from app.core.simulate import simulate
from tests.conftest import wait_for_job

# 3 wide, 2 high; MovingAI rows from the top: row 0 is our y = 1
TINY = {
    "name": "tiny",
    "grid": {"width": 3, "height": 2, "obstacles": [[1, 1]]},
    "horizon": 4,
    "agents": [{"id": "a", "start": [0, 0], "goal": [2, 0]}, {"id": "b", "start": [0, 1], "goal": [0, 0]}],
}
TINY_PLANS = {"a": ["move-E", "move-E"], "b": ["wait", "move-S"]}


def test_the_result_file_is_lacam3s_format_in_movingai_coordinates():
    text = lacam_result(parse_instance(TINY), TINY_PLANS, comp_time_ms=12.4, seed=3)
    assert text == (
        "agents=2\nmap_file=tiny\nsolver=tensor-coord\nsolved=1\nsoc=4\nsoc_lb=3\nmakespan=2\nmakespan_lb=2\n"
        "sum_of_loss=4\nsum_of_loss_lb=3\ncomp_time=12\nseed=3\n"
        "starts=(0,1),(0,0),\ngoals=(2,1),(0,1),\nsolution=\n"
        "0:(0,1),(0,0),\n1:(1,1),(0,0),\n2:(2,1),(0,1),\n"
    )


def test_an_unsolved_plan_is_written_to_its_horizon_with_solved_0():
    text = lacam_result(parse_instance(TINY), {"a": ["move-E"], "b": ["wait"]})
    assert "solved=0" in text and text.rstrip().splitlines()[-1].startswith("4:")


def test_position_paths_are_read_in_movingai_coordinates():
    instance = parse_instance(TINY)
    paths = {"a": [[0, 1], [1, 1], [2, 1]], "b": [[0, 0], [0, 0], [0, 1]]}
    plan = parse_joint_plan(paths, instance)
    assert plan.as_dict() == {"a": ["move-E", "move-E", "wait", "wait"], "b": ["wait", "move-S", "wait", "wait"]}
    mixed = parse_joint_plan({"a": paths["a"], "b": TINY_PLANS["b"]}, instance)  # action lists too
    assert mixed.as_dict()["b"] == ["wait", "move-S", "wait", "wait"]
    assert parse_joint_plan([paths["a"], paths["b"]], instance).as_dict() == plan.as_dict()


def test_a_result_file_is_read_back_as_the_same_plans():
    instance = parse_instance(TINY)
    text = lacam_result(instance, TINY_PLANS)
    assert parse_lacam_result(text) == [[(0, 1), (1, 1), (2, 1)], [(0, 0), (0, 0), (0, 1)]]
    assert parse_joint_plan(text, instance) == parse_joint_plan(TINY_PLANS, instance)


@pytest.mark.parametrize(
    "plans, instance, message",
    [
        ({"a": [[0, 1]]}, None, "plans: position paths need the instance"),
        ({"a": [[1, 1], [2, 1]], "b": [[0, 0]]}, TINY, "plans.a[0]: [1, 1] is not the start of agent 'a', [0, 1]"),
        ({"a": [[0, 1], [2, 1]], "b": [[0, 0]]}, TINY, "plans.a[1]: [2, 1] is not next to [0, 1], the cell before"),
        ({"a": [[0, 1], [0, 5]], "b": [[0, 0]]}, TINY, "plans.a[1]: [0, 5] is outside the 3x2 grid"),
        ({"c": [[0, 1]], "a": [[0, 1]]}, TINY, "plans.c: 'c' is not an agent of the instance"),
        (
            {"a": [[0, 1]], "b": [[0, 0]]},
            {**TINY, "agents": [{**TINY["agents"][0], "pickups": [[1, 0]]}, TINY["agents"][1]]},
            "plans: position paths carry no pick-up or put-down, and agent 'a' has pickups: give action lists",
        ),
        ("agents=2\nsolved=0\n", TINY, "plans: no 'solution=' line"),
        ("agents=2\nsolution=\n0:(0,1),(0,0),\n2:(1,1),(0,0),\n", TINY, "plans: line 4: '2:(1,1),(0,0),' is not '1:"),
        ("agents=2\nsolution=\n0:(0,1),(0,0),\n1:(1,1),\n", TINY, "plans: line 4: 1 agents, the first step has 2"),
    ],
)
def test_bad_paths_are_named(plans, instance, message):
    with pytest.raises(DomainError) as info:
        parse_joint_plan(plans, parse_instance(instance) if instance else None)
    assert str(info.value).startswith(message), str(info.value)


def test_the_export_refuses_pickups():
    with_pickups = {**TINY, "agents": [{**TINY["agents"][0], "pickups": [[1, 0]]}, TINY["agents"][1]]}
    with pytest.raises(DomainError, match="lacam3's format has no pickups, and agent 'a' has some"):
        lacam_result(parse_instance(with_pickups), {"a": ["wait"], "b": ["wait"]})


def test_cli_solve_exports_and_analyze_reads_the_result_file(tmp_path, capsys):
    files = (str(MOVINGAI_DIR / "random-32-32-20.map"), str(MOVINGAI_DIR / "random-32-32-20-random-1.scen"))
    assert main(["import-movingai", *files, "--agents", "30"]) == 0
    instance_file = tmp_path / "instance.json"
    instance_file.write_text(capsys.readouterr().out)
    result = tmp_path / "result.txt"
    assert main(["solve", str(instance_file), "--iterations", "2", "--export-lacam", str(result)]) == 0
    capsys.readouterr()
    text = result.read_text()
    assert text.startswith("agents=30\n") and "\nsolution=\n0:" in text
    assert main(["analyze", str(result), "--instance", str(instance_file), "--json"]) == 0
    analysis = __import__("json").loads(capsys.readouterr().out)
    assert analysis["n_agents"] == 30 and analysis["conflicts"] == [] and analysis["success"]["joint"]
    assert main(["analyze", str(result)]) == 2
    assert "a lacam3 result file needs --instance" in capsys.readouterr().err


async def test_api_exports_the_final_plans_and_analyzes_paths(client):
    instance = parse_instance(TINY).to_json()
    job = (await client.post("/solve", json={"instance": instance, "config": {"max_iterations": 1}})).json()
    await wait_for_job(client, job["job_id"])
    response = await client.get(f"/jobs/{job['job_id']}/plans", params={"format": "lacam"})
    assert response.status_code == 200 and response.headers["content-type"].startswith("text/plain")
    paths = parse_lacam_result(response.text)
    assert simulate(parse_instance(instance), parse_joint_plan(response.text, parse_instance(instance))).success
    analyzed = await client.post(
        "/analyze", json={"plans": [[list(c) for c in p] for p in paths], "instance": instance}
    )
    assert analyzed.status_code == 200 and analyzed.json()["success"]["joint"]
    as_text = await client.post("/analyze", json={"plans": response.text, "instance": instance})
    assert as_text.status_code == 200 and as_text.json()["success"]["joint"]
    refused = await client.post("/analyze", json={"plans": {"a": [[5, 5]], "b": [[0, 0]]}, "instance": instance})
    assert refused.status_code == 422 and refused.json()["detail"][0]["loc"] == ["body", "plans", "a", 0]
    missing = await client.get("/jobs/nope/plans", params={"format": "lacam"})
    assert missing.status_code == 404


def test_bench_movingai_takes_any_pair_and_runs_lacam3_alongside(tmp_path):
    pytest.importorskip("pymapf")
    import os
    import shutil
    import sys
    from pathlib import Path

    from app.experiments import run_movingai_bench

    map_file, scen_file = tmp_path / "mine.map", tmp_path / "mine-even-3.scen"  # any names
    shutil.copy(MOVINGAI_DIR / "empty-8-8.map", map_file)
    shutil.copy(MOVINGAI_DIR / "empty-8-8-random-1.scen", scen_file)
    binary = tmp_path / "lacam3"
    stand_in = Path(__file__).with_name("lacam3_stand_in.py")
    root = Path(__file__).resolve().parents[1]
    binary.write_text(f'#!/bin/sh\nPYTHONPATH={root} exec {sys.executable} {stand_in} "$@"\n')
    binary.chmod(0o755)
    out = tmp_path / "out"
    report = run_movingai_bench(
        pairs=((map_file, scen_file),), counts=(4, 6), time_limit=5.0, out_dir=out, lacam3=binary, log=lambda _: None
    )
    lacam3_rows = [r for r in report["runs"] if r["mode"] == "lacam3"]
    assert [r["agents"] for r in lacam3_rows] == [4, 6] and all(r["solved"] for r in lacam3_rows)
    assert report["maps"] == ["mine-even-3"] and "lacam3" in report["modes"]
    text = (out / "movingai.md").read_text()
    assert "| mine-even-3 | 6 | lacam3 (C++, anytime) | yes |" in text
    assert (out / "movingai.html").exists() and os.path.getsize(out / "movingai.json") > 0
