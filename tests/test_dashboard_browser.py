"""The dashboard in headless Chromium against a real server: start a solve from the form, watch it finish,
see every panel drawn with data, move the grid's timestep slider, analyze a pasted plan; no console errors.

Screenshots of every page go to ``artifacts/screenshots/`` (not committed).
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import httpx
import pytest
from conftest import REPO_ROOT, LiveServer

pytestmark = pytest.mark.browser

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-dev-shm-usage",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
SCREENSHOTS = REPO_ROOT / "artifacts" / "screenshots"
PANELS = [
    "grid",
    "conflict_heatmap",
    "convergence",
    "plan_matrix",
    "tensor_slices",
    "tensor_3d",
    "residual",
    "conflict_scores",
    "rank_curve",
    "tucker_factors",
    "tucker_core",
]
# WebGL (the 3D panel) warns about software rendering; only errors fail a test.
FAILED_REQUEST = re.compile(r"Failed to load resource: the server responded with a status of 4\d\d")

if not CHROMIUM.exists():
    if os.environ.get("CI") == "true":
        raise RuntimeError(f"{CHROMIUM} is missing: CI must install Debian's chromium for the browser tests")
    pytest.skip(
        f"{CHROMIUM} is not installed (apt-get install chromium); browser tests skipped", allow_module_level=True
    )

from playwright.sync_api import Page, expect, sync_playwright  # noqa: E402


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    server = LiveServer(tmp_path_factory.mktemp("dashboard") / "service.db").start()
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture(scope="module")
def browser():
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)
        try:
            yield browser
        finally:
            browser.close()


class ConsoleErrors(list):
    """Console errors and uncaught exceptions of a page; ``allow(pattern)`` accepts an expected one."""

    def __init__(self) -> None:
        super().__init__()
        self.allowed: list[re.Pattern] = []

    def allow(self, pattern: re.Pattern) -> None:
        self.allowed.append(pattern)

    def unexpected(self) -> list[str]:
        return [m for m in self if not any(p.search(m) for p in self.allowed)]


@pytest.fixture
def page(browser, request):
    context = browser.new_context(viewport={"width": 1280, "height": 900})
    page = context.new_page()
    errors = ConsoleErrors()
    page.on("console", lambda message: errors.append(message.text) if message.type == "error" else None)
    page.on("pageerror", lambda exc: errors.append(f"uncaught: {exc}"))
    page.console_errors = errors
    yield page
    context.close()
    assert not errors.unexpected(), f"console errors on {request.node.name}: {errors.unexpected()}"


def screenshot(page: Page, name: str) -> None:
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SCREENSHOTS / f"{name}.png"), full_page=True)


def wait_for_panels(page: Page, names: list[str], timeout: float = 60_000) -> None:
    """Scrolls to each panel (a panel draws when it comes near the screen) and waits until it is drawn."""
    for name in names:
        page.locator(f"#panel-{name}").scroll_into_view_if_needed()
        expect(page.locator(f"#fig-{name}")).to_have_attribute("data-drawn", "true", timeout=timeout)


def trace_sizes(page: Page, name: str) -> list[int]:
    """For each trace of a drawn panel, the number of points it holds (x, z or the values of a 3D surface)."""
    return page.evaluate(
        """(id) => document.getElementById(id).data.map((t) => {
             const data = t.z || t.x || t.values || [];
             return Array.isArray(data) ? data.length : 0; })""",
        f"fig-{name}",
    )


def assert_panels_have_data(page: Page, names: list[str]) -> None:
    for name in names:
        assert page.locator(f"#fig-{name} .main-svg").count() > 0, f"{name}: nothing drawn"
        sizes = trace_sizes(page, name)
        assert sizes and max(sizes) > 0, f"{name}: empty traces {sizes}"


def agents_at_t(page: Page) -> dict:
    return page.evaluate(
        """() => { const t = document.getElementById("fig-grid").data.find((d) => d.name === "agents at t");
                   return { x: Array.from(t.x), y: Array.from(t.y) }; }"""
    )


def test_the_form_is_labelled_and_reachable_by_keyboard(server, page):
    page.goto(server.base_url + "/")
    unlabelled = page.evaluate(
        """() => Array.from(document.querySelectorAll("input, select, textarea"))
                 .filter((e) => !e.labels || e.labels.length === 0).map((e) => e.id || e.name)"""
    )
    assert unlabelled == []
    page.locator("body").focus()
    reached = []
    for _ in range(40):
        page.keyboard.press("Tab")
        focused = page.evaluate("() => document.activeElement.id")
        reached.append(focused)
        if focused == "submit-solve":
            break
    assert reached[-1] == "submit-solve", f"tab order never reached the submit button: {reached}"
    for field in ("preset", "seed", "planner", "method", "max-iterations"):
        assert field in reached, f"{field} is not reachable by Tab: {reached}"


def test_the_form_offers_every_repair_and_defaults_to_the_api_default(server, page):
    """A run started from the dashboard is repaired as a POST /solve without a config would be (it was CBS)."""
    from typing import get_args

    from app.core.models import SolveConfig

    page.goto(server.base_url + "/")
    offered = page.locator("#repair option").evaluate_all("(options) => options.map((o) => o.value)")
    assert offered == list(get_args(SolveConfig.model_fields["repair"].annotation))
    expect(page.locator("#repair")).to_have_value(SolveConfig().repair)


def test_bad_input_shows_the_field_and_the_problem(server, page):
    page.console_errors.allow(FAILED_REQUEST)  # the browser logs the 422 answer itself
    page.goto(server.base_url + "/")
    page.check("#source-instance")
    page.fill("#instance-json", "{not json")
    page.click("#submit-solve")
    expect(page.locator("#solve-error")).to_contain_text("instance: not valid JSON")
    bad = {"grid": {"width": 4, "height": 4}, "horizon": 8, "agents": [{"id": "r0", "start": [9, 0], "goal": [1, 1]}]}
    page.fill("#instance-json", json.dumps(bad))
    page.click("#submit-solve")
    expect(page.locator("#solve-error")).to_contain_text("instance.agents.0.start")
    expect(page.locator("#solve-error")).to_contain_text("outside")
    screenshot(page, "runs-bad-input")
    page.check("#source-preset")
    page.fill("#max-iterations", "0")
    page.click("#submit-solve")
    expect(page.locator("#solve-error")).to_contain_text("max_iterations")


def test_solve_from_the_form_and_see_every_panel(server, page):
    page.goto(server.base_url + "/")
    expect(page.locator("#runs")).to_contain_text("No runs yet")
    page.select_option("#preset", "hard")
    page.fill("#seed", "3")
    page.fill("#max-iterations", "4")
    page.fill("#noise", "0.5")
    page.click("#submit-solve")
    link = page.locator("#solve-status a")
    expect(link).to_be_visible()
    run_url = link.get_attribute("href")
    job_id = run_url.rsplit("/", 1)[-1]
    expect(page.locator(f'tr[data-job="{job_id}"]')).to_be_visible()

    # Open the run at once: the page follows the job's events until it has finished.
    link.click()
    expect(page.locator("#job-status")).to_have_text("succeeded", timeout=60_000)
    wait_for_panels(page, PANELS)
    assert_panels_have_data(page, PANELS)
    # a finished run opens on its final plan, and the banner says how it got conflict-free
    expect(page.locator("#iteration")).to_have_value("final")
    expect(page.locator("#iteration option[value=final]")).to_contain_text("final plan")
    expect(page.locator("#badge")).to_contain_text(re.compile(r"^(CONVERGED|REPAIRED)"))
    expect(page.locator("#iteration-info")).to_contain_text("the final joint plan: iteration")
    assert page.locator("#iteration option").count() >= 2
    expect(page.locator("#stat-planner-calls .v")).not_to_have_text("0")  # the built-in planner's calls, no tokens
    expect(page.locator("#stat-tokens .v")).to_have_text("0 / 0")
    expect(page.locator("#planner-calls details").first).to_be_visible()
    screenshot(page, "run")

    # Move the grid's timestep slider to its end: the agents' markers move.
    before = agents_at_t(page)
    rail = page.locator("#fig-grid .slider-rail-touch-rect")
    box = rail.bounding_box()
    rail.click(position={"x": box["width"] - 2, "y": box["height"] / 2})
    expect(page.locator("#fig-grid .slider-group text.slider-label").first).not_to_have_text("t = 0")
    page.wait_for_function(
        """(before) => { const t = document.getElementById("fig-grid").data.find((d) => d.name === "agents at t");
                         return JSON.stringify(Array.from(t.x)) !== JSON.stringify(before.x)
                             || JSON.stringify(Array.from(t.y)) !== JSON.stringify(before.y); }""",
        arg=before,
    )
    assert agents_at_t(page) != before
    page.locator("#panel-grid").screenshot(path=str(SCREENSHOTS / "run-grid-end.png"))

    page.goto(server.base_url + "/")
    expect(page.locator(f'tr[data-job="{job_id}"] .pill').first).to_have_text("succeeded")
    screenshot(page, "runs")
    page.go_back()
    wait_for_panels(page, PANELS)

    # Another iteration, when there is one, draws again.
    options = page.locator("#iteration option")
    if options.count() > 1:
        first = options.first.get_attribute("value")
        page.select_option("#iteration", first)
        wait_for_panels(page, PANELS)
        assert_panels_have_data(page, PANELS)


def test_analyze_a_pasted_plan(server, page):
    page.goto(server.base_url + "/dashboard/analyze")
    expect(page.locator("#empty")).to_be_visible()
    page.click("#load-example")
    page.click("#submit-analyze")
    expect(page.locator("#stat-cc")).to_be_visible(timeout=30_000)
    drawn = [name for name in PANELS if name != "convergence"]
    wait_for_panels(page, drawn)
    assert_panels_have_data(page, drawn)
    expect(page.locator("#stat-conflicts .v")).not_to_have_text("0")
    expect(page.locator("#fig-convergence")).to_contain_text("no iterations")
    screenshot(page, "analyze")

    # Plans alone: the scores and every panel but the grid, which says it needs the instance.
    page.fill("#plan-json", json.dumps({"plans": [["move-E", "move-E", "wait"], ["move-W", "wait", "move-N"]]}))
    page.click("#submit-analyze")
    expect(page.locator("#stat-conflicts")).to_contain_text("needs the instance", timeout=30_000)
    expect(page.locator("#fig-grid")).to_contain_text("needs the instance")
    wait_for_panels(page, ["plan_matrix", "rank_curve", "residual"])
    screenshot(page, "analyze-plans-only")


def test_an_unknown_run_says_so(server, page):
    page.console_errors.allow(FAILED_REQUEST)
    page.goto(server.base_url + "/dashboard/jobs/does-not-exist")
    expect(page.locator("#job-error")).to_contain_text("There is no run does-not-exist")


def test_the_run_page_resumes_its_event_stream_with_last_event_id(server, page):
    import httpx

    slow = {"preset": "very-hard", "config": {"max_iterations": 50, "noise": 1.0, "repair": "none"}}
    with httpx.Client(base_url=server.base_url, timeout=30) as client:
        busy = [client.post("/solve", json=slow).json()["job_id"] for _ in range(2)]  # every slot taken
        job_id = client.post("/solve", json={"preset": "easy"}).json()["job_id"]  # so this one waits
        sent: list[str | None] = []

        def first_stream_breaks_after_one_event(route):
            sent.append(route.request.headers.get("last-event-id"))
            if len(sent) == 1:  # a stream that ends early, as a dropped connection does
                route.fulfill(
                    status=200,
                    headers={"content-type": "text/event-stream"},
                    body='event: iteration\nid: 1\ndata: {"index": 1}\n\n',
                )
            else:
                route.continue_()

        page.route("**/jobs/*/events", first_stream_breaks_after_one_event)
        try:
            page.goto(f"{server.base_url}/dashboard/jobs/{job_id}")
            for _ in range(600):
                if len(sent) >= 2:
                    break
                page.wait_for_timeout(100)
        finally:
            for other in (job_id, *busy):
                client.post(f"/jobs/{other}/cancel")
    assert sent[:2] == [None, "1"]


def grid_trace_names(page: Page) -> list[str]:
    return page.evaluate("() => document.getElementById('fig-grid').data.map((t) => t.name)")


def solved_job(server, page: Page, body: dict) -> dict:
    import httpx

    with httpx.Client(base_url=server.base_url, timeout=30) as client:
        job_id = client.post("/solve", json=body).json()["job_id"]
        for _ in range(600):
            job = client.get(f"/jobs/{job_id}").json()
            if job["status"] in ("succeeded", "failed"):
                break
            page.wait_for_timeout(100)
    assert job["status"] == "succeeded", job.get("error")
    return job


def loaded_scripts(page: Page) -> list[str]:
    return page.evaluate(
        "() => performance.getEntriesByType('resource').map((r) => new URL(r.name).pathname)"
        ".filter((p) => p.startsWith('/static/vendor/'))"
    )


def test_the_3d_panel_loads_its_bundle_when_scrolled_to_and_draws(server, page):
    job = solved_job(server, page, {"preset": "hard", "seed": 5, "config": {"max_iterations": 2}})
    page.goto(f"{server.base_url}/dashboard/jobs/{job['id']}")
    wait_for_panels(page, ["grid"])
    assert loaded_scripts(page) == ["/static/vendor/plotly-2d.min.js"]  # the 2D bundle only, at first
    expect(page.locator("#fig-tensor_3d")).not_to_have_attribute("data-drawn", "true")
    wait_for_panels(page, ["tensor_3d"])
    assert "/static/vendor/plotly-3d.min.js" in loaded_scripts(page)
    assert page.locator("#fig-tensor_3d canvas").count() > 0  # a WebGL scene
    slabs = page.evaluate("""() => document.getElementById('fig-tensor_3d').data.filter((t) => t.type === 'surface')
                               .map((t) => [...new Set(t.text.flat().filter(Boolean))])""")
    assert slabs == [[a["id"] for a in job["instance"]["agents"]]]  # every agent's slab, in one surface
    # the 2D panels next to it are still drawn by the other bundle, and picking an agent redraws both kinds
    aid = job["instance"]["agents"][1]["id"]
    page.locator("#agent").scroll_into_view_if_needed()
    page.fill("#agent", aid)
    page.press("#agent", "Enter")
    wait_for_panels(page, ["tensor_3d", "residual"])
    page.wait_for_function(
        """(aid) => document.getElementById('fig-tensor_3d').data
                                .some((t) => t.type === 'surface' && t.name === aid)""",
        arg=aid,
    )
    page.locator("#panel-tensor_3d").screenshot(path=str(SCREENSHOTS / "run-tensor-3d-highlighted.png"))


def test_search_an_agent_see_it_highlighted_the_heat_map_and_the_action_legend(server, page):
    job = solved_job(server, page, {"preset": "hard", "seed": 3, "config": {"max_iterations": 2, "noise": 1.0}})
    job_id = job["id"]
    agents = [a["id"] for a in job["instance"]["agents"]]
    aid = agents[1]

    page.goto(f"{server.base_url}/dashboard/jobs/{job_id}")
    wait_for_panels(page, ["grid"])
    assert f"{aid} path" not in grid_trace_names(page)
    assert page.locator("#agent-ids option").count() == len(agents)

    # an id that is not in the run is refused on the page, naming it
    page.fill("#agent", "nobody")
    page.press("#agent", "Enter")
    expect(page.locator("#agent-info")).to_contain_text('No agent "nobody"')
    expect(page.locator("#agent")).to_have_attribute("aria-invalid", "true")

    page.fill("#agent", aid)
    page.press("#agent", "Enter")
    expect(page.locator("#agent-info")).to_contain_text(f"{aid} highlighted")
    page.wait_for_function(
        "(aid) => document.getElementById('fig-grid').data.some((t) => t.name === `${aid} path`)", arg=aid
    )
    dimmed = page.evaluate("""() => document.getElementById('fig-grid').data
                                 .filter((t) => t.mode === 'lines' && t.legendgroup !== 'highlight')
                                 .map((t) => t.opacity)""")
    assert dimmed and max(dimmed) < 0.2, dimmed
    assert page.locator("#fig-grid .scatterlayer .trace").count() >= len(dimmed)
    assert f"agent={aid}" in page.url
    page.locator("#panel-grid").screenshot(path=str(SCREENSHOTS / "run-grid-highlighted.png"))

    # the heat map of where conflicts happened, the highlighted agent's only
    wait_for_panels(page, ["conflict_heatmap"])
    cells = page.evaluate("""() => { const t = document.getElementById('fig-conflict_heatmap').data
                                       .find((d) => d.name === 'conflicts per cell');
                                     return t.z.flat().filter((v) => v).reduce((a, b) => a + b, 0); }""")
    assert cells > 0
    assert page.locator("#fig-conflict_heatmap .hm image, #fig-conflict_heatmap .heatmaplayer image").count() >= 1
    page.locator("#panel-conflict_heatmap").screenshot(path=str(SCREENSHOTS / "run-conflict-heatmap.png"))

    # the plan matrix names every action in its legend and outlines the agent's row
    wait_for_panels(page, ["plan_matrix"])
    legend = page.locator("#fig-plan_matrix .legend")
    for action in ("move-N", "move-S", "move-E", "move-W", "pick-up", "put-down", "wait"):
        expect(legend).to_contain_text(action)
    page.wait_for_function("() => (document.getElementById('fig-plan_matrix').layout.shapes || []).length > 0")
    page.locator("#panel-plan_matrix").screenshot(path=str(SCREENSHOTS / "run-plan-matrix-legend.png"))

    # a shared link opens with the agent highlighted; Clear removes the highlight everywhere
    page.goto(f"{server.base_url}/dashboard/jobs/{job_id}?agent={aid}")
    wait_for_panels(page, ["grid"])
    expect(page.locator("#agent")).to_have_value(aid)
    assert f"{aid} path" in grid_trace_names(page)
    page.click("#agent-clear")
    page.wait_for_function(
        "(aid) => !document.getElementById('fig-grid').data.some((t) => t.name === `${aid} path`)", arg=aid
    )
    assert "agent=" not in page.url


def test_a_highlighted_agent_off_screen_on_a_large_map_is_scrolled_into_view(server, page):
    # 200 x 200 cells at 12 pixels each: the grid is far wider and taller than the window
    far = [190, 190]
    instance = {
        "name": "large",
        "grid": {"width": 200, "height": 200, "obstacles": []},
        "horizon": 4,
        "agents": [{"id": "near", "start": [0, 0], "goal": [2, 0]}, {"id": "far", "start": far, "goal": [192, 190]}],
    }
    job = solved_job(server, page, {"instance": instance, "config": {"max_iterations": 1}})
    page.goto(f"{server.base_url}/dashboard/jobs/{job['id']}")
    wait_for_panels(page, ["grid"])
    on_screen = """() => { const plot = document.getElementById('fig-grid');
        const trace = plot.data.find((t) => t.name === 'far path');
        const l = plot._fullLayout;
        const box = plot.getBoundingClientRect();
        const x = box.left - plot.scrollLeft + l.xaxis._offset + l.xaxis.l2p(trace.x[0]);
        const y = box.top + l.yaxis._offset + l.yaxis.l2p(trace.y[0]);
        return x >= box.left && x <= box.left + plot.clientWidth && y >= 0 && y <= window.innerHeight; }"""
    page.fill("#agent", "far")
    page.press("#agent", "Enter")
    page.wait_for_function("() => document.getElementById('fig-grid').data.some((t) => t.name === 'far path')")
    page.wait_for_function(on_screen)
    page.locator("#panel-grid").screenshot(path=str(SCREENSHOTS / "run-grid-large-map-revealed.png"))


HEAD_ON = {
    "name": "head-on",
    "grid": {"width": 5, "height": 5, "obstacles": []},
    "horizon": 12,
    "agents": [{"id": "r0", "start": [0, 2], "goal": [4, 2]}, {"id": "r1", "start": [4, 2], "goal": [0, 2]}],
}


def test_a_repaired_run_offers_its_final_plan_as_the_repairs(server, page):
    """One loop iteration leaves the head-on collision to the repair. The page read a `repaired` field the job
    does not have (it is in its summary): the final plan was offered as 'iteration 1' and not called repaired."""
    job = solved_job(server, page, {"instance": HEAD_ON, "config": {"max_iterations": 1}})
    assert job["summary"]["repaired"] and "repaired" not in job
    page.goto(f"{server.base_url}/dashboard/jobs/{job['id']}")
    wait_for_panels(page, ["grid"])
    expect(page.locator("#iteration")).to_have_value("final")
    expect(page.locator("#iteration option[value=final]")).to_have_text("final plan (after repair)")
    expect(page.locator("#iteration-info")).to_have_text("the final joint plan: iteration 1's, repaired")


def test_the_agents_a_repair_changed_are_counted_past_twenty(server, page):
    """A 200-agent repair that changes every agent listed all 200 ids above the panels."""
    job = solved_job(server, page, {"instance": HEAD_ON, "config": {"max_iterations": 1}})
    changed = job["repair"]["changed_agents"]
    page.goto(f"{server.base_url}/dashboard/jobs/{job['id']}")
    expect(page.locator("#repair-text")).to_contain_text(f"changed {', '.join(changed)};")
    many = page.evaluate("() => agentList(Array.from({ length: 200 }, (_, i) => `a${i}`))")
    assert many.startswith("200 agents (a0, a1,") and many.endswith("a19, …)") and "a20" not in many
    assert page.evaluate("() => agentList([])") == "no agent"


def test_a_conflict_free_run_with_tasks_left_undone_says_so_in_its_banner(server, page):
    """The head-on pair with a horizon of exactly their distance: the repair removes the collision, one agent
    cannot arrive in time. The banner said 'the loop left conflicts; repair removed them' and nothing more."""
    short = {**HEAD_ON, "horizon": 4}
    job = solved_job(server, page, {"instance": short, "config": {"max_iterations": 1, "repair_time_limit": 10}})
    assert job["summary"]["conflicts"] == 0 and not job["summary"]["success"]
    page.goto(f"{server.base_url}/dashboard/jobs/{job['id']}")
    expect(page.locator("#badge")).to_contain_text("repair removed them; not every task is done")
    wait_for_panels(page, ["grid"])
    badge = page.evaluate("() => document.getElementById('fig-grid').layout.annotations[0].text")
    assert "0 conflicts · 1 of 2 tasks not done" in badge


def test_start_a_solve_from_movingai_files(server, page):
    movingai = REPO_ROOT / "app" / "data" / "movingai"
    page.goto(server.base_url + "/")
    page.check("#source-movingai")
    expect(page.locator("#movingai-fields")).to_be_visible()
    page.click("#submit-solve")  # no files chosen yet: the page names the field
    expect(page.locator("#solve-error")).to_contain_text("map: choose the .map file")
    page.set_input_files("#movingai-map", str(movingai / "random-32-32-20.map"))
    page.set_input_files("#movingai-scen", str(movingai / "random-32-32-20-random-1.scen"))
    page.fill("#movingai-agents", "6")
    page.fill("#max-iterations", "1")
    page.click("#submit-solve")
    link = page.locator("#solve-status a")
    expect(link).to_be_visible(timeout=30_000)
    job_id = link.get_attribute("href").rsplit("/", 1)[-1]
    expect(page.locator(f'tr[data-job="{job_id}"]')).to_contain_text("random-32-32-20-random-1")
    expect(page.locator(f'tr[data-job="{job_id}"]')).to_contain_text("6 agents")


# What the crowd grid's canvas shows: the timestep, the agents decoded from the timeline, the canvas's pixels that
# are painted (and the image), and how many agents are in another cell at t than at t = 0.
CROWD_DRAWN = """() => {
  const plot = document.getElementById("fig-grid"), state = plot._timeline;
  const canvas = plot.querySelector("canvas.crowd");
  const pixels = canvas.getContext("2d").getImageData(0, 0, canvas.width, canvas.height).data;
  let painted = 0;
  for (let k = 3; k < pixels.length; k += 4) painted += pixels[k] > 0;
  let moved = 0;
  for (let i = 0; i < state.n; i++) {
    const k = state.t * state.n + i;
    moved += state.xs[k] !== state.xs[i] || state.ys[k] !== state.ys[i];
  }
  return { t: state.t, agents: state.n, painted, moved, image: canvas.toDataURL() };
}"""


@pytest.fixture(scope="module")
def crowd_job(server) -> str:
    """A finished 10,000-agent job stored through the repository (built by bench/synthetic_run.py, not solved)."""
    import sys

    from conftest import sqlite_url

    from app.service.db import make_engine
    from app.service.repository import Repository

    sys.path.insert(0, str(REPO_ROOT / "bench"))
    from synthetic_run import store_synthetic_run

    engine = make_engine(sqlite_url(server.database_path))
    try:
        return store_synthetic_run(Repository(engine), agents=10_000, horizon=60)
    finally:
        engine.dispose()


def test_a_run_of_10000_agents_shows_the_agents_at_t_and_paths_only_when_picked(server, page, crowd_job):
    page.goto(f"{server.base_url}/dashboard/jobs/{crowd_job}")
    wait_for_panels(page, ["grid"], timeout=180_000)
    shown = page.evaluate(
        """() => document.getElementById('fig-grid').data.map((t) => ({ name: t.name, type: t.type,
             visible: t.visible === undefined ? true : t.visible, points: (t.x || []).length }))"""
    )
    by_name = {t["name"]: t for t in shown}
    lines = [t for t in shown if t["name"].endswith(" paths")]  # the most delayed, those in conflicts
    assert len(lines) == 2 and all(t["visible"] == "legendonly" for t in lines)  # no tangle of 10,000 paths
    assert "agents at t" in by_name and "collisions at t" in by_name  # legend entries: the canvas draws them
    page.locator("#panel-grid").screenshot(path=str(SCREENSHOTS / "crowd-grid.png"))

    # the agents at t are drawn on the canvas over the map, from the figure's timeline: a step of the time
    # slider redraws them where the timeline puts them at that t
    drawn = page.evaluate(CROWD_DRAWN)
    assert drawn["t"] == 0 and drawn["agents"] == 10_000 and drawn["painted"] > 0
    slider = page.locator("#panel-grid .timeline-controls input[type=range]")
    slider.focus()
    for _ in range(5):
        slider.press("ArrowRight")
    expect(page.locator("#panel-grid .timeline-controls output")).to_have_text("t = 5")
    # while the grid moves through time, the other panels wait to be drawn (a draw holds the page for a while,
    # and a step made meanwhile would wait for it); the grid itself does not wait
    first_done = page.evaluate(
        """async () => {
          const grid = document.getElementById("fig-grid"), other = document.getElementById("fig-residual");
          const range = grid.parentElement.querySelector(".timeline-controls input");
          range.value = "6";
          range.dispatchEvent(new Event("input"));
          range.value = "5";
          range.dispatchEvent(new Event("input"));
          const timer = (ms) => new Promise((resolve) => setTimeout(() => resolve("timer"), ms));
          const own = await Promise.race([readerPaused(grid).then(() => "grid"), timer(0)]);
          const panel = await Promise.race([readerPaused(other).then(() => "panel"), timer(READER_PAUSE_MS / 2)]);
          const later = await Promise.race([readerPaused(other).then(() => "panel"), timer(READER_PAUSE_MS * 3)]);
          return [own, panel, later];
        }"""
    )
    assert first_done == ["grid", "timer", "panel"]
    moved = page.evaluate(CROWD_DRAWN)
    assert moved["t"] == 5 and moved["image"] != drawn["image"] and moved["moved"] > 0
    paths = httpx.get(f"{server.base_url}/jobs/{crowd_job}/plans", params={"format": "paths", "limit": 50}).json()
    at_5 = page.evaluate(
        "() => { const s = document.getElementById('fig-grid')._timeline; "
        "return Array.from({ length: 50 }, (_, i) => [s.xs[5 * s.n + i], s.ys[5 * s.n + i]]); }"
    )
    assert at_5 == [cells[5] for cells in paths["plans"].values()]  # where the simulator has them at t = 5

    # an agent on the canvas shows its id when hovered, and a click on it picks it
    where = page.evaluate(
        """() => { const plot = document.getElementById("fig-grid"), s = plot._timeline, scale = mapScale(plot, {});
                   const box = plot.querySelector(".svg-container").getBoundingClientRect();
                   return { x: box.left + scale.px(s.xs[5 * s.n + 7]), y: box.top + scale.py(s.ys[5 * s.n + 7]) }; }"""
    )
    page.mouse.move(where["x"], where["y"])
    expect(page.locator("#fig-grid .crowd-tip")).to_contain_text("a7 at")
    page.mouse.click(where["x"], where["y"])
    expect(page.locator("#agent")).not_to_have_value("")
    page.locator("#panel-grid").screenshot(path=str(SCREENSHOTS / "crowd-grid-t5.png"))

    # picking an agent draws its path, and only its
    page.fill("#agent", "a5000")
    page.press("#agent", "Enter")
    page.wait_for_function(
        "() => document.getElementById('fig-grid').data.some((t) => t.name === 'a5000 path')", timeout=120_000
    )
    page.locator("#panel-grid").screenshot(path=str(SCREENSHOTS / "crowd-grid-picked.png"))
    for name in ("plan_matrix", "residual"):
        wait_for_panels(page, [name], timeout=180_000)
        rows = page.evaluate(f"() => document.getElementById('fig-{name}').data[0].y.length")
        assert rows <= 200, f"{name}: {rows} rows"  # blocks of agents, not 10,000 rows
        page.locator(f"#panel-{name}").screenshot(path=str(SCREENSHOTS / f"crowd-{name}.png"))


def test_plans_from_the_fallback_show_an_amber_badge_in_the_banner_and_the_run_list(tmp_path, page):
    """An LLM that never answers with a plan: the run is conflict-free (everyone waits), and the page must not
    say CONVERGED alone over plans the planner did not make."""
    from openai_server import OpenAIServer

    with OpenAIServer(lambda request: "I would rather not.") as llm:
        env = {"OPENAI_BASE_URL": llm.base_url, "OPENAI_API_KEY": "sk-test-key", "TENSORCOORD_LLM_MODEL": "test-model"}
        live = LiveServer(tmp_path / "fallback.db", env=env).start()
        try:
            config = {"planner": "openai", "max_iterations": 1, "repair": "none", "llm": {"retries": 0}}
            job = solved_job(live, page, {"preset": "easy", "config": config})
            assert job["usage"]["planner_fallbacks"] == job["usage"]["planner_calls"] == 2
            page.goto(f"{live.base_url}/dashboard/jobs/{job['id']}")
            expect(page.locator("#badge")).to_contain_text("CONVERGED")
            expect(page.locator("#fallback-badge")).to_have_text("2 of 2 plans from the fallback")
            assert page.locator("#fallback-badge").get_attribute("title") == "planner errors: invalid_answer 2"
            page.goto(f"{live.base_url}/")
            row = page.locator(f"#runs-table tr[data-job='{job['id']}']")
            expect(row.locator(".pill.fallback")).to_have_text("2 of 2 plans from the fallback")
        finally:
            live.stop()
