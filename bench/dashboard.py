"""Benchmark of the dashboard of a 200-agent run, as a new user would open it.

1. A stored run: ``random-32-32-20`` with the first 200 agents of its ``random-1`` scenario, solved through the
   service (a real server process on loopback; the built-in planner, a few loop iterations, then repair).
2. Every figure endpoint of that run (``iteration=1`` and ``iteration=final``, with and without an agent
   highlighted), one request at a time: the first request of each and the median of ``--repeats`` more.
   Goal: each figure at most 300 ms. The baseline measured in the same run is what a figure request cost when
   figures recomputed the analysis: the core ``analyze`` of the same final plans in this process.
3. The run page in headless Chromium (Playwright, ``/usr/bin/chromium``), ``--loads`` times: the time until
   the grid is drawn and the agent search works (usable; goal at most 3 s), until every panel on the first
   screen is drawn, until each further panel is drawn once scrolled to, and until a searched agent is
   highlighted on the grid. Screenshots go to ``artifacts/bench-dashboard/`` (not committed).
4. Where the time to usable goes, per load (median over the loads): the HTML, the page's own scripts, the
   Plotly.js bundles (download, then evaluation: parse, compile and run of the bundle's top level), the
   API requests (job, iterations, figure index; the grid figure; what else was in flight meanwhile),
   ``Plotly.react`` of the grid, and the main thread's long tasks (over 50 ms). Measured from the page's
   navigation, resource and long-task timings and by wrapping each Plotly.js bundle as it is defined: nothing
   in the page itself is changed for it.

5. The timestep animation of the grid: ``--steps`` steps of its time slider as a reader makes them (the crowd
   view's range input moved, else a press on the Plotly slider's rail) and as Play makes them, each timed from
   the input until the browser has painted it. Goal: at most 100 ms a step of the slider.
6. Where a figure's server time goes (in this process, nothing kept from before): reading from the database,
   decoding, building the figure, encoding its JSON and compressing it; and each panel's ``Plotly.react`` in the
   browser.

With ``--synthetic N``, the run is a stored job of N agents built without solving (``bench/synthetic_run.py``:
seeded walks on a 256 x 160 warehouse, the real simulator and Tucker, a stand-in CP part), written through the
repository; there the goal of each figure is at most 1 s. It writes ``bench_dashboard_<N>.json`` and ``.md``.

Writes ``docs/results/bench_dashboard.json`` and ``docs/results/bench_dashboard.md`` (with the machine's load
average: the numbers are wall times on a shared machine).

    python bench/dashboard.py [--map random-32-32-20] [--agents 200] [--iterations 2] [--repeats 5] [--loads 3]
    python bench/dashboard.py --synthetic 10000 [--horizon 100] [--repeats 3] [--loads 1]
"""

from __future__ import annotations

import argparse
import gzip
import json
import os
import re
import signal
import statistics
import sys
import tempfile
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from service import start_server
from synthetic_run import store_synthetic_run

from app.core.instances import load_shipped_movingai
from app.core.models import SolveConfig
from app.core.tensor.analysis import analyze
from app.service import compute, figures
from app.service.db import make_engine, upgrade_database
from app.service.repository import Repository
from app.service.settings import Settings

RESULTS = ROOT / "docs" / "results" / "bench_dashboard.json"
REPORT = ROOT / "docs" / "results" / "bench_dashboard.md"
SCREENSHOTS = ROOT / "artifacts" / "bench-dashboard"
CHROMIUM = "/usr/bin/chromium"
FIGURE_GOAL_S = 0.300
CROWD_FIGURE_GOAL_S = 1.0  # a figure of a synthetic run of thousands of agents
STEP_GOAL_S = 0.100  # a timestep step of the grid's animation
PAGE_GOAL_S = 3.0


def stored_run(client: httpx.Client, map_name: str, agents: int, iterations: int) -> tuple[dict, float | None]:
    """A succeeded run of this map and agent count already in the database (``--database``), else a new one."""
    instance = load_shipped_movingai(map_name, agents)
    for job in client.get("/jobs", params={"limit": 100}).raise_for_status().json()["data"]:
        if job["status"] == "succeeded" and job["n_agents"] == agents and job.get("instance_name") == instance.name:
            return client.get(f"/jobs/{job['id']}").raise_for_status().json(), None
    return solved_run(client, instance, iterations)


def solved_run(client: httpx.Client, instance, iterations: int) -> tuple[dict, float]:
    agents = len(instance.agents)
    body = {"instance": instance.to_json(), "config": {"max_iterations": iterations}}
    start = time.perf_counter()
    response = client.post("/solve", json=body)
    response.raise_for_status()
    job_id = response.json()["job_id"]
    while True:
        job = client.get(f"/jobs/{job_id}").raise_for_status().json()
        if job["status"] in ("succeeded", "failed", "cancelled"):
            break
        time.sleep(1)
    if job["status"] != "succeeded":
        raise SystemExit(f"the {agents}-agent solve did not succeed: {job['status']} {job.get('error')}")
    return job, time.perf_counter() - start


def time_figures(client: httpx.Client, job: dict, names: list[str], agent: str, repeats: int) -> list[dict]:
    rows = []
    for iteration in ("1", "final"):
        for name in names:
            for highlighted in (None, agent):
                params = {"iteration": iteration, **({"agent": highlighted} if highlighted else {})}
                samples, size = [], 0
                for _ in range(repeats + 1):
                    start = time.perf_counter()
                    response = client.get(f"/jobs/{job['id']}/figures/{name}", params=params)
                    samples.append(time.perf_counter() - start)
                    response.raise_for_status()
                    size = len(response.content)
                rows.append(
                    {
                        "figure": name,
                        "iteration": iteration,
                        "agent": highlighted,
                        "first_s": samples[0],
                        "median_s": statistics.median(samples[1:]),
                        "max_s": max(samples),
                        "bytes": size,
                    }
                )
    return rows


def figure_workers_ready(client: httpx.Client, job: dict, started: float) -> float:
    """Seconds from the server's start until each figure worker has answered (start-up, which the first requests
    of the figures then do not count): a figure of no stored analysis goes to the workers in turn."""
    for _ in range(max(Settings().analysis_workers, 1)):  # the server's, read from the same environment
        client.get(f"/jobs/{job['id']}/figures/convergence").raise_for_status()
    return time.perf_counter() - started


def figure_stages(database: Path, job: dict, names: list[str], agent: str) -> list[dict]:
    """Where the server time of a figure goes, per figure of iteration 1 and of the final plans (no agent, then
    ``agent`` highlighted), in this process and with nothing kept from before (a figure worker that has not read
    the analysis): reading from the database what the route reads then (the job's row, the iterations' versions,
    the analysis fields of :func:`app.service.compute.fields_to_read`, the summaries), decoding them, building
    the figure and encoding its JSON (compressed). The same calls as the route and its worker, one after the other."""
    engine = make_engine(f"sqlite:///{database}")
    repository = Repository(engine)
    rows = []
    try:
        for iteration in ("1", "final"):
            for name in names:
                for highlighted in (None, agent):
                    compute._FIELDS.clear()
                    compute._DOCUMENTS.clear()
                    compute._stored_instance.cache_clear()
                    rows.append(_figure_stages(repository, job["id"], name, iteration, highlighted))
    finally:
        engine.dispose()
    return rows


def _figure_stages(repository: Repository, job_id: str, name: str, iteration: str, agent: str | None) -> dict:
    spec = figures.FIGURES[name]
    agent = agent if spec.highlights else None
    start = time.perf_counter()
    found = repository.figure_job(job_id)
    instance = repository.job_instance(job_id).document
    versions = repository.iteration_versions(job_id)
    final = iteration == "final"
    selected = found.job.iterations_done + 1 if final else int(iteration)
    final_key = (job_id, f"final:{found.job.attempts}:{found.job.finished_at}:{found.job.analysis_status}")
    key = (final_key if final else (job_id, versions[selected])) if spec.analysis else None
    history = sorted((number, (job_id, version)) for number, version in versions.items())
    numbers = {(job_id, version): number for number, version in versions.items()}
    numbers[final_key] = None
    texts: dict = {}
    by_analysis: dict = {}
    for job_key, version, field in compute.fields_to_read(name, agent, key, history):
        by_analysis.setdefault((job_key, version), []).append(field)
    for analysis_key, fields in by_analysis.items():
        found_texts = repository.analysis_fields(job_id, numbers[analysis_key], fields)
        texts.update({(*analysis_key, field): text for field, text in found_texts.items()})
    summaries = [s.model_dump(mode="json") for s in repository.list_iterations(job_id)] if name == "convergence" else []
    read = time.perf_counter()
    repair = found.job.repair if final else None
    with figures.garbage_collector_held():  # as the worker decodes and builds
        inputs = compute.figure_inputs(name, key, history, texts, instance, summaries, repair, selected, agent)
        decoded = time.perf_counter()
        figure = figures.build_figure(name, inputs)
        built = time.perf_counter()
        encoded_json = figures.encode_json(figure)
    document = gzip.compress(encoded_json, compresslevel=1, mtime=0)
    encoded = time.perf_counter()
    return {
        "figure": name,
        "iteration": iteration,
        "agent": agent,
        "read_s": read - start,
        "read_bytes": sum(len(t) for t in texts.values()) + len(instance),
        "decode_s": decoded - read,
        "build_s": built - decoded,
        "encode_s": encoded - built,
        "bytes": len(document),
    }


def core_analysis_seconds(job: dict) -> float:
    params = SolveConfig.model_validate(job["config"]).analysis_params().model_dump()
    start = time.perf_counter()
    analyze(job["final_plans"], job["instance"], **params)
    return time.perf_counter() - start


# Installed before any of the page's scripts: records when each Plotly.js bundle finishes evaluating (the
# moment it defines window.Plotly), each Plotly.react call per plot (start, end), when the grid's plot is
# marked drawn, and the main thread's long tasks.
TIMING_PROBE = """
(() => {
  const probe = window.__probe = { bundles: [], reacts: [], longTasks: [], gridDrawn: null };
  let current;
  Object.defineProperty(window, "Plotly", { configurable: true, get: () => current, set: (plotly) => {
    probe.bundles.push({ at: performance.now(), version: plotly && plotly.version,
                         src: document.currentScript ? document.currentScript.src : null });
    const react = plotly.react;
    plotly.react = function (gd, ...rest) {
      const entry = { id: gd && gd.id, start: performance.now(), end: null };
      probe.reacts.push(entry);
      return Promise.resolve(react.call(this, gd, ...rest)).finally(() => { entry.end = performance.now(); });
    };
    current = plotly;
  } });
  new PerformanceObserver((list) => {
    for (const task of list.getEntries()) probe.longTasks.push({ start: task.startTime, duration: task.duration });
  }).observe({ type: "longtask", buffered: true });
  new MutationObserver(() => {
    const grid = document.getElementById("fig-grid");
    if (probe.gridDrawn === null && grid && grid.dataset.drawn === "true") probe.gridDrawn = performance.now();
  }).observe(document, { subtree: true, attributes: true, attributeFilter: ["data-drawn"] });
})();
"""

TIMINGS = """() => {
  const nav = performance.getEntriesByType("navigation")[0];
  const resources = performance.getEntriesByType("resource").map((r) => ({
    path: r.name.replace(location.origin, ""), start: r.startTime, end: r.responseEnd,
    transfer: r.transferSize, body: r.decodedBodySize }));
  return { html: nav.responseEnd, domContentLoaded: nav.domContentLoadedEventEnd, now: performance.now(),
           resources, ...window.__probe };
}"""

# A panel is settled when drawn, or when it says why it cannot be (any state but "Loading…").
PANEL_SETTLED = """(n) => document.getElementById(`fig-${n}`).dataset.drawn === "true"
    || [...document.querySelectorAll(`#fig-${n} .state`)].some((s) => s.textContent !== "Loading…")"""

PANELS_DRAWN = """(names) => names.filter((n) => document.getElementById(`fig-${n}`)?.dataset.drawn === "true")"""


def time_page(base_url: str, job: dict, agent: str, loads: int, steps: int) -> dict:
    from playwright.sync_api import sync_playwright

    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    url = f"{base_url}/dashboard/jobs/{job['id']}"
    runs = []
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(
            executable_path=CHROMIUM, headless=True, args=["--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"]
        )
        try:
            for load in range(loads):
                runs.append(_one_load(browser, url, agent, steps, screenshots=load == loads - 1))
        finally:
            browser.close()
    keys = [k for k, v in runs[0].items() if isinstance(v, float)]
    slider = [s for r in runs for s in r["steps"]["slider_s"]]
    play = [s for r in runs for s in r["steps"]["play_s"]]
    median = {k: statistics.median(r[k] for r in runs) for k in keys}
    panels = {name: _median([r["panels_s"][name] for r in runs]) for name in runs[0]["panels_s"]}
    reacts = {name: _median([r["react_ms"].get(name) for r in runs]) for name in runs[0]["panels_s"]}
    return {
        "loads": runs,
        "median": median,
        "panels_median_s": panels,
        "react_median_ms": reacts,
        "first_screen": runs[0]["first_screen"],
        "breakdown_median": median_breakdown(runs),
        "step_median_s": statistics.median(slider),
        "step_max_s": max(slider),
        "play_step_median_s": statistics.median(play),
        "play_step_max_s": max(play),
        "steps": len(slider),
    }


def screenshot(page, name: str, path: Path) -> None:
    """A screenshot of one panel for the reader; a panel still settling after 20 s is left out, not fatal."""
    from playwright.sync_api import Error

    try:
        page.locator(f"#panel-{name}").screenshot(path=str(path), timeout=20_000)
    except Error as exc:
        print(f"  no screenshot of {name}: {str(exc).splitlines()[0]}")


def _one_load(browser, url: str, agent: str, steps: int, screenshots: bool) -> dict:
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    context = browser.new_context(viewport={"width": 1280, "height": 900})
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.add_init_script(TIMING_PROBE)
    try:
        load_average_1min = os.getloadavg()[0]
        start = time.perf_counter()
        page.goto(url)
        page.wait_for_function(
            "() => document.getElementById('fig-grid')?.dataset.drawn === 'true'"
            " && document.querySelectorAll('#agent-ids option').length > 0",
            timeout=120_000,
        )
        usable = time.perf_counter() - start
        breakdown = usable_breakdown(page.evaluate(TIMINGS))
        names = page.evaluate("() => PANELS.map((p) => p.name)")
        first_screen = page.evaluate(
            """(names) => names.filter((n) => {
            const box = document.getElementById(`panel-${n}`).getBoundingClientRect();
            return box.top < window.innerHeight; })""",
            names,
        )
        page.wait_for_function(
            f"(names) => ({PANELS_DRAWN})(names).length === names.length", arg=first_screen, timeout=120_000
        )
        first_screen_s = time.perf_counter() - start
        if screenshots:
            screenshot(page, "grid", SCREENSHOTS / "grid.png")
        page.locator("#panel-grid").scroll_into_view_if_needed()
        steps_s = time_steps(page, steps)
        for kind, values in steps_s.items():
            print(f"  grid steps, {kind} (ms): {', '.join(f'{v * 1e3:.0f}' for v in values)}")
        if screenshots:
            screenshot(page, "grid", SCREENSHOTS / "grid-stepped.png")
        panels = {}
        for name in names:
            scrolled = time.perf_counter()
            try:
                page.locator(f"#panel-{name}").scroll_into_view_if_needed(timeout=120_000)
                page.wait_for_function(PANEL_SETTLED, arg=name, timeout=120_000)
                panels[name] = time.perf_counter() - scrolled
            except PlaywrightTimeout:  # reported as not drawn within 120 s, the rest still measured
                print(f"  {name} was not drawn within 120 s of scrolling to it")
                panels[name] = None
                continue
            if screenshots:
                screenshot(page, name, SCREENSHOTS / f"{name}.png")
        all_panels_s = time.perf_counter() - start
        reacts = page.evaluate("() => window.__probe.reacts")
        react_ms = {}
        for entry in reacts:  # each panel's first draw
            name = (entry["id"] or "").removeprefix("fig-")
            if name in names and name not in react_ms and entry["end"] is not None:
                react_ms[name] = entry["end"] - entry["start"]
        page.locator("#agent").scroll_into_view_if_needed()
        picked = time.perf_counter()
        page.fill("#agent", agent)
        page.press("#agent", "Enter")
        page.wait_for_function(
            "(aid) => document.getElementById('fig-grid').data.some((t) => t.name === `${aid} path`)",
            arg=agent,
            timeout=120_000,
        )
        highlight_s = time.perf_counter() - picked
        if screenshots:
            screenshot(page, "grid", SCREENSHOTS / "grid-highlighted.png")
        if errors:
            raise SystemExit(f"the page raised: {errors}")
        return {
            "usable_s": usable,
            "first_screen_s": first_screen_s,
            "all_panels_scrolled_s": all_panels_s,
            "highlight_s": highlight_s,
            "steps": steps_s,
            "panels_s": panels,
            "react_ms": react_ms,
            "first_screen": first_screen,
            "breakdown": breakdown,
            "load_average_1min": load_average_1min,
        }
    finally:
        context.close()


# Steps of the grid's time slider as a reader makes them, timed from the input until two animation frames later
# (the step painted): the crowd view's range input moved to t (an input event), else a press on the Plotly
# slider's rail at step t; and the same steps as Play makes them. Each step's t is read back from the page.
TIME_STEPS = """async (steps) => {
  const plot = document.getElementById("fig-grid");
  const painted = () => new Promise((resolve) => requestAnimationFrame(() => requestAnimationFrame(resolve)));
  const range = plot.parentElement.querySelector(".timeline-controls input");
  const shown = () => plot._timeline ? plot._timeline.t : Number(plot._fullLayout.sliders[0].active);
  const move = (t) => {
    if (range) {
      range.value = String(t);
      range.dispatchEvent(new Event("input", { bubbles: true }));
      return;
    }
    const tick = plot.querySelectorAll(".slider-group .slider-tick-rect")[t].getBoundingClientRect();
    const box = plot.querySelector(".slider-rail-touch-rect").getBoundingClientRect();
    const at = { clientX: tick.left + tick.width / 2, clientY: box.top + box.height / 2, bubbles: true, view: window };
    plot.querySelector(".slider-rail-touch-rect").dispatchEvent(new MouseEvent("mousedown", at));
    window.dispatchEvent(new MouseEvent("mouseup", at));
  };
  const slider = [], play = [], reached = [];
  for (const t of steps) {
    const start = performance.now();
    move(t);
    await painted();
    slider.push(performance.now() - start);
    reached.push(shown());
  }
  for (const t of steps) {
    const start = performance.now();
    if (plot._timeline) showTimestep(plot, t);
    else await plotInstance.get(plot).animate(plot, [String(t)], { mode: "immediate",
      frame: { duration: 0, redraw: false }, transition: { duration: 0 } });
    await painted();
    play.push(performance.now() - start);
  }
  return { slider, play, reached };
}"""

STEP_COUNT = """() => { const plot = document.getElementById("fig-grid");
  return plot._timeline ? plot._timeline.steps : plot.layout.sliders[0].steps.length; }"""


def time_steps(page, steps: int) -> dict[str, list]:
    """Seconds of each of ``steps`` steps of the grid's slider (by a press on the rail, and as Play moves it),
    from t = 1 on (wrapping around), and the t each press reached."""
    count = page.evaluate(STEP_COUNT)
    wanted = [1 + k % (count - 1) for k in range(steps)]
    timed = page.evaluate(TIME_STEPS, wanted)
    if timed["reached"] != wanted:
        raise SystemExit(f"the slider's presses reached t = {timed['reached']}, not {wanted}")
    return {"slider_s": [ms / 1e3 for ms in timed["slider"]], "play_s": [ms / 1e3 for ms in timed["play"]]}


def usable_breakdown(timings: dict) -> list[dict]:
    """The steps between navigation and a usable page, in page-clock milliseconds: where each starts and ends,
    and the bytes it moved (transferred, decoded)."""
    resources = timings["resources"]

    def step(name: str, start: float | None, end: float | None, entries: list[dict] = (), note: str = "") -> dict:
        return {
            "step": name,
            "start_ms": start,
            "end_ms": end,
            "ms": None if start is None or end is None else end - start,
            "transfer_bytes": sum(r["transfer"] for r in entries),
            "body_bytes": sum(r["body"] for r in entries),
            "note": note,
        }

    def span(name: str, entries: list[dict], note: str = "") -> dict:
        if not entries:
            return step(name, None, None)
        return step(name, min(r["start"] for r in entries), max(r["end"] for r in entries), entries, note)

    path_of = lambda r: r["path"].split("?")[0]  # noqa: E731
    own = [r for r in resources if r["path"].startswith(("/static/js/", "/static/css/"))]
    rows = [step("HTML page", 0.0, timings["html"]), span(f"the page's scripts and style ({len(own)} files)", own)]
    for bundle in (r for r in resources if r["path"].startswith("/static/vendor/")):
        name = bundle["path"].rsplit("/", 1)[-1]
        rows.append(span(f"download {name}", [bundle]))
        evaluated = next((b["at"] for b in timings["bundles"] if (b["src"] or "").endswith(bundle["path"])), None)
        rows.append(step(f"evaluate {name} (download end to defined)", bundle["end"], evaluated))
    rows.append(step("DOMContentLoaded", None, timings["domContentLoaded"]))
    first = [r for r in resources if re.fullmatch(r"/jobs/[^/]+(/iterations|/figures)?", path_of(r))]
    rows.append(span(f"job, iterations, figure index ({len(first)} requests)", first))
    grid = [r for r in resources if path_of(r).endswith("/figures/grid")][:1]
    meanwhile = [
        r
        for r in resources
        if grid
        and r is not grid[0]
        and r["start"] < grid[0]["end"]
        and r["end"] > grid[0]["start"]
        and r["path"].startswith("/jobs/")
    ]
    rows.append(span("grid figure request", grid))
    rows.append(
        span(
            f"other API requests in flight meanwhile ({len(meanwhile)})",
            meanwhile,
            ", ".join(sorted(re.sub(r"/jobs/[^/]+", "", r["path"]) or "/jobs/{id}" for r in meanwhile)),
        )
    )
    react = next((r for r in timings["reacts"] if r["id"] == "fig-grid"), None)
    rows.append(step("Plotly.react of the grid", react and react["start"], react and react["end"]))
    rows.append(step("grid marked drawn", None, timings["gridDrawn"]))
    long_tasks = [t for t in timings["longTasks"] if t["start"] < timings["now"]]
    rows.append(
        {
            **step(f"main thread in long tasks over 50 ms ({len(long_tasks)})", None, None),
            "ms": sum(t["duration"] for t in long_tasks),
        }
    )
    rows.append(step("usable (page clock)", None, timings["now"]))
    return rows


def median_breakdown(loads: list[dict]) -> list[dict]:
    """Per step (in the first load's order), the median of each number over the loads that have the step."""
    by_name: dict[str, list[dict]] = {}
    for load in loads:
        for row in load["breakdown"]:
            by_name.setdefault(row["step"].split(" (")[0], []).append(row)
    out = []
    for row in loads[0]["breakdown"]:
        rows = by_name[row["step"].split(" (")[0]]
        median = {
            key: _median([r[key] for r in rows]) for key in ("start_ms", "end_ms", "ms", "transfer_bytes", "body_bytes")
        }
        out.append({**row, **median})
    return out


def _median(values: list) -> float | None:
    present = [v for v in values if v is not None]
    return statistics.median(present) if present else None


def _ms(value: float | None) -> str:
    return "" if value is None else f"{value:.0f}"


def breakdown_table(rows: list[dict]) -> list[str]:
    lines = ["| step | from (ms) | to (ms) | duration (ms) | kB transferred / decoded | |", "|---|---|---|---|---|---|"]
    for r in rows:
        size = f"{r['transfer_bytes'] / 1e3:.0f} / {r['body_bytes'] / 1e3:.0f}" if r["body_bytes"] else ""
        lines.append(
            f"| {r['step']} | {_ms(r['start_ms'])} | {_ms(r['end_ms'])} | {_ms(r['ms'])} | {size} | {r['note']} |"
        )
    return lines


def write_report(results: dict) -> None:
    figures = results["figures"]
    page = results["page"]["median"]
    goal = results["figure_goal_s"]
    if results.get("synthetic"):
        command = f"python bench/dashboard.py --synthetic {results['agents']} --horizon {results['horizon']}"
        run = (
            f"Run: a synthetic job of {results['agents']} agents and {results['horizon']} timesteps on "
            f"`{results['map']}` (bench/synthetic_run.py: built without solving, stored through the repository); "
            f"{results['final_conflicts']} conflicts in its plans."
        )
    else:
        command = "python bench/dashboard.py"
        solved = "" if results["solve_s"] is None else f" in {results['solve_s']:.1f} s"
        run = (
            f"Run: `{results['map']}`, {results['agents']} agents, built-in planner, {results['iterations']} loop "
            f"iteration(s) then repair ({results['repair_method']}), solved through the service{solved}; "
            f"{results['final_conflicts']} conflicts in the final plans."
        )
    lines = [
        f"# Dashboard of a {results['agents']}-agent run",
        "",
        f"Written by `{command}` on {results['cpus']} CPUs (load average {results['load_before']} "
        f"before the run, {results['load_after']} after: the machine is shared, times are wall times).",
        "",
        run,
        "",
        "## Figures (one request at a time, loopback HTTP, built from what was stored)",
        "",
        f"Goal: each figure at most {goal * 1e3:.0f} ms. "
        + (
            "No baseline: the analysis of a synthetic run is not recomputed (its CP part is a stand-in)."
            if results.get("synthetic")
            else "Baseline in the same run: recomputing the analysis of the final plans (what a figure request "
            f"cost before) took {results['core_analysis_s']:.2f} s."
        ),
        "",
        f"Before them, the server's figure workers started: each had answered {results['workers_ready_s']:.1f} s "
        "after the server was started. The figure index is asked for first, as the run page does; it starts building "
        "the grid the page shows first (the final plans') in the background.",
        "",
        "| figure | iteration | agent highlighted | first request (ms) | median (ms) | max (ms) | size (kB) | "
        "median / goal | median / recomputation |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in figures:
        lines.append(
            f"| {r['figure']} | {r['iteration']} | {r['agent'] or '-'} | {r['first_s'] * 1e3:.0f} | "
            f"{r['median_s'] * 1e3:.0f} | {r['max_s'] * 1e3:.0f} | {r['bytes'] / 1e3:.0f} | "
            f"{r['median_s'] / goal:.2f} | {_ratio(r['median_s'], results['core_analysis_s'])} |"
        )
    worst = max(figures, key=lambda r: r["median_s"])
    stages = [
        "",
        "## Where a figure's server time goes",
        "",
        "In this process, with nothing kept from before (a figure worker's first request for that analysis): "
        "reading from the database what the route reads then, decoding it, building the figure, encoding its JSON "
        "and compressing it (the worker keeps the compressed figure). "
        "Later requests for the same analysis skip the reading of its fields and their decoding.",
        "",
        "| figure | iteration | agent highlighted | read (ms) | read (MB) | decode (ms) | build (ms) | "
        "encode and compress (ms) | total (ms) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results["stages"]:
        total = r["read_s"] + r["decode_s"] + r["build_s"] + r["encode_s"]
        stages.append(
            f"| {r['figure']} | {r['iteration']} | {r['agent'] or '-'} | {r['read_s'] * 1e3:.0f} | "
            f"{r['read_bytes'] / 1e6:.1f} | {r['decode_s'] * 1e3:.0f} | {r['build_s'] * 1e3:.0f} | "
            f"{r['encode_s'] * 1e3:.0f} | {total * 1e3:.0f} |"
        )
    over = [r for r in figures if r["median_s"] > goal]
    first_over = [r for r in figures if r["first_s"] > goal]
    lines += [
        "",
        f"Slowest median: {worst['figure']} (iteration {worst['iteration']}) {worst['median_s'] * 1e3:.0f} ms; "
        f"{len(over)} of {len(figures)} medians over the goal, {len(first_over)} of {len(figures)} first requests.",
        *stages,
        "",
        f"## The run page in headless Chromium (median of {len(results['page']['loads'])} loads, 1280 x 900)",
        "",
        f"Goal: usable (grid drawn, agent search ready) within {PAGE_GOAL_S:.0f} s.",
        "",
        "| measure | seconds | / goal |",
        "|---|---|---|",
        f"| usable: grid drawn, agent search ready | {page['usable_s']:.2f} | {page['usable_s'] / PAGE_GOAL_S:.2f} |",
        f"| every panel of the first screen drawn ({', '.join(results['page']['first_screen'])}) | "
        f"{page['first_screen_s']:.2f} | |",
        f"| every panel drawn, scrolling through the page | {page['all_panels_scrolled_s']:.2f} | |",
        f"| an agent searched until highlighted on the grid | {page['highlight_s']:.2f} | |",
        "",
        f"The grid's timestep animation: {results['page']['steps']} steps of its slider, each timed until painted, "
        "made as a reader makes them (a press on the slider's rail) and as Play makes them (the page moves the "
        f"slider). Goal: at most {STEP_GOAL_S * 1e3:.0f} ms a step of the slider.",
        "",
        "| measure | ms | / goal |",
        "|---|---|---|",
        f"| median step of the slider | {results['page']['step_median_s'] * 1e3:.0f} | "
        f"{results['page']['step_median_s'] / STEP_GOAL_S:.2f} |",
        f"| slowest step of the slider | {results['page']['step_max_s'] * 1e3:.0f} | "
        f"{results['page']['step_max_s'] / STEP_GOAL_S:.2f} |",
        f"| median step of Play | {results['page']['play_step_median_s'] * 1e3:.0f} | |",
        f"| slowest step of Play | {results['page']['play_step_max_s'] * 1e3:.0f} | |",
        "",
        f"Where the time to usable goes (page clock from navigation start, median of each number over the "
        f"{len(results['page']['loads'])} loads; steps overlap where they run in parallel):",
        "",
        *breakdown_table(results["page"]["breakdown_median"]),
        "",
        "Time from scrolling to a panel until it is drawn (panels further down draw when scrolled to), and the "
        "browser's render of its figure (its first `Plotly.react`):",
        "",
        "| panel | seconds | Plotly.react (ms) |",
        "|---|---|---|",
        *[
            f"| {name} | {'not drawn within 120 s' if s is None else f'{s:.2f}'} | "
            f"{_ms(results['page']['react_median_ms'].get(name))} |"
            for name, s in results["page"]["panels_median_s"].items()
        ],
        "",
    ]
    report_path(REPORT, results).write_text("\n".join(lines))


def _ratio(value: float, baseline: float | None) -> str:
    return "" if not baseline else f"{value / baseline:.4f}"


def report_path(path: Path, results: dict) -> Path:
    """Where a run's results go: a synthetic run's carry its agent count."""
    return path.with_stem(f"{path.stem}_{results['agents']}") if results.get("synthetic") else path


def load_average() -> str:
    return " / ".join(f"{v:.1f}" for v in os.getloadavg())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--map", default="random-32-32-20")
    parser.add_argument("--agents", type=int, default=200)
    parser.add_argument("--iterations", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--loads", type=int, default=3)
    parser.add_argument("--database", type=Path, help="SQLite file to keep the run in (and reuse it from)")
    parser.add_argument("--synthetic", type=int, metavar="N", help="a stored run of N agents built without solving")
    parser.add_argument("--horizon", type=int, default=100, help="the synthetic run's timesteps")
    parser.add_argument("--steps", type=int, default=20, help="steps of the grid's animation timed per load")
    args = parser.parse_args()
    results = {
        "map": args.map,
        "agents": args.synthetic or args.agents,
        "iterations": args.iterations,
        "synthetic": bool(args.synthetic),
        "horizon": args.horizon if args.synthetic else None,
        "figure_goal_s": CROWD_FIGURE_GOAL_S if args.synthetic else FIGURE_GOAL_S,
        "cpus": os.cpu_count(),
        "load_before": load_average(),
    }
    print(f"load average (1 / 5 / 15 min) before the run: {results['load_before']}")
    with tempfile.TemporaryDirectory() as tmp:
        database = args.database or Path(tmp) / "dashboard.db"
        synthetic_id = stored_synthetic_run(database, args.synthetic, args.horizon) if args.synthetic else None
        started = time.perf_counter()
        process, base_url = start_server(database)
        try:
            with httpx.Client(base_url=base_url, timeout=600) as client:
                if synthetic_id:
                    job, results["solve_s"] = client.get(f"/jobs/{synthetic_id}").raise_for_status().json(), None
                    results["map"] = job["instance"]["name"]
                else:
                    job, results["solve_s"] = stored_run(client, args.map, args.agents, args.iterations)
                results["iterations"] = job["summary"]["iterations"]
                print(
                    f"{results['agents']} agents on {results['map']}: solved in {results['solve_s'] or 0:.1f} s "
                    f"({'stored before' if results['solve_s'] is None else 'this run'})"
                )
                results["repair_method"] = (job.get("repair") or {}).get("method", "none")
                results["final_conflicts"] = job["summary"]["conflicts"]
                agent = job["instance"]["agents"][len(job["instance"]["agents"]) // 2]["id"]
                results["workers_ready_s"] = figure_workers_ready(client, job, started)
                print(f"the figure workers answered {results['workers_ready_s']:.1f} s after the server started")
                names = client.get(f"/jobs/{job['id']}/figures").raise_for_status().json()["names"]
                results["figures"] = time_figures(client, job, names, agent, args.repeats)
                results["stages"] = figure_stages(database, job, names, agent)
                for r in results["stages"]:
                    print(
                        f"  stages {r['figure']:17s} {r['iteration']:>5s} {r['agent'] or '-':>5s}  read "
                        f"{r['read_s'] * 1e3:5.0f}  decode {r['decode_s'] * 1e3:5.0f}  build {r['build_s'] * 1e3:5.0f}"
                        f"  encode {r['encode_s'] * 1e3:5.0f} ms"
                    )
                for r in results["figures"]:
                    print(
                        f"  {r['figure']:17s} {r['iteration']:>5s} {r['agent'] or '-':>5s}  first "
                        f"{r['first_s'] * 1e3:6.0f} ms  median {r['median_s'] * 1e3:6.0f} ms  "
                        f"{r['bytes'] / 1e3:6.0f} kB"
                    )
                results["page"] = time_page(base_url, job, agent, args.loads, args.steps)
                print(
                    f"grid steps: median {results['page']['step_median_s'] * 1e3:.0f} ms, slowest "
                    f"{results['page']['step_max_s'] * 1e3:.0f} ms"
                )
                print("page:", {k: round(v, 2) for k, v in results["page"]["median"].items()})
                for line in breakdown_table(results["page"]["breakdown_median"]):
                    print("  ", line)
            results["core_analysis_s"] = None if args.synthetic else core_analysis_seconds(job)
            if results["core_analysis_s"] is not None:
                print(f"recomputing the final analysis: {results['core_analysis_s']:.2f} s")
        finally:
            process.send_signal(signal.SIGTERM)
            process.wait(timeout=30)
    results["load_after"] = load_average()
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    report_path(RESULTS, results).write_text(json.dumps(results, indent=2) + "\n")
    write_report(results)
    print(
        f"wrote {report_path(RESULTS, results).relative_to(ROOT)} and {report_path(REPORT, results).relative_to(ROOT)}"
    )


def stored_synthetic_run(database: Path, agents: int, horizon: int) -> str:
    """The synthetic run of ``agents`` agents in ``database`` (stored before, or built and stored now); its id."""
    engine = make_engine(upgrade_database(f"sqlite:///{database}"))
    try:
        repository = Repository(engine)
        job_id = f"synthetic-{agents}-0"
        if repository.get_job(job_id) is None:
            start = time.perf_counter()
            store_synthetic_run(repository, agents, horizon)
            print(
                f"synthetic run of {agents} agents x {horizon} timesteps stored in {time.perf_counter() - start:.0f} s"
            )
        return job_id
    finally:
        engine.dispose()


if __name__ == "__main__":
    main()
