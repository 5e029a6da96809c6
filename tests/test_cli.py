"""The tensor-coord command as a user runs it: real processes, real files."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from app.core.domain import parse_instance
from app.core.instances import MOVINGAI_DIR
from app.core.simulate import simulate

pytestmark = pytest.mark.service  # real processes


def run(*args, stdin=None):
    proc = subprocess.run(
        [sys.executable, "-m", "app.cli", *args], capture_output=True, text=True, input=stdin, timeout=300
    )
    return proc.returncode, proc.stdout, proc.stderr


@pytest.fixture(scope="module")
def hard_instance():
    code, out, err = run("preset", "hard", "--seed", "3")
    assert code == 0, err
    return json.loads(out)


def test_preset_prints_a_valid_instance(hard_instance):
    inst = parse_instance(hard_instance)
    assert inst.name == "hard-seed3" and len(inst.agents) == 4 and inst.horizon == 20


def test_analyze_json_with_instance(tmp_path, hard_instance):
    plans = {a["id"]: ["wait"] * 3 for a in hard_instance["agents"]}
    path = tmp_path / "plan.json"
    path.write_text(json.dumps({"plans": plans, "instance": hard_instance}))
    code, out, err = run("analyze", str(path), "--json", "--seed", "1")
    assert code == 0, err
    data = json.loads(out)
    for key in (
        "cp_rank",
        "cc",
        "relative_error",
        "rank_curve",
        "residual_conflicts",
        "tucker",
        "conflicts",
        "success",
        "invalid_actions",
        "detector",
    ):
        assert key in data
    assert data["conflicts"] == [] and data["success"]["joint"] is False
    assert data["padded"] == {a["id"]: 17 for a in hard_instance["agents"]}
    assert data["cc"] == (data["cp_rank"] - 4) / 4
    assert data["cp"] is None  # the CP factors with --detail full, as POST /analyze?detail=full
    code, out, err = run("analyze", str(path), "--json", "--seed", "1", "--detail", "full")
    assert code == 0, err
    full = json.loads(out)
    assert len(full["cp"]["U"]) == 4 and {**full, "cp": None} == data


def test_analyze_conflicts_match_the_simulator(tmp_path, hard_instance):
    inst = parse_instance(hard_instance)
    plans = {a.id: ["move-E", "move-N", "move-W", "move-S"] * 5 for a in inst.agents}
    path = tmp_path / "plan.json"
    path.write_text(json.dumps({"plans": plans, "instance": hard_instance}))
    code, out, err = run("analyze", str(path), "--json")
    assert code == 0, err
    expected = simulate(inst, plans).model_dump(mode="json")["conflicts"]
    assert json.loads(out)["conflicts"] == expected


def test_analyze_without_instance_reads_stdin_and_prints_a_summary():
    code, out, err = run("analyze", "-", stdin=json.dumps({"plans": [["move-E", "wait"], ["move-N"]]}))
    assert code == 0, err
    assert "CC" in out and "no instance given" in out


@pytest.mark.parametrize(
    "content, message",
    [
        ("{", "not valid JSON"),
        ('{"plans": {"r0": ["jump"]}}', "plans.r0[0]: 'jump' is not an action"),
        ('{"plans": {"r0": [["move-N"]]}}', "plans.r0[0]: ['move-N'] is not an action"),
        ('{"plans": [["wait"]], "instance": {"grid": {"width": 2}}}', "instance.grid.height: is required"),
    ],
)
def test_bad_files_give_one_line_and_exit_2(tmp_path, content, message):
    path = tmp_path / "bad.json"
    path.write_text(content)
    code, out, err = run("analyze", str(path))
    assert code == 2 and out == ""
    assert message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_missing_file_and_bad_parameters():
    code, _, err = run("analyze", "/nonexistent/plan.json")
    assert code == 2 and "no such file" in err
    code, _, err = run("analyze", "-", "--gamma", "0.05", stdin='{"plans": [["wait"]]}')
    assert code == 2 and "gamma" in err and "Traceback" not in err
    code, _, err = run("preset", "impossible")
    assert code == 2 and "impossible" in err and "Traceback" not in err


def test_import_movingai_names_what_it_cannot_read(tmp_path):
    scen = str(Path(MOVINGAI_DIR) / "empty-8-8-random-1.scen")
    code, out, err = run("import-movingai", str(tmp_path), scen, "--agents", "5")  # a folder (said "no such file")
    assert code == 2 and out == "" and f"map: cannot read {tmp_path}: Is a directory" in err
    code, _, err = run("import-movingai", str(tmp_path / "nope.map"), scen, "--agents", "5")
    assert code == 2 and "No such file" in err and "Traceback" not in err


def test_import_movingai():
    code, out, err = run(
        "import-movingai",
        str(Path(MOVINGAI_DIR) / "empty-8-8.map"),
        str(Path(MOVINGAI_DIR) / "empty-8-8-random-1.scen"),
        "--agents",
        "5",
    )
    assert code == 0, err
    inst = parse_instance(json.loads(out))
    assert len(inst.agents) == 5 and inst.grid.width == 8


def test_import_movingai_adds_pickups_seeded():
    files = (str(Path(MOVINGAI_DIR) / "random-32-32-20.map"), str(Path(MOVINGAI_DIR) / "random-32-32-20-random-1.scen"))
    code, out, err = run("import-movingai", *files, "--agents", "20", "--pickups", "2", "--seed", "7")
    assert code == 0, err
    inst = parse_instance(json.loads(out))
    assert inst.name == "random-32-32-20-random-1-k20-p2s7"
    assert all(len(a.pickups) == 2 for a in inst.agents)
    _, again, _ = run("import-movingai", *files, "--agents", "20", "--pickups", "2", "--seed", "7")
    assert again == out
    code, out, err = run("import-movingai", *files, "--agents", "20", "--pickups", "40")
    assert code == 2 and out == "" and "pickups: 40 is not a number of pickups per agent from 0 to 32" in err


def test_solve_preset_json():
    code, out, err = run("solve", "--preset", "easy", "--seed", "1", "--json")
    assert code == 0, err
    data = json.loads(out)
    assert {"final_plans", "converged", "repaired", "iterations"} <= set(data)
    inst = parse_instance(data["instance"])
    final = simulate(inst, data["final_plans"])
    assert final.conflict_free
    assert "iteration 1/5" in err


def _expanded(line: str) -> list[str]:
    words = line.split()
    out = []
    for k, word in enumerate(words):
        if word.startswith("x") and word[1:].isdigit():
            out += [words[k - 1]] * (int(word[1:]) - 1)
        else:
            out.append(word)
    return out


def test_solve_text_output_writes_runs_of_one_action_once():
    _, out, err = run("solve", "--preset", "medium", "--seed", "2")
    _, out_json, _ = run("solve", "--preset", "medium", "--seed", "2", "--json")
    expected = json.loads(out_json)["final_plans"]
    printed = out.split("final plans (a run of the same action as 'action xN'):\n", 1)[1].splitlines()
    plans = dict(line.strip().split(": ", 1) for line in printed if line.startswith("  "))  # then the analysis
    assert {aid: _expanded(text) for aid, text in plans.items()} == expected
    assert any(" x" in text for text in plans.values())  # the trailing waits at least


def test_solve_needs_a_file_or_a_preset():
    code, _, err = run("solve")
    assert code == 2 and "--preset" in err


def test_the_command_starts_without_scipy_stats():
    """``scipy.stats`` took two seconds to import at every command; the ROC AUC is computed with numpy."""
    code = "import sys, app.cli; app.cli.build_parser(); print('scipy.stats' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert out.stdout.strip() == "False"


def test_solve_text_output_says_which_tasks_a_repair_left_undone(tmp_path):
    """Head-on in a row with a horizon of exactly the distance: the repair avoids the collision, one agent
    cannot finish in time, and the summary names it and says why (it was silent once repaired)."""
    instance = {
        "name": "head-on-short",
        "grid": {"width": 5, "height": 5, "obstacles": []},
        "horizon": 4,
        "agents": [{"id": "r0", "start": [0, 2], "goal": [4, 2]}, {"id": "r1", "start": [4, 2], "goal": [0, 2]}],
    }
    path = tmp_path / "short.json"
    path.write_text(json.dumps(instance))
    code, out, err = run("solve", str(path), "--iterations", "1", "--repair-time-limit", "10")
    assert code == 3, err  # it ran, and falls short: a task is undone
    summary = out.split("final plans", 1)[0]
    assert "REPAIRED: 0 exact conflicts" in summary and "success False" in summary
    undone = next(line for line in summary.splitlines() if line.startswith("tasks not done: "))
    assert undone.removeprefix("tasks not done: ") in ("r0", "r1")
    assert "repair notes: " in summary and "horizon 4" in summary


def test_a_long_list_of_undone_tasks_is_counted():
    from app.cli import _agent_list

    ids = [f"a{i}" for i in range(400)]
    assert _agent_list(ids).startswith("400 agents (a0, a1,") and "a399" not in _agent_list(ids)
