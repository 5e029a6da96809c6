"""The dashboard's figures (structure and data, from real analyses and runs) and the figures API."""

from __future__ import annotations

import asyncio
import base64
import gc
import json
import re
import sys
from datetime import UTC, datetime

import numpy as np
import pytest
from conftest import REPO_ROOT, both_backends, wait_for_job

from app.core.domain import ACTION_INDEX, ACTIONS, parse_instance
from app.core.instances import load_shipped_movingai, preset
from app.core.models import Analysis, IterationRecord, RepairReport, SolveConfig
from app.core.simulate import simulate
from app.core.tensor.analysis import analyze
from app.service import compute, figures
from app.service.db import make_engine
from app.service.figures import (
    FIGURE_NAMES,
    FigureError,
    FigureInputs,
    agent_color,
    agent_colors,
    build_figure,
    figure_json,
)
from app.service.figures import base as figure_base
from app.service.figures import conflicts as conflict_figures
from app.service.figures import grid as grid_figures
from app.service.figures import tensor as tensor_figures
from app.service.models import IterationSummary, Job, JobStatus
from app.service.repository import Repository, StoredInstance
from app.service.routes.dashboard import STATIC_DIR

# r0 and r2 meet head-on in row y=2 (a swap), r1 crosses that row (a vertex conflict).
INSTANCE = {
    "name": "crossing",
    "grid": {"width": 5, "height": 5, "obstacles": [[1, 1], [3, 3]]},
    "horizon": 6,
    "agents": [
        {"id": "r0", "start": [0, 2], "goal": [4, 2]},
        {"id": "r1", "start": [2, 0], "goal": [2, 4]},
        {"id": "r2", "start": [3, 2], "pickups": [[4, 0]], "goal": [0, 2]},
    ],
}
PLANS = {
    "r0": ["move-E", "move-E", "move-E", "move-E", "wait", "wait"],
    "r1": ["move-N", "move-N", "move-N", "move-N", "wait", "wait"],
    "r2": ["move-W", "move-W", "move-W", "move-W", "wait", "wait"],
}


@pytest.fixture(scope="module")
def analysis() -> dict:
    return analyze(PLANS, INSTANCE).model_dump(mode="json")


@pytest.fixture(scope="module")
def record():
    return analyze(PLANS, INSTANCE)


def summary(index: int, analysis, **counts) -> IterationSummary:
    """The summary line of an iteration with this analysis (counts overridden)."""
    fields = dict(
        n_conflicts=len(analysis.conflicts or []),
        n_vertex=analysis.vertex_conflicts or 0,
        n_swap=analysis.swap_conflicts or 0,
        n_residual=len(analysis.residual_conflicts),
    )
    return IterationSummary(
        index=index,
        created_at=datetime.now(UTC),
        detected=0,
        cc=analysis.cc,
        cp_rank=analysis.cp_rank,
        n_constraints=0,
        timings={},
        link="",
        **{**fields, **counts},
    )


def build(name: str, analysis, instance=None, **inputs) -> dict:
    """The figure as Plotly.js receives it."""
    return figure_json(build_figure(name, FigureInputs(analysis=analysis, instance=instance, **inputs)))


def trace(fig: dict, name: str) -> dict:
    return next(t for t in fig["data"] if t.get("name") == name)


def test_the_example_has_conflicts(record):
    kinds = {c.kind for c in record.conflicts}
    assert kinds == {"vertex", "swap"}


def test_every_figure_builds_with_data(record):
    for name in FIGURE_NAMES:
        fig = build(name, record, preset_free_instance(), iterations=[summary(1, record)])
        assert fig["data"], name
        assert "bdata" not in json.dumps(fig), f"{name} must hold plain lists"
        assert not list(string_titles(fig["layout"])), f"{name}: Plotly.js 3+ ignores a title given as a string"


def test_every_trace_type_is_in_a_served_plotly_bundle(record, throng):
    """The dashboard serves Plotly.js bundles built with the trace types the figures use (named in each bundle's
    banner): a figure with another type would not draw."""
    served = set()
    for bundle in (STATIC_DIR / "vendor").glob("plotly-*.min.js"):
        banner = re.search(rb"plotly\.js \((\w+): ([a-z0-9, ]+) - minified\)", bundle.read_bytes()[:400])
        served |= {t.strip() for t in banner.group(2).decode().split(",")}
    used = set()
    for name in FIGURE_NAMES:
        for agent in (None, "r1"):
            fig = build(name, record, preset_free_instance(), iterations=[summary(1, record)], agent=agent)
            used |= {t.get("type", "scatter") for t in fig["data"]}
    used |= {t.get("type", "scatter") for t in build("grid", throng[1], throng[0])["data"]}  # the crowd view
    assert "scattergl" in used and used <= served, f"not in a bundle: {used - served}"


def string_titles(node, path="layout"):
    """Where a layout gives a title as a bare string rather than {"text": ...}."""
    if isinstance(node, dict):
        for key, value in node.items():
            if key == "title" and isinstance(value, str):
                yield f"{path}.{key}"
            yield from string_titles(value, f"{path}.{key}")
    elif isinstance(node, list):
        for i, value in enumerate(node):
            yield from string_titles(value, f"{path}[{i}]")


def test_palette_is_stable_distinct_then_cycles():
    size = figures.PALETTE_SIZE
    colors = [agent_color(i) for i in range(2 * size)]
    assert colors == [agent_color(i) for i in range(2 * size)]
    assert len(set(colors[:size])) == size  # agents beyond the palette share its colours (and a path trace)
    assert colors[size:] == colors[:size]
    assert agent_colors(["a", "b"]) == {"a": colors[0], "b": colors[1]}


def test_grid_frames_follow_the_simulator(record):
    fig = build("grid", record, preset_free_instance())
    sim = simulate(preset_free_instance(), PLANS)
    positions = sim.positions  # (N, T+1, 2)
    assert [f["name"] for f in fig["frames"]] == [str(t) for t in range(INSTANCE["horizon"] + 1)]
    assert len(fig["layout"]["sliders"][0]["steps"]) == INSTANCE["horizon"] + 1
    assert fig["layout"]["updatemenus"][0]["buttons"][0]["label"].endswith("Play")
    for frame in fig["frames"]:
        t = int(frame["name"])
        agents, collisions = frame["data"]
        assert agents["x"] == positions[:, t, 0].tolist() and agents["y"] == positions[:, t, 1].tolist()
        expected = [c for c in record.conflicts if c.t == t or (c.kind == "swap" and c.t + 1 == t)]
        assert len(collisions["x"]) == len(expected)
    assert fig["frames"][0]["traces"] == [len(fig["data"]) - 2, len(fig["data"]) - 1]


def preset_free_instance():
    from app.core.domain import parse_instance

    return parse_instance(INSTANCE)


def test_grid_draws_obstacles_paths_and_marks(record):
    fig = build("grid", record, preset_free_instance())
    obstacles = trace(fig, "obstacles")["z"]
    assert [(x, y) for y, row in enumerate(obstacles) for x, v in enumerate(row) if v] == [(1, 1), (3, 3)]
    for i, aid in enumerate(["r0", "r1", "r2"]):
        assert trace(fig, aid)["line"]["color"] == agent_color(i)
    pickups = trace(fig, "pickups")
    assert pickups["x"] == [4] and pickups["customdata"] == ["r2"] and pickups["marker"]["color"] == [agent_color(2)]
    assert len(trace(fig, f"collisions, all t ({len(record.conflicts)})")["x"]) == len(record.conflicts)
    badge = fig["layout"]["annotations"][0]["text"]
    assert "NOT CONFLICT-FREE" in badge and f"{len(record.conflicts)} conflict" in badge
    vertex = record.vertex_conflicts
    assert vertex == record.occupancy_vertex_conflicts == 1
    assert (
        f"vertex conflicts: {vertex} by the simulator, {vertex} by the occupancy contraction"
        in fig["layout"]["title"]["text"]
    )


def test_grid_badge_says_repaired_and_what_repair_changed(record):
    clean = record.model_copy(update={"vertex_conflicts": 0, "swap_conflicts": 0, "conflicts": []})
    repair = RepairReport(
        method="cbs", solved=True, changed_agents=["r1"], sum_of_costs_before=12, sum_of_costs_after=13
    )
    badge = build("grid", clean, preset_free_instance(), repair=repair)["layout"]["annotations"][0]["text"]
    assert "REPAIRED · 0 conflicts" in badge and "r1" in badge and "12 → 13" in badge
    unrepaired = build("grid", clean, preset_free_instance())["layout"]["annotations"][0]["text"]
    assert "CONVERGED · 0 conflicts" in unrepaired and "repair" not in unrepaired


def test_grid_badge_of_a_conflict_free_plan_counts_the_tasks_left_undone(record):
    """A repaired 200-agent plan with 27 agents unfinished at the horizon had the green 'REPAIRED · 0 conflicts'
    of a solved one."""
    from app.core.models import Success

    repair = RepairReport(
        method="lacam", solved=False, changed_agents=["r1"], sum_of_costs_before=12, sum_of_costs_after=13
    )
    clean = record.model_copy(update={"vertex_conflicts": 0, "swap_conflicts": 0, "conflicts": []})
    done = clean.model_copy(update={"success": Success(joint=True, agents={"r0": True, "r1": True, "r2": True})})
    undone = clean.model_copy(update={"success": Success(joint=False, agents={"r0": True, "r1": False, "r2": True})})
    badge = build("grid", done, preset_free_instance(), repair=repair)["layout"]["annotations"][0]
    assert "not done" not in badge["text"] and badge["bgcolor"] == "#1a7f37"
    badge = build("grid", undone, preset_free_instance(), repair=repair)["layout"]["annotations"][0]
    assert "REPAIRED · 0 conflicts · 1 of 3 tasks not done" in badge["text"] and badge["bgcolor"] == "#9a6700"
    badge = build("grid", undone, preset_free_instance())["layout"]["annotations"][0]
    assert "CONVERGED · 0 conflicts · 1 of 3 tasks not done" in badge["text"]


def test_grid_needs_the_instance(record):
    with pytest.raises(FigureError, match="instance"):
        build("grid", record, None)


def test_unknown_figure_is_a_key_error(record):
    with pytest.raises(KeyError):
        build("pie", record, preset_free_instance())


def test_plan_matrix_holds_the_actions(record):
    fig = build("plan_matrix", record)
    heat = fig["data"][0]
    assert heat["z"] == [[ACTION_INDEX[a] for a in PLANS[aid]] for aid in PLANS]
    assert heat["customdata"][0][0] == "move-E"
    assert heat["showscale"] is False  # a categorical legend instead of a colour bar
    legend = [t for t in fig["data"][1:] if t.get("showlegend")]
    assert [t["name"].split(" ", 1)[1] for t in legend] == list(ACTIONS)
    scale = heat["colorscale"]
    for k, entry in enumerate(legend):  # each legend swatch is the colour the heatmap gives that action
        assert entry["marker"]["color"] == next(c for v, c in scale if v >= (k + 0.5) / len(ACTIONS))


def test_tensor_slices_are_the_soft_tensor(record, analysis):
    fig = build("tensor_slices", record)
    gamma = analysis["params"]["gamma"]
    other = round((1 - gamma) / (len(ACTIONS) - 1), 4)
    assert len(fig["data"]) == 3
    z = np.array(fig["data"][0]["z"])  # actions x timesteps for r0
    assert z.shape == (len(ACTIONS), INSTANCE["horizon"])
    assert z[ACTION_INDEX["move-E"], 0] == pytest.approx(gamma) and z[ACTION_INDEX["wait"], 0] == pytest.approx(other)


def slab_levels(fig: dict) -> list[list[int]]:
    """Per surface of a tensor_3d figure, the heights of the slabs it holds (each row of vertices is at one height)."""
    return [sorted({row[0] for row in t["z"] if row[0] is not None}) for t in fig["data"] if t["type"] == "surface"]


def outline_colors(fig: dict) -> dict[int, str]:
    """The outline colour of each slab height."""
    return {
        z: color
        for t in fig["data"]
        if t["type"] == "scatter3d"
        for z, color in zip(t["z"], t["line"]["color"], strict=True)
        if z is not None
    }


def test_tensor_3d_has_one_slab_per_agent(record, analysis):
    fig = build("tensor_3d", record)
    assert slab_levels(fig) == [[0, 1, 2]]  # one surface for every slab: one WebGL trace to draw
    surface = fig["data"][0]
    gamma = analysis["params"]["gamma"]
    first_slab = np.array(surface["surfacecolor"][: len(ACTIONS)])  # r0: actions x timesteps
    assert first_slab[ACTION_INDEX["move-E"], 0] == pytest.approx(gamma)
    assert surface["text"][0][0] == "r0" and surface["text"][len(ACTIONS) + 1][0] == "r1"
    assert surface["z"][len(ACTIONS)] == [None] * INSTANCE["horizon"]  # slabs do not join
    assert outline_colors(fig) == {i: agent_color(i) for i in range(3)}


def test_tensor_3d_sets_the_highlighted_agent_apart(record):
    fig = build("tensor_3d", record, agent="r1")
    assert slab_levels(fig) == [[0, 2], [1]]
    assert [t["opacity"] for t in fig["data"] if t["type"] == "surface"] == [0.35, 0.9]
    assert [t["line"]["width"] for t in fig["data"] if t["type"] == "scatter3d"] == [6, 12]


def test_residual_is_rho(record, analysis):
    z = build("residual", record)["data"][0]["z"]
    assert np.allclose(z, analysis["rho"], atol=1e-5)


def test_conflict_scores_mark_tau_and_the_exact_conflicts(record, analysis):
    fig = build("conflict_scores", record)
    heat = fig["data"][0]
    assert heat["y"] == ["r0–r1", "r0–r2", "r1–r2"]
    rho = np.array(analysis["rho"])
    for row, (i, j) in zip(heat["z"], [(0, 1), (0, 2), (1, 2)], strict=True):
        assert np.allclose(row, rho[i] * rho[j], atol=1e-5)
    for pair in analysis["conflict_scores"]:  # the peaks the analysis keeps are those of the same series
        assert max(heat["z"][heat["y"].index("–".join(pair["agents"]))]) == pytest.approx(pair["peak"], abs=1e-5)
    tau = analysis["params"]["tau"]
    over = fig["data"][1]
    assert len(over["x"]) == int((np.array(heat["z"]) > tau).sum()) == len(analysis["residual_conflicts"])
    assert f"τ = {tau:g}" in heat["colorbar"]["ticktext"]
    assert len(fig["data"][2]["x"]) == len(record.conflicts)


def test_rank_curve_marks_epsilon_and_r_star(record, analysis):
    fig = build("rank_curve", record)
    curve = fig["data"][0]
    assert curve["x"] == [p["rank"] for p in analysis["rank_curve"]]
    star = fig["data"][1]
    assert star["x"] == [analysis["cp_rank"]] and star["marker"]["symbol"] == "star"
    lines = fig["layout"]["shapes"]
    assert any(s["y0"] == analysis["params"]["epsilon"] == s["y1"] for s in lines)


def test_tucker_figures_hold_the_factors_and_core(record, analysis):
    factors = build("tucker_factors", record)["data"]
    for heat, key in zip(factors, ("U", "V", "W"), strict=True):
        assert np.allclose(heat["z"], analysis["tucker"][key], atol=1e-4)
    core = build("tucker_core", record)["data"]
    assert len(core) == analysis["tucker"]["ranks"][2]
    assert np.allclose(core[0]["z"], np.array(analysis["tucker"]["core"])[:, :, 0], atol=1e-4)


def test_convergence_plots_every_iteration(record):
    iterations = [summary(1, record, n_conflicts=4, n_residual=1), summary(2, record, n_conflicts=0)]
    fig = build("convergence", record, preset_free_instance(), iterations=iterations, selected=2)
    assert trace(fig, "exact conflicts")["y"] == [4, 0]
    assert trace(fig, "CC")["x"] == [1, 2]


def test_a_preset_of_many_agents_keeps_figures_bounded():
    instance = preset("very-hard", 1)
    rng = np.random.default_rng(0)
    plans = {a.id: [ACTIONS[k] for k in rng.integers(0, 7, instance.horizon)] for a in instance.agents}
    out = figures.all_figures(analyze(plans, instance), instance)
    assert all("error" not in fig for fig in out.values())


def test_plans_without_an_instance_have_every_figure_but_the_grid():
    out = figures.all_figures(analyze([["move-E", "wait"], ["move-W", "move-N"]]), None)
    assert "instance" in out["grid"]["error"] and "instance" in out["conflict_heatmap"]["error"]
    assert all("data" in fig for name, fig in out.items() if name not in ("grid", "conflict_heatmap"))


# ---------------------------------------------------------------- many agents: sizes, highlighting, the heat map


@pytest.fixture(scope="module")
def crowd():
    """50 agents (more than the palette's colours) walking at random on random-32-32-20: many conflicts."""
    instance = load_shipped_movingai("random-32-32-20", 50, horizon=24)
    rng = np.random.default_rng(0)
    plans = {a.id: [ACTIONS[k] for k in rng.integers(0, 4, instance.horizon)] for a in instance.agents}
    return instance, analyze(plans, instance)


def drawn_paths(fig: dict) -> dict[str, list[tuple[float, float]]]:
    """Each agent's drawn path points, read back from the colour-group traces through their customdata."""
    out: dict[str, list] = {}
    for t in fig["data"]:
        if t.get("mode") == "lines" and "customdata" in t and t.get("legendgroup") != "highlight":
            for x, y, aid in zip(t["x"], t["y"], t["customdata"], strict=True):
                if aid is not None:
                    out.setdefault(aid, []).append((x, y))
    return out


def test_a_crowd_on_a_map_is_a_few_traces_sized_to_the_map(crowd):
    instance, analysis = crowd
    fig = build("grid", analysis, instance)
    n = len(instance.agents)
    assert n > figures.PALETTE_SIZE
    assert len(fig["data"]) <= figures.PALETTE_SIZE + 8  # not one trace (or four) per agent
    assert sum(t["type"] == "heatmap" for t in fig["data"]) == 1  # every obstacle in one layer
    obstacles = trace(fig, "obstacles")["z"]
    assert {(x, y) for y, row in enumerate(obstacles) for x, v in enumerate(row) if v} == set(instance.grid.obstacles)
    # every agent's path is there, one point per stay on a cell, at the simulator's positions (plus its offset)
    positions = np.asarray(analysis.positions)
    offsets = grid_figures._path_offsets(n)
    paths = drawn_paths(fig)
    assert set(paths) == set(analysis.agent_ids)
    for i, aid in enumerate(analysis.agent_ids):
        cells = [tuple(p) for k, p in enumerate(positions[i].tolist()) if k == 0 or p != positions[i][k - 1].tolist()]
        assert [(round(x - offsets[i], 3), round(y - offsets[i], 3)) for x, y in paths[aid]] == cells
    # the map decides the size: square cells of the same number of pixels across and up
    layout, margin = fig["layout"], fig["layout"]["margin"]
    across = (layout["width"] - margin["l"] - margin["r"]) / instance.grid.width
    up = (layout["height"] - margin["t"] - margin["b"]) / instance.grid.height
    assert across == up >= 12
    frames = fig["frames"]
    assert len(frames) == instance.horizon + 1 and set(frames[0]["data"][0]) == {"x", "y"}  # positions only


def test_an_agent_highlighted_on_the_grid(crowd):
    instance, analysis = crowd
    aid = analysis.agent_ids[7]
    fig = build("grid", analysis, instance, agent=aid)
    groups = [t for t in fig["data"] if t["name"].startswith("paths in colour")]
    assert groups and all(t["opacity"] < 0.2 for t in groups)  # the others dimmed
    path = trace(fig, f"{aid} path")
    assert path["line"]["width"] > groups[0]["line"]["width"] and set(path["customdata"]) == {aid}
    cells = np.asarray(analysis.positions[7])
    assert (path["x"][0], path["y"][0]) == tuple(cells[0]) and (path["x"][-1], path["y"][-1]) == tuple(cells[-1])
    marks = trace(fig, f"{aid} start, pickups, goal")
    agent = instance.agents[7]
    assert (marks["x"][0], marks["y"][0]) == tuple(agent.start) and (marks["x"][-1], marks["y"][-1]) == tuple(
        agent.goal
    )
    mine = [c for c in analysis.conflicts if aid in c.agents]
    assert len(trace(fig, f"{aid} collisions ({len(mine)})")["x"]) == len(mine)
    now = trace(fig, "agents at t")["marker"]
    assert now["opacity"][7] == 1 and max(now["opacity"][:7] + now["opacity"][8:]) < 1
    assert fig["frames"][0]["traces"] == [len(fig["data"]) - 2, len(fig["data"]) - 1]
    assert f"highlighted {aid}: {len(mine)} conflict" in fig["layout"]["title"]["text"]
    with pytest.raises(FigureError, match="no agent 'nobody'"):
        build("grid", analysis, instance, agent="nobody")


def test_an_agent_highlighted_in_the_agent_rows(crowd):
    instance, analysis = crowd
    aid = analysis.agent_ids[30]
    for name in ("plan_matrix", "residual", "tucker_factors"):
        fig = build(name, analysis, instance, agent=aid)
        shapes = fig["layout"]["shapes"]
        veils = [s for s in shapes if s.get("fillcolor") == "white"]
        assert [(s["y0"], s["y1"]) for s in veils] == [(-0.5, 29.5), (30.5, 49.5)], name  # every row but its own
        assert aid in fig["layout"]["yaxis"]["tickvals"], name
        assert "shapes" not in build(name, analysis, instance)["layout"], name
    slices = build("tensor_slices", analysis, instance, agent=aid)
    assert aid in [t["name"] for t in slices["data"]] and len(slices["data"]) == tensor_figures.MAX_SLICES
    scores = build("conflict_scores", analysis, instance, agent=aid)
    assert all(aid in label.split("–") for label in scores["data"][0]["y"])


def test_the_conflict_heat_map_counts_every_iteration(crowd):
    instance, analysis = crowd
    conflicts = list(analysis.conflicts)
    history = [(1, conflicts), (2, conflicts[:5])]
    fig = build("conflict_heatmap", analysis, instance, history=history, selected=2)
    z = np.array([[v or 0 for v in row] for row in trace(fig, "conflicts per cell")["z"]])
    expected = np.zeros_like(z)
    for _, found in history:
        for c in found:
            expected[c.cell[1], c.cell[0]] += 1
    assert (z == expected).all() and z.sum() == len(conflicts) + 5
    assert f"{len(conflicts) + 5} exact conflicts over iterations 1–2" in fig["layout"]["title"]["text"]
    assert len(trace(fig, f"conflicts of the plan shown ({len(conflicts)})")["x"]) == len(conflicts)
    x, y = conflicts[0].cell
    assert f"({x}, {y}): {expected[y, x]} conflict" in trace(fig, "conflicts per cell")["text"][y][x]
    aid = conflicts[0].agents[0]
    theirs = build("conflict_heatmap", analysis, instance, history=history, agent=aid)
    mine = sum(aid in c.agents for _, found in history for c in found)
    assert np.nansum(np.array(trace(theirs, "conflicts per cell")["z"], dtype=float)) == mine
    assert f"involving {aid}" in theirs["layout"]["title"]["text"]
    alone = build("conflict_heatmap", analysis, instance)  # a single plan: its own conflicts
    assert f"{len(conflicts)} exact conflicts over iteration 1" in alone["layout"]["title"]["text"]


def test_top_pairs_are_the_highest_peak_scores():
    rng = np.random.default_rng(3)
    rho = rng.random((30, 9))
    peaks = {(i, j): float((rho[i] * rho[j]).max()) for i in range(30) for j in range(i + 1, 30)}
    best = sorted(sorted(peaks, key=lambda pair: (-peaks[pair], pair))[:20])
    assert conflict_figures._top_pairs(rho, 20, None) == best
    of_4 = sorted(sorted((p for p in peaks if 4 in p), key=lambda pair: (-peaks[pair], pair))[:6])
    assert conflict_figures._top_pairs(rho, 6, 4) == of_4


# ---------------------------------------------------------------- the figures API and the pages


async def solved_job(client, preset_name: str = "medium", seed: int = 2, **config) -> dict:
    body = {"preset": preset_name, "seed": seed, "config": {"max_iterations": 3, **config}}
    response = await client.post("/solve", json=body)
    assert response.status_code == 202, response.text
    return await wait_for_job(client, response.json()["job_id"])


async def test_job_figures_are_the_builders_output(client):
    job = await solved_job(client, noise=0.5)
    index = (await client.get(f"/jobs/{job['id']}/figures")).json()
    assert index["names"] == list(FIGURE_NAMES)
    assert index["agent_colors"] == agent_colors([a["id"] for a in job["instance"]["agents"]])
    assert index["iterations"] == list(range(1, job["summary"]["iterations"] + 1))
    record = (await client.get(f"/jobs/{job['id']}/iterations/1")).json()
    for name in FIGURE_NAMES:
        response = await client.get(f"/jobs/{job['id']}/figures/{name}", params={"iteration": 1})
        assert response.status_code == 200, (name, response.text)
        assert response.json()["data"], name
    grid = (await client.get(f"/jobs/{job['id']}/figures/grid", params={"iteration": 1})).json()
    assert grid["frames"][-1]["data"][0]["x"] == [p[-1][0] for p in record["analysis"]["positions"]]


async def test_final_plans_figures(client):
    job = await solved_job(client)
    response = await client.get(f"/jobs/{job['id']}/figures/grid", params={"iteration": "final"})
    assert response.status_code == 200
    last = response.json()["frames"][-1]["data"][0]
    final = simulate(preset("medium", 2), job["final_plans"]).positions[:, -1]
    assert last["x"] == final[:, 0].tolist()


async def test_final_figures_read_the_stored_final_analysis(client):
    job = await solved_job(client, noise=0.5)

    async def no_new_analysis(*args, **kwargs):
        raise AssertionError("the final plans were analysed again")

    client.app.state.services.analysis.analyze_json = no_new_analysis
    for name in ("grid", "rank_curve", "convergence"):
        response = await client.get(f"/jobs/{job['id']}/figures/{name}", params={"iteration": "final"})
        assert response.status_code == 200, (name, response.text)
    star = (await client.get(f"/jobs/{job['id']}/figures/rank_curve", params={"iteration": "final"})).json()["data"][1]
    assert star["x"] == [job["summary"]["cp_rank"]]


async def test_every_stored_figure_is_what_the_builders_make_of_the_whole_analysis(client):
    """The figures API reads only some fields of a stored analysis, and decodes some into arrays: what it serves
    must be what the builders make of the whole Analysis, for every figure, iteration and highlighted agent."""
    job = await solved_job(client, noise=0.5)
    repository = client.app.state.services.repository
    instance = parse_instance(job["instance"])
    summaries = repository.list_iterations(job["id"])
    records = repository.iteration_records(job["id"])
    history = [(r.index, list(r.analysis.conflicts)) for r in records]
    final = Analysis.model_validate_json(repository.final_analysis(job["id"]))
    repair = RepairReport.model_validate(job["repair"]) if job["repair"] else None
    aid = job["instance"]["agents"][1]["id"]
    for iteration, analysis, selected in ((1, records[0].analysis, 1), ("final", final, len(records) + 1)):
        for agent in (None, aid):
            for name in FIGURE_NAMES:
                params = {"iteration": iteration, **({"agent": agent} if agent else {})}
                served = (await client.get(f"/jobs/{job['id']}/figures/{name}", params=params)).json()
                inputs = FigureInputs(
                    analysis=analysis,
                    instance=instance,
                    iterations=summaries if name == "convergence" else [],
                    selected=selected,
                    repair=repair if iteration == "final" else None,
                    agent=agent if figures.FIGURES[name].highlights else None,
                    history=history if figures.FIGURES[name].history else [],
                )
                assert served == figure_json(build_figure(name, inputs)), (name, iteration, agent)


@both_backends
def test_the_figures_read_the_fields_of_a_stored_analysis_as_stored(database_url):
    sys.path.insert(0, str(REPO_ROOT / "bench"))
    from synthetic_run import store_synthetic_run

    engine = make_engine(database_url)
    try:
        repository = Repository(engine)
        job_id = store_synthetic_run(repository, agents=120, horizon=8)
        found = repository.figure_job(job_id)
        instance = repository.job_instance(job_id)
        assert found.has_final_plans and instance.agent_ids == [f"a{i}" for i in range(120)]
        assert json.loads(instance.document) == repository.get_job(job_id).instance
        with pytest.raises(Exception, match="final_plans"):  # not read: touching it raises
            found.job.final_plans  # noqa: B018
        assert list(repository.iteration_versions(job_id)) == [1]
        stored = {1: repository.iteration_record(job_id, 1).analysis, None: None}
        stored[None] = Analysis.model_validate_json(repository.final_analysis(job_id))
        for number, analysis in stored.items():
            document = analysis.model_dump(mode="json")
            names = ["positions", "rho", "actions", *figures.LIGHT_READS, "no_such_field"]
            texts = repository.analysis_fields(job_id, number, names)
            assert set(texts) == set(names)
            assert {name: json.loads(text) for name, text in texts.items()} == {
                **{name: document[name] for name in names if name != "no_such_field"},
                "no_such_field": None,
            }
        assert repository.analysis_fields(job_id, 2, ["rho"]) is None
        assert repository.analysis_fields("nobody", None, ["rho"]) is None
    finally:
        engine.dispose()


def test_a_stored_instance_is_read_back_as_it_was_checked():
    rows = ["." * 300] * 300  # above the size stored as rows of text
    large = {"grid": {"width": 300, "height": 300, "rows": rows}, "horizon": 9, "horizon_soft": True}
    large["agents"] = [{"id": "a", "start": [0, 0], "pickup": [5, 5], "goal": [299, 299]}]
    for given in (INSTANCE, large, load_shipped_movingai("random-32-32-20", 30).to_json()):
        checked = parse_instance(given)
        read = figures.stored_instance(json.dumps(checked.to_json()).encode())
        assert read == checked
        assert read.grid.obstacles == checked.grid.obstacles and read.agents[-1].pickups == checked.agents[-1].pickups


def test_a_figure_worker_builds_with_the_garbage_collector_held(record, monkeypatch):
    seen = []
    build_figure = figures.build_figure

    def watched(name, inputs):
        seen.append(gc.isenabled())
        return build_figure(name, inputs)

    monkeypatch.setattr(figures, "build_figure", watched)
    compute._DOCUMENTS.clear()
    texts = {("job-g", "v1", f): json.dumps(record.model_dump(mode="json")[f]).encode() for f in figures.LIGHT_READS}
    texts[("job-g", "v1", "agent_ids")] = json.dumps(record.agent_ids).encode()
    assert compute.figure_to_gzip("rank_curve", ("job-g", "v1"), [], texts, b"", [], None, 1)
    assert seen == [False] and gc.isenabled()
    gc.disable()
    with figures.garbage_collector_held():
        pass
    assert not gc.isenabled()  # as it was
    gc.enable()


def test_stored_arrays_are_decoded_as_the_lists_they_hold():
    rng = np.random.default_rng(4)
    positions = rng.integers(0, 300, (5, 7, 2)).tolist()
    rho = np.round(rng.random((5, 6)), 6).tolist()
    actions = [[ACTIONS[k] for k in rng.integers(0, len(ACTIONS), 6)] for _ in range(5)]
    decode = figures.decode_field
    assert np.array_equal(decode("positions", json.dumps(positions).encode(), 5), positions)
    assert decode("positions", b"null", 5) is None
    assert np.array_equal(decode("rho", json.dumps(rho).encode(), 5), rho)
    with_nan = decode("rho", b"[[0.5,null],[1e-05,2]]", 2)
    assert with_nan[0, 0] == 0.5 and np.isnan(with_nan[0, 1]) and with_nan[1].tolist() == [1e-05, 2.0]
    expected = [[ACTION_INDEX[a] for a in row] for row in actions]
    assert np.array_equal(decode("actions", json.dumps(actions).encode(), 5), expected)
    assert decode("actions", b"[[],[]]", 2).shape == (2, 0)
    assert decode("conflicts", b"null", 2) is None  # the other fields as the Analysis model types them


def test_a_figure_worker_asks_for_the_fields_it_has_not_read_and_keeps_them(record):
    stored = record.model_dump_json().encode()
    instance = json.dumps(INSTANCE).encode()

    def texts(key):
        document = json.loads(stored)
        names = compute.fields_to_read("residual", None, key, [])
        return {field: json.dumps(document[field[2]]).encode() for field in names}

    first = ("job-1", "v1")
    compute._DOCUMENTS.clear()
    with pytest.raises(compute.FieldsMissing) as missing:
        compute.figure_to_gzip("residual", first, [], {}, instance, [], None, 1)
    assert ("job-1", "v1", "rho") in missing.value.fields
    served = compute.figure_to_gzip("residual", first, [], texts(first), instance, [], None, 1)
    assert isinstance(compute._FIELDS[("job-1", "v1", "tucker")], compute._Text)  # kept as read until drawn
    compute._DOCUMENTS.clear()  # built again from the fields kept
    again = compute.figure_to_gzip("residual", first, [], {}, instance, [], None, 1)
    assert again == served
    assert compute.figure_to_gzip("residual", first, [], {}, instance, [], None, 1) is again  # kept as compressed
    assert compute.figure_to_gzip("rank_curve", first, [], {}, instance, [], None, 1)  # its light fields came too
    with pytest.raises(compute.FieldsMissing):  # another version of the analysis is read anew
        compute.figure_to_gzip("residual", ("job-1", "v2"), [], {}, instance, [], None, 1)


def running_job(repository: Repository, job_id: str, instance: dict) -> None:
    """A job stored as running its first attempt, with no iteration yet."""
    repository.add_job(
        Job(
            id=job_id,
            status=JobStatus.running.value,
            source="instance",
            instance_name=instance["name"],
            n_agents=len(instance["agents"]),
            max_iterations=5,
            instance=parse_instance(instance).to_json(),
            config=SolveConfig().model_dump(mode="json"),
            attempts=1,
        )
    )


def stored_iteration(repository: Repository, job_id: str, index: int, plans) -> Analysis:
    analysis = analyze(plans, INSTANCE)
    record = IterationRecord(
        index=index,
        analysis=analysis,
        detected=0,
        planner_calls=[],
        timings={},
        constraints=[],
        next_constraints=[],
    )
    assert repository.add_iteration(job_id, record, attempt=1)
    return analysis


async def built_ahead(client) -> None:
    """Until the figures built ahead of their requests are built."""
    await asyncio.gather(*client.app.state.services.figures._building)


async def test_a_grid_built_ahead_is_served_until_a_new_iteration_lands(client):
    services = client.app.state.services
    repository = services.repository
    running_job(repository, "ahead", INSTANCE)
    first = stored_iteration(repository, "ahead", 1, PLANS)
    index = await client.get("/jobs/ahead/figures")  # the page opens: the grid of its last iteration is built
    assert index.json()["iterations"] == [1]
    await built_ahead(client)
    read = repository.analysis_fields
    repository.analysis_fields = lambda *args: pytest.fail("the grid built ahead was read again")
    grid = (await client.get("/jobs/ahead/figures/grid")).json()
    assert grid == build("grid", first, parse_instance(INSTANCE), selected=1)
    repository.analysis_fields = read
    waits = {aid: ["wait"] * 6 for aid in PLANS}
    second = stored_iteration(repository, "ahead", 2, waits)
    await client.get("/jobs/ahead/figures")
    await built_ahead(client)
    grid = (await client.get("/jobs/ahead/figures/grid")).json()
    assert grid == build("grid", second, parse_instance(INSTANCE), selected=2)
    assert grid != build("grid", first, parse_instance(INSTANCE), selected=1)
    again = stored_iteration(repository, "ahead", 2, PLANS)  # iteration 2 stored again (a resumed job)
    grid = (await client.get("/jobs/ahead/figures/grid", params={"iteration": 2})).json()
    assert grid == build("grid", again, parse_instance(INSTANCE), selected=2)


async def test_job_figures_are_sent_compressed_or_plain_as_asked(client):
    repository = client.app.state.services.repository
    running_job(repository, "packed", INSTANCE)
    stored_iteration(repository, "packed", 1, PLANS)
    for name in ("grid", "convergence"):
        packed = await client.get(f"/jobs/packed/figures/{name}", headers={"Accept-Encoding": "gzip"})
        plain = await client.get(f"/jobs/packed/figures/{name}", headers={"Accept-Encoding": "identity"})
        assert packed.status_code == plain.status_code == 200
        assert packed.headers["content-encoding"] == "gzip" and "content-encoding" not in plain.headers
        assert int(packed.headers["content-length"]) < len(plain.content) == int(plain.headers["content-length"])
        assert packed.json() == plain.json() and plain.json()["data"]


async def test_a_job_stored_again_under_its_id_shows_its_new_instance(client):
    repository = client.app.state.services.repository
    running_job(repository, "again", INSTANCE)
    stored_iteration(repository, "again", 1, PLANS)
    assert list((await client.get("/jobs/again/figures")).json()["agent_colors"]) == ["r0", "r1", "r2"]
    assert repository.delete_job("again")
    renamed = {**INSTANCE, "agents": [{**a, "id": f"b{i}"} for i, a in enumerate(INSTANCE["agents"])]}
    running_job(repository, "again", renamed)
    assert list((await client.get("/jobs/again/figures")).json()["agent_colors"]) == ["b0", "b1", "b2"]
    unknown = await client.get("/jobs/again/figures/grid", params={"agent": "r0"})
    assert unknown.status_code == 422 and "b0" in unknown.json()["detail"][0]["msg"]


async def test_the_instances_kept_are_the_last_few_asked_for():
    kept = compute.KeptInstances(kept=2)
    reads = []

    def reader(key):
        async def read():
            reads.append(key)
            return None if key == ("none", "t") else StoredInstance(key[0].encode(), [key[0]])

        return read

    for key in [("a", "t"), ("b", "t"), ("a", "t"), ("c", "t"), ("a", "t"), ("b", "t"), ("none", "t"), ("none", "t")]:
        found = await kept.get(key, reader(key))
        assert found is None if key[0] == "none" else found.agent_ids == [key[0]]
    # a kept while b was pushed out by c; no job is not kept
    assert reads == [("a", "t"), ("b", "t"), ("c", "t"), ("b", "t"), ("none", "t"), ("none", "t")]


async def test_an_agent_is_highlighted_through_the_query(client):
    job = await solved_job(client, noise=0.5)
    aid = job["instance"]["agents"][1]["id"]
    url = f"/jobs/{job['id']}/figures"
    grid = (await client.get(f"{url}/grid", params={"iteration": 1, "agent": aid})).json()
    assert trace(grid, f"{aid} path")["customdata"][0] == aid
    matrix = (await client.get(f"{url}/plan_matrix", params={"iteration": "final", "agent": aid})).json()
    assert matrix["layout"]["shapes"]
    curve = await client.get(f"{url}/rank_curve", params={"agent": aid})  # not an agent figure: drawn as always
    assert curve.status_code == 200
    unknown = await client.get(f"{url}/grid", params={"agent": "nobody"})
    assert unknown.status_code == 422
    detail = unknown.json()["detail"][0]
    assert detail["loc"] == ["query", "agent"] and "nobody" in detail["msg"] and aid in detail["msg"]


async def test_the_conflict_heat_map_sums_the_stored_iterations(client):
    job = await solved_job(client, "hard", 3, noise=1.0, repair="none")
    iterations = job["summary"]["iterations"]
    counts: dict[tuple[int, int], int] = {}
    for k in range(1, iterations + 1):
        for c in (await client.get(f"/jobs/{job['id']}/iterations/{k}")).json()["analysis"]["conflicts"]:
            counts[tuple(c["cell"])] = counts.get(tuple(c["cell"]), 0) + 1
    assert counts, "the noisy run should have collided at least once"
    fig = (await client.get(f"/jobs/{job['id']}/figures/conflict_heatmap", params={"iteration": "final"})).json()
    z = trace(fig, "conflicts per cell")["z"]
    drawn = {(x, y): v for y, row in enumerate(z) for x, v in enumerate(row) if v}
    assert drawn == counts
    span = "iteration 1" if iterations == 1 else f"iterations 1–{iterations}"
    assert span in fig["layout"]["title"]["text"]


async def test_figure_errors_name_what_is_wrong(client):
    job = await solved_job(client)
    unknown = await client.get(f"/jobs/{job['id']}/figures/pie")
    assert unknown.status_code == 404
    detail = unknown.json()["detail"][0]
    assert detail["loc"] == ["path", "name"] and all(name in detail["msg"] for name in FIGURE_NAMES)
    beyond = await client.get(f"/jobs/{job['id']}/figures/grid", params={"iteration": 99})
    assert beyond.status_code == 404 and beyond.json()["detail"][0]["loc"] == ["query", "iteration"]
    assert "99" in beyond.json()["detail"][0]["msg"]
    bad = await client.get(f"/jobs/{job['id']}/figures/grid", params={"iteration": "first"})
    assert bad.status_code == 422 and bad.json()["detail"][0]["loc"] == ["query", "iteration"]
    missing = await client.get("/jobs/nope/figures/grid")
    assert missing.status_code == 404 and missing.json()["detail"][0]["loc"] == ["path", "job_id"]


async def test_analyze_figures(client):
    response = await client.post("/figures/analyze", json={"plans": PLANS, "instance": INSTANCE})
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["analysis"]["cc"] == analyze(PLANS, INSTANCE).cc
    assert len(body["conflicts"]) == len(simulate(preset_free_instance(), PLANS).conflicts)
    assert set(body["figures"]) == set(FIGURE_NAMES)
    assert body["figures"]["grid"]["frames"]
    bad = await client.post("/figures/analyze", json={"plans": {"r0": ["fly"]}})
    assert bad.status_code == 422
    assert any("r0" in [str(p) for p in item["loc"]] for item in bad.json()["detail"])


async def test_pages_and_static_files(client):
    for path in ("/", "/dashboard/jobs/anything", "/dashboard/analyze"):
        response = await client.get(path)
        assert response.status_code == 200 and response.headers["content-type"].startswith("text/html")
    plotly_js = await client.get("/static/vendor/plotly-2d.min.js")
    assert plotly_js.status_code == 200 and len(plotly_js.content) > 1_000_000
    missing = await client.get("/static/vendor/nope.min.js")
    assert missing.status_code == 404 and missing.json()["detail"][0]["loc"] == ["path", "name"]
    assert (await client.get("/static/js/api.js")).status_code == 200
    assert (await client.get("/static/nope.js")).status_code == 404
    assert (await client.get("/static/..%2F..%2Fpyproject.toml")).status_code == 404


def plotly_version(script: bytes) -> str:
    return re.search(rb"plotly\.js(?: \([^)]*\))? v(\d+\.\d+\.\d+)", script[:400]).group(1).decode()


async def test_plotly_bundles_are_cached_compressed_and_of_one_version(client):
    versions = []
    for name in ("plotly-2d", "plotly-3d"):
        plain = await client.get(f"/static/vendor/{name}.min.js", headers={"Accept-Encoding": "identity"})
        packed = await client.get(f"/static/vendor/{name}.min.js", headers={"Accept-Encoding": "gzip, br"})
        assert plain.status_code == packed.status_code == 200
        assert plain.headers["content-type"].startswith("text/javascript") and "content-encoding" not in plain.headers
        assert packed.headers["content-encoding"] == "gzip" and "max-age=86400" in packed.headers["cache-control"]
        assert int(packed.headers["content-length"]) < len(plain.content) / 2
        assert packed.content == plain.content  # decoded by the client
        versions.append(plotly_version(plain.content))
    assert versions[0] == versions[1]
    own = await client.get("/static/js/panels.js")
    assert own.headers["cache-control"] == "no-cache"  # the dashboard's own files are revalidated on every load


async def test_figures_are_sent_compressed(client):
    response = await client.post(
        "/figures/analyze", json={"plans": PLANS, "instance": INSTANCE}, headers={"Accept-Encoding": "gzip"}
    )
    assert response.status_code == 200 and response.headers["content-encoding"] == "gzip"
    assert int(response.headers.get("content-length", 0)) < len(response.content) / 3


async def test_with_an_api_key_pages_are_public_and_figures_are_not(make_client):
    async with make_client(api_key="s3cret") as client:
        assert (await client.get("/")).status_code == 200
        assert (await client.get("/static/vendor/plotly-2d.min.js")).status_code == 200
        assert (await client.post("/figures/analyze", json={"plans": PLANS})).status_code == 401
        assert (await client.get("/jobs/x/figures/grid")).status_code == 401
        authorized = await client.post(
            "/figures/analyze", json={"plans": PLANS}, headers={"Authorization": "Bearer s3cret"}
        )
        assert authorized.status_code == 200


def test_many_agents_are_capped_and_say_so():
    rng = np.random.default_rng(1)
    plans = [[ACTIONS[k] for k in rng.integers(0, 7, 8)] for _ in range(30)]
    record = analyze(plans)
    slabs = build("tensor_3d", record)
    assert len(slab_levels(slabs)[0]) == tensor_figures.MAX_SLABS
    assert "of 30 agents" in slabs["layout"]["title"]["text"]
    slices = build("tensor_slices", record)
    assert len(slices["data"]) == tensor_figures.MAX_SLICES and "of 30 agents" in slices["layout"]["title"]["text"]
    scores = build("conflict_scores", record)
    assert len(scores["data"][0]["y"]) == conflict_figures.MAX_PAIRS


# ---------------------------------------------------------------- a crowd of more agents than paths are drawn for


@pytest.fixture(scope="module")
def throng():
    """150 agents walking at random on random-32-32-20: more than the grid draws every path for."""
    instance = load_shipped_movingai("random-32-32-20", 150, horizon=16)
    rng = np.random.default_rng(1)
    plans = {a.id: [ACTIONS[k] for k in rng.integers(0, 7, instance.horizon)] for a in instance.agents}
    return instance, analyze(plans, instance)


def decoded_timeline(fig: dict) -> np.ndarray:
    """The positions (T+1, N, 2) the page decodes from the crowd grid's timeline."""
    timeline = fig["timeline"]
    n, steps = timeline["agents"], timeline["steps"]
    codes = np.frombuffer(base64.b64decode(timeline["moves"]), dtype=np.uint8).reshape(steps - 1, n).astype(int)
    out = np.zeros((steps, n, 2), dtype=int)
    out[0] = np.column_stack([timeline["start"]["x"], timeline["start"]["y"]])
    out[1:] = out[0] + np.cumsum(np.stack([codes // 3 - 1, codes % 3 - 1], axis=2), axis=0)
    return out


def test_a_crowd_shows_agents_at_t_over_the_traffic_and_no_tangle_of_paths(throng):
    instance, analysis = throng
    n = len(instance.agents)
    assert n > grid_figures.ALL_PATHS_MAX
    fig = build("grid", analysis, instance)
    positions = np.asarray(analysis.positions)  # (N, T+1, 2)
    assert "frames" not in fig and fig["timeline"]["agents"] == n
    assert np.array_equal(decoded_timeline(fig), positions.transpose(1, 0, 2))  # every position at every t
    # the page draws the agents and collisions at t from the timeline: their traces are legend entries alone
    assert fig["timeline"]["ids"] == analysis.agent_ids and fig["timeline"]["highlighted"] is None
    for k in ("agents_trace", "collisions_trace"):
        assert fig["data"][fig["timeline"][k]]["x"] == [None]
    assert trace(fig, "agents at t")["x"] == [None] and "sliders" not in fig["layout"]
    # the traffic counts every move into a cell, the collisions are all there
    traffic = next(t for t in fig["data"] if t["name"].startswith("traffic"))
    moves = int(np.any(positions[:, 1:] != positions[:, :-1], axis=2).sum())
    assert np.nansum(np.array(traffic["z"], dtype=float)) == moves
    collisions = fig["timeline"]["collisions"]
    assert len(set(collisions["text"])) == len(analysis.conflicts)
    # no path is drawn until picked: the most delayed and the agents in conflict are offered in the legend
    drawn = [t for t in fig["data"] if t.get("mode") == "lines"]
    assert len(drawn) == 2 and all(t["visible"] == "legendonly" for t in drawn)
    in_conflict = {a for c in analysis.conflicts[: grid_figures.PICKED] for a in c.agents}
    assert set(drawn[1]["customdata"]) - {None} == in_conflict and drawn[1]["name"].startswith("in the first conflicts")
    assert len(set(drawn[0]["customdata"]) - {None}) == grid_figures.PICKED


def test_a_crowd_draws_the_highlighted_agents_path(throng):
    instance, analysis = throng
    aid = analysis.agent_ids[120]
    fig = build("grid", analysis, instance, agent=aid)
    path = trace(fig, f"{aid} path")
    assert path.get("visible", True) is True and set(path["customdata"]) == {aid}
    assert (path["x"][-1], path["y"][-1]) == tuple(analysis.positions[120][-1])
    assert fig["timeline"]["highlighted"] == 120 and fig["timeline"]["highlight_color"] == agent_color(120)


def test_heatmaps_of_many_agents_show_blocks_of_agents(throng):
    instance, analysis = throng
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(figure_base, "MAX_AGENT_ROWS", 40)  # 150 agents: blocks of 4
        residual = build("residual", analysis, instance)["data"][0]
        plan = build("plan_matrix", analysis, instance, agent=analysis.agent_ids[9])
    rho, actions = np.asarray(analysis.rho), np.array([[ACTION_INDEX[a] for a in row] for row in analysis.actions])
    assert len(residual["y"]) == 38 and residual["y"][0] == "a0–a3"
    assert np.allclose(residual["z"][1], rho[4:8].max(axis=0), atol=1e-5)
    heat = plan["data"][0]
    assert len(heat["y"]) == 38
    assert heat["z"][0][0] == np.bincount(actions[0:4, 0], minlength=len(ACTIONS)).argmax()
    veils = [s for s in plan["layout"]["shapes"] if s.get("fillcolor") == "white"]
    assert [(s["y0"], s["y1"]) for s in veils] == [(-0.5, 1.5), (2.5, 37.5)]  # agent 9 is in block 2
