// The figure panels shared by the run page and the analyze page.
"use strict";

// `agent: true`: the figure highlights a picked agent (the figures API's `agent` query).
const PANELS = [
  { name: "grid", title: "Grid", wide: true, agent: true,
    caption: "Paths in each agent's colour; circles are starts, diamonds pickups, crosses goals, dark cells obstacles. " +
             "Red squares are exact collisions (the simulator's ground truth): faint for all timesteps, bold at the " +
             "selected t. Move the slider or press Play; drag to pan, scroll or box-zoom from the toolbar. " +
             "Click a path or a marker to highlight that agent. Above 100 agents: the agents at t (orange squares) " +
             "over the run's traffic (moves into each cell), moved through time by the slider under the map; hover " +
             "an agent for its id, click it to highlight it. The legend shows the paths of the most delayed agents " +
             "and of those in the first conflicts, and a highlighted agent's path is drawn." },
  { name: "conflict_heatmap", title: "Where conflicts happened", wide: true, agent: true,
    caption: "Exact conflicts per cell, summed over every iteration of the run (a swap counts on the first agent's " +
             "cell). Outlined: the conflicts of the plan shown. With an agent highlighted, only its conflicts count." },
  { name: "convergence", title: "Convergence", wide: true,
    caption: "Exact conflicts (what convergence means), the residual detector's count and CC per iteration." },
  { name: "plan_matrix", title: "Joint plan matrix Π", wide: true, agent: true,
    caption: "One row per agent, one column per timestep: the action taken, one colour per action (legend above)." },
  { name: "tensor_slices", title: "Soft tensor slices T[i, :, :]", wide: true, agent: true,
    caption: "γ on the chosen action, (1 − γ)/(K − 1) on the others, per agent." },
  { name: "tensor_3d", title: "Joint plan tensor (3D)", agent: true,
    caption: "The whole tensor as stacked agent slabs; drag to rotate." },
  { name: "rank_curve", title: "CP rank curve",
    caption: "Relative error of the rank-R CP fit at the ranks the search evaluated; R* is the smallest rank within ε." },
  { name: "residual", title: "Residual ρ(i, t)", agent: true,
    caption: "Norm of the CP residual per agent and timestep." },
  { name: "conflict_scores", title: "Conflict score map CS", agent: true,
    caption: "The paper's residual detector: crosses mark CS > τ, red circles the exact conflicts. The action tensor " +
             "holds no positions, so CS is not a collision test." },
  { name: "tucker_factors", title: "Tucker factors U, V, W", wide: true, agent: true,
    caption: "Agent roles, time phases and action types of the HOSVD." },
  { name: "tucker_core", title: "Tucker core", wide: true,
    caption: "Core slices G[:, :, s]: how roles and phases combine for each action type." },
];

// Plotly.js in two bundles holding only the trace types the figures use (static/vendor/build/build.mjs), each loaded
// once on first use: the 2D one (1.4 MB: scatter, scattergl, heatmap) for all panels but the 3D one, the 3D one (1.7 MB:
// scatter3d, surface, WebGL) only for a figure with a 3D trace. Each bundle defines window.Plotly as it runs;
// the instance is kept here, so the two never replace each other, and a plot is always redrawn, animated and
// purged by the instance that drew it.
const PLOTLY_BUNDLES = { "2d": "/static/vendor/plotly-2d.min.js", "3d": "/static/vendor/plotly-3d.min.js" };
const TRACES_2D = new Set(["scatter", "scattergl", "heatmap"]);
const plotlyLoads = {};
const plotInstance = new WeakMap();

function loadPlotly(bundle) {
  plotlyLoads[bundle] ||= new Promise((resolve, reject) => {
    const script = el("script", { src: PLOTLY_BUNDLES[bundle] });
    // the load event fires right after the script has run, before any other script can redefine window.Plotly
    script.addEventListener("load", () => resolve(window.Plotly));
    script.addEventListener("error", () => {
      delete plotlyLoads[bundle];
      reject(new Error(`Plotly.js (${bundle} bundle) did not load`));
    });
    document.head.append(script);
  });
  return plotlyLoads[bundle];
}

function bundleFor(figure) {
  return figure.data.every((trace) => TRACES_2D.has(trace.type || "scatter")) ? "2d" : "3d";
}

const PLOT_CONFIG = { responsive: true, displaylogo: false, modeBarButtonsToRemove: ["lasso2d", "select2d"] };

function buildPanels(container) {
  container.replaceChildren();
  for (const panel of PANELS) {
    const plot = el("div", { class: "plot", id: `fig-${panel.name}`, "data-figure": panel.name });
    plot.append(el("div", { class: "state", text: "Loading…" }));
    container.append(el("section", { class: `card panel${panel.wide ? " wide" : ""}`, id: `panel-${panel.name}`,
                                     "aria-label": panel.title },
      el("h2", { text: panel.title }), plot, el("p", { class: "caption", text: panel.caption })));
  }
}

function showPanelState(name, text, isError = false) {
  const plot = document.getElementById(`fig-${name}`);
  if (!plot) return;
  if (plotInstance.has(plot)) plotInstance.get(plot).purge(plot);
  plotInstance.delete(plot);
  stopTimeline(plot);
  removeTimelineControls(plot);
  plot.replaceChildren(el("div", { class: `state${isError ? " error" : ""}`, text }));
  plot.dataset.drawn = "false";
}

// Called with an agent id when a point of an agent is clicked (its path, markers or row); set by the page.
let agentPicked = null;
function onAgentPicked(callback) { agentPicked = callback; }

// Which agent a clicked point belongs to: the grid's points carry the agent id, the matrices' rows are agents.
function pickedAgent(event, known) {
  for (const point of event.points || []) {
    for (const value of [point.customdata, point.y]) {
      if (typeof value === "string" && known(value)) return value;
    }
  }
  return null;
}

const NEAR_PX = 300;

// Resolves once the element is on screen or close to it (at once if it already is): panels further down draw when scrolled to, so the
// first panels of a big run are usable at once (a 3D scene in software WebGL alone can take seconds).
function nearViewport(element) {
  const box = element.getBoundingClientRect();
  if (box.width && box.top < window.innerHeight + NEAR_PX && box.bottom > -NEAR_PX) return Promise.resolve();
  return new Promise((resolve) => {
    const observer = new IntersectionObserver((entries) => {
      if (entries.some((entry) => entry.isIntersecting)) { observer.disconnect(); resolve(); }
    }, { rootMargin: `${NEAR_PX}px 0px` });
    observer.observe(element);
  });
}

// `current()` says whether this figure is still wanted when its turn to draw comes (no newer draw started).
async function drawFigure(name, figure, { knownAgent = () => false, current = () => true } = {}) {
  const plot = document.getElementById(`fig-${name}`);
  if (!plot) return;
  if (!figure || figure.error) {
    showPanelState(name, figure ? figure.error : "No data.");
    return;
  }
  await nearViewport(plot);
  const Plotly = await loadPlotly(bundleFor(figure));
  if (!current()) return;
  if (plotInstance.has(plot) && plotInstance.get(plot) !== Plotly) showPanelState(name, "Loading…");
  // A redraw (another agent highlighted) keeps the timestep the slider was at.
  const slider = plot.layout && plot.layout.sliders && plot.layout.sliders[0];
  const drawnAt = plot._timeline ? plot._timeline.t : slider ? slider.active || 0 : 0;
  const atFrame = plot.dataset.drawn === "true" ? drawnAt : 0;
  if (plot.dataset.drawn !== "true") plot.replaceChildren();
  // The panel's heading names the figure: drop the figure's own title and the room kept for it.
  const layout = { ...figure.layout, title: { text: "" } };
  const top = (layout.margin || {}).t || 60;
  layout.margin = { ...(layout.margin || {}), t: Math.max(24, top - 40) };
  if (layout.height) layout.height -= top - layout.margin.t;
  await readerPaused(plot);
  if (!current()) return;
  plotInstance.set(plot, Plotly);
  stopTimeline(plot);
  plot._timeline = null;  // until the figure's own, if it has one
  await Plotly.react(plot, { data: figure.data, layout, frames: figure.frames || [], config: PLOT_CONFIG });
  if (figure.timeline) {
    startTimeline(plot, figure.timeline, atFrame);
  } else {
    removeTimelineControls(plot);
    if (atFrame && figure.frames && figure.frames.length) {
      await Plotly.animate(plot, [String(atFrame)], { mode: "immediate", frame: { duration: 0, redraw: false },
                                                      transition: { duration: 0 } });
      Plotly.relayout(plot, { "sliders[0].active": atFrame });
    }
  }
  if (plot.removeAllListeners) plot.removeAllListeners("plotly_click");
  plot.on("plotly_click", (event) => {
    const agent = pickedAgent(event, knownAgent);
    if (agent && agentPicked) agentPicked(agent);
  });
  plot.dataset.drawn = "true";
}

// The crowd grid's time axis. Its figure carries a `timeline` instead of one Plotly frame per timestep: every
// agent's id and cell at t = 0, its moves (one byte per agent and timestep, (dx + 1) * 3 + (dy + 1),
// timestep-major, base64) and every collision with its timestep. The positions of all timesteps are decoded
// once; the agents and the collisions at t are drawn on a canvas over the map (restyling 10,000 WebGL points
// redrew the whole plot, seconds a step), redrawn when the page's time controls under the map move, on pan and
// zoom, and after every redraw of the plot.
const TIMELINE_FRAME_MS = 200;

// A step of the crowd grid's timeline redraws in milliseconds, but drawing another panel holds the page for up to
// half a second (a heat map of the whole map), and a step made meanwhile waits for it. While the grid moves
// through time (the slider or Play: a step within the last READER_PAUSE_MS), the other panels wait to be drawn,
// for READER_WAIT_MS at most.
const READER_PAUSE_MS = 400;
const READER_WAIT_MS = 3000;
const readerStep = { plot: null, at: -Infinity };

function readerPaused(plot) {
  const until = performance.now() + READER_WAIT_MS;
  return new Promise((resolve) => {
    const check = () => {
      const now = performance.now();
      const wait = readerStep.plot === plot ? 0 : Math.min(readerStep.at + READER_PAUSE_MS, until) - now;
      if (wait <= 0) resolve();
      else setTimeout(check, wait);
    };
    check();
  });
}

function decodeTimeline(timeline) {
  const n = timeline.agents, steps = timeline.steps;
  const moves = atob(timeline.moves);
  const xs = new Int32Array(n * steps), ys = new Int32Array(n * steps);
  xs.set(timeline.start.x);
  ys.set(timeline.start.y);
  for (let t = 1; t < steps; t++) {
    const here = t * n, before = here - n, row = (t - 1) * n;
    for (let i = 0; i < n; i++) {
      const code = moves.charCodeAt(row + i);
      xs[here + i] = xs[before + i] + ((code / 3) | 0) - 1;
      ys[here + i] = ys[before + i] + (code % 3) - 1;
    }
  }
  const collisions = Array.from({ length: steps }, () => ({ x: [], y: [], text: [] }));
  const c = timeline.collisions;
  c.t.forEach((t, k) => { collisions[t].x.push(c.x[k]); collisions[t].y.push(c.y[k]); collisions[t].text.push(c.text[k]); });
  return { n, steps, xs, ys, collisions, ids: timeline.ids, colors: timeline.colors, highlighted: timeline.highlighted,
           highlightColor: timeline.highlight_color, traces: [timeline.agents_trace, timeline.collisions_trace] };
}

// The map's axes as pixels of the plot (the ranges given while a pan or zoom is under way, else the drawn ones).
function mapScale(plot, ranges) {
  const layout = plot._fullLayout;
  if (!layout || !layout.xaxis || !layout.yaxis) return null;
  const xa = layout.xaxis, ya = layout.yaxis;
  const [x0, x1] = ranges.x || xa.range, [y0, y1] = ranges.y || ya.range;
  const sx = xa._length / (x1 - x0), sy = ya._length / (y1 - y0);
  return { left: xa._offset, top: ya._offset, width: xa._length, height: ya._length, cell: Math.abs(sx),
           px: (x) => xa._offset + (x - x0) * sx, py: (y) => ya._offset + (y1 - y) * sy,
           x: (px) => x0 + (px - xa._offset) / sx, y: (py) => y1 - (py - ya._offset) / sy };
}

function crowdCanvas(plot) {
  const container = plot.querySelector(".svg-container");
  let canvas = container.querySelector("canvas.crowd");
  if (!canvas) {
    canvas = el("canvas", { class: "crowd", style: "position:absolute;left:0;top:0;pointer-events:none" });
    const layers = container.querySelectorAll(":scope > svg.main-svg");
    container.insertBefore(canvas, layers.length > 1 ? layers[layers.length - 1] : null);  // under the legend and hover
  }
  return canvas;
}

// Draws the agents and the collisions at the timeline's t on the canvas over the map.
function drawCrowd(plot, ranges = {}) {
  const state = plot._timeline;
  const scale = state && mapScale(plot, ranges);
  if (!scale) return;
  const canvas = crowdCanvas(plot);
  const layout = plot._fullLayout, ratio = window.devicePixelRatio || 1;
  if (canvas.width !== Math.round(layout.width * ratio) || canvas.height !== Math.round(layout.height * ratio)) {
    canvas.width = Math.round(layout.width * ratio);
    canvas.height = Math.round(layout.height * ratio);
    canvas.style.width = `${layout.width}px`;
    canvas.style.height = `${layout.height}px`;
  }
  const ctx = canvas.getContext("2d");
  ctx.setTransform(ratio, 0, 0, ratio, 0, 0);
  ctx.clearRect(0, 0, layout.width, layout.height);
  ctx.save();
  ctx.beginPath();
  ctx.rect(scale.left, scale.top, scale.width, scale.height);
  ctx.clip();
  const { n, xs, ys, t, highlighted } = state;
  const [agentsTrace, collisionsTrace] = state.traces.map((k) => plot.data[k] || {});
  if (agentsTrace.visible !== "legendonly") {
    const size = Math.min(Math.max(scale.cell * 0.9, 3), 12), half = size / 2;
    ctx.globalAlpha = highlighted === null ? 0.8 : 0.5;
    ctx.fillStyle = state.colors.agents;
    for (let k = t * n, end = k + n; k < end; k++) ctx.fillRect(scale.px(xs[k]) - half, scale.py(ys[k]) - half, size, size);
    if (highlighted !== null) {
      const k = t * n + highlighted, big = size * 3;
      ctx.globalAlpha = 1;
      ctx.fillStyle = state.highlightColor;
      ctx.strokeStyle = "black";
      ctx.lineWidth = 2;
      ctx.fillRect(scale.px(xs[k]) - big / 2, scale.py(ys[k]) - big / 2, big, big);
      ctx.strokeRect(scale.px(xs[k]) - big / 2, scale.py(ys[k]) - big / 2, big, big);
    }
  }
  if (collisionsTrace.visible !== "legendonly") {
    const now = state.collisions[t], side = Math.max(scale.cell * 2, 10);
    ctx.globalAlpha = 1;
    ctx.strokeStyle = state.colors.collisions;
    ctx.lineWidth = 2;
    now.x.forEach((x, k) => ctx.strokeRect(scale.px(x) - side / 2, scale.py(now.y[k]) - side / 2, side, side));
  }
  ctx.restore();
}

// The agents at t in the cell under the pointer, as "id at (x, y)" lines (empty when none).
function crowdAt(plot, event) {
  const state = plot._timeline, scale = state && mapScale(plot, {});
  if (!scale) return [];
  const box = plot.querySelector(".svg-container").getBoundingClientRect();
  const x = Math.round(scale.x(event.clientX - box.left)), y = Math.round(scale.y(event.clientY - box.top));
  const found = [];
  for (let i = 0, k = state.t * state.n; i < state.n; i++, k++) {
    if (state.xs[k] === x && state.ys[k] === y) found.push(state.ids[i]);
  }
  return found.map((id) => `${id} at (${x}, ${y})`);
}

// The crowd view's time controls, under its plot: Play / Pause and a range input over t = 0..T (native controls:
// a step costs the canvas redraw alone; arrow keys step through time).
function timelineControls(plot, steps) {
  let bar = plot.parentElement.querySelector(".timeline-controls");
  if (!bar) {
    bar = el("div", { class: "timeline-controls" },
      el("button", { type: "button", class: "play", text: "▶ Play" }),
      el("input", { type: "range", min: "0", step: "1", value: "0", "aria-label": "timestep t" }),
      el("output", { text: "t = 0" }));
    plot.after(bar);
    bar.querySelector("input").addEventListener("input", (event) => {
      stopTimeline(plot);
      showTimestep(plot, Number(event.target.value));
    });
    bar.querySelector(".play").addEventListener("click", () => {
      const playing = plot._timeline && plot._timeline.timer;
      stopTimeline(plot);
      if (!playing && plot._timeline) playTimeline(plot);
    });
  }
  bar.querySelector("input").max = String(steps - 1);
  return bar;
}

function removeTimelineControls(plot) {
  const bar = plot.parentElement && plot.parentElement.querySelector(".timeline-controls");
  if (bar) bar.remove();
}

// Moves the crowd grid to timestep t: the canvas redrawn, the controls set.
function showTimestep(plot, t) {
  const state = plot._timeline;
  if (!state) return;
  if (t !== state.t) Object.assign(readerStep, { plot, at: performance.now() });
  state.t = t;
  drawCrowd(plot);
  const bar = timelineControls(plot, state.steps);
  bar.querySelector("input").value = String(t);
  bar.querySelector("output").textContent = `t = ${t}`;
}

function stopTimeline(plot) {
  const state = plot._timeline;
  if (state && state.timer) clearTimeout(state.timer);
  if (state) state.timer = null;
  const play = plot.parentElement && plot.parentElement.querySelector(".timeline-controls .play");
  if (play) play.textContent = "▶ Play";
}

function playTimeline(plot) {
  const state = plot._timeline;
  timelineControls(plot, state.steps).querySelector(".play").textContent = "❚❚ Pause";
  const step = () => {
    showTimestep(plot, state.t + 1 < state.steps ? state.t + 1 : 0);
    if (state.t < state.steps - 1) state.timer = setTimeout(step, TIMELINE_FRAME_MS);
    else stopTimeline(plot);
  };
  step();
}

function startTimeline(plot, timeline, atFrame) {
  stopTimeline(plot);
  plot._timeline = { ...decodeTimeline(timeline), t: 0, timer: null };
  ["plotly_afterplot", "plotly_relayouting"].forEach((name) => plot.removeAllListeners(name));
  plot.on("plotly_afterplot", () => drawCrowd(plot));
  plot.on("plotly_relayouting", (event) => drawCrowd(plot, {
    x: "xaxis.range[0]" in event ? [event["xaxis.range[0]"], event["xaxis.range[1]"]] : null,
    y: "yaxis.range[0]" in event ? [event["yaxis.range[0]"], event["yaxis.range[1]"]] : null }));
  if (!plot._crowdPointer) {  // once per plot: the listeners read whatever timeline the plot has now
    plot._crowdPointer = true;
    let pressed = null;
    plot.addEventListener("mousemove", (event) => {
      const tip = plot.querySelector(".crowd-tip") || plot.appendChild(el("div", { class: "crowd-tip" }));
      const lines = crowdAt(plot, event);
      tip.hidden = !lines.length;
      if (!lines.length) return;
      tip.textContent = lines.join("\n");
      const box = plot.getBoundingClientRect();
      tip.style.left = `${event.clientX - box.left + plot.scrollLeft + 12}px`;
      tip.style.top = `${event.clientY - box.top + plot.scrollTop + 12}px`;
    });
    plot.addEventListener("mouseleave", () => { const tip = plot.querySelector(".crowd-tip"); if (tip) tip.hidden = true; });
    plot.addEventListener("mousedown", (event) => { pressed = [event.clientX, event.clientY]; });
    plot.addEventListener("click", (event) => {  // a click on an agent picks it; the end of a pan does not
      const still = pressed && Math.abs(event.clientX - pressed[0]) + Math.abs(event.clientY - pressed[1]) < 4;
      const lines = still ? crowdAt(plot, event) : [];
      if (lines.length && agentPicked) agentPicked(lines[0].split(" ")[0]);
    });
  }
  showTimestep(plot, Math.min(atFrame || 0, plot._timeline.steps - 1));
}

// Scrolls the first point of the trace named `name` into view when it is off screen: a large map's grid is wider
// and taller than the window (12 pixels a cell at least), and a highlighted agent may start outside what is shown.
function revealTrace(plot, name) {
  const trace = (plot.data || []).find((t) => t.name === name && t.x && t.x.length);
  const layout = plot._fullLayout;
  if (!trace || !layout || !layout.xaxis || !layout.yaxis) return;
  const x = layout.xaxis._offset + layout.xaxis.l2p(trace.x[0]);
  const y = layout.yaxis._offset + layout.yaxis.l2p(trace.y[0]);
  if (x < plot.scrollLeft || x > plot.scrollLeft + plot.clientWidth) plot.scrollLeft = x - plot.clientWidth / 2;
  const top = plot.getBoundingClientRect().top + y;
  if (top < 0 || top > window.innerHeight) window.scrollBy(0, top - window.innerHeight / 2);
}

// Constraints each agent got this iteration (GET /jobs/{id}/iterations/{k}/constraints), in the instance's colours.
function renderConstraints(container, constraints, colors) {
  container.replaceChildren();
  if (!constraints.length) {
    container.append(el("p", { class: "state", text: "No constraints were given in this iteration." }));
    return;
  }
  const table = el("table", {}, el("thead", {}, el("tr", {},
    el("th", { text: "Agent" }), el("th", { text: "Kind" }), el("th", { class: "num", text: "t" }),
    el("th", { text: "Text given to the planner" }))));
  const body = el("tbody");
  for (const c of constraints) {
    body.append(el("tr", {},
      el("td", {}, el("span", { class: "swatch", style: `background:${colors[c.agent] || "#888"}` }), c.agent),
      el("td", { text: c.kind }), el("td", { class: "num", text: c.t }), el("td", { text: c.text || "" })));
  }
  table.append(body);
  container.append(table);
}

// Each planner call (GET /jobs/{id}/iterations/{k}/planner-calls): prompt and answer, latency, fallback.
function renderPlannerCalls(container, calls, colors) {
  container.replaceChildren();
  if (!calls.length) {
    container.append(el("p", { class: "state", text: "No planner calls were recorded for this iteration." }));
    return;
  }
  for (const call of calls) {
    const flags = [call.planner, `${fmt(call.latency_ms, 1)} ms`];
    if (call.retries) flags.push(`${call.retries} retries`);
    if (call.fallback) flags.push(`fallback: ${call.fallback}`);
    if (call.error) flags.push(`error: ${call.error}`);
    if (call.valid === false) flags.push("invalid answer");
    const details = el("details", {},
      el("summary", {}, el("span", { class: "swatch", style: `background:${colors[call.agent_id] || "#888"}` }),
         el("b", { text: call.agent_id }), ` — ${flags.join(" · ")}`),
      el("h3", { text: "Prompt" }), el("pre", { text: call.prompt || "(the built-in planner takes no prompt)" }),
      el("h3", { text: "Answer" }), el("pre", { text: call.response || "(none)" }));
    container.append(details);
  }
}

function statCard(label, value, id) {
  return el("div", { class: "stat", id }, el("div", { class: "v", text: value }), el("div", { class: "k", text: label }));
}
