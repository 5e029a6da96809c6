// The figure panels shared by the run page and the analyze page.
"use strict";

// `agent: true`: the figure highlights a picked agent (the figures API's `agent` query).
const PANELS = [
  { name: "grid", title: "Grid", wide: true, agent: true,
    caption: "Paths in each agent's colour; circles are starts, diamonds pickups, crosses goals, dark cells obstacles. " +
             "Red squares are exact collisions (the simulator's ground truth): faint for all timesteps, bold at the " +
             "selected t. Move the slider or press Play; drag to pan, scroll or box-zoom from the toolbar. " +
             "Click a path or a marker to highlight that agent. Above 100 agents: the agents at t over the run's " +
             "traffic (moves into each cell); the legend shows the paths of the most delayed agents and of those in " +
             "the first conflicts, and a highlighted agent's path is drawn." },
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
  const atFrame = plot.dataset.drawn === "true" && slider ? slider.active || 0 : 0;
  if (plot.dataset.drawn !== "true") plot.replaceChildren();
  // The panel's heading names the figure: drop the figure's own title and the room kept for it.
  const layout = { ...figure.layout, title: { text: "" } };
  const top = (layout.margin || {}).t || 60;
  layout.margin = { ...(layout.margin || {}), t: Math.max(24, top - 40) };
  if (layout.height) layout.height -= top - layout.margin.t;
  plotInstance.set(plot, Plotly);
  await Plotly.react(plot, { data: figure.data, layout, frames: figure.frames || [], config: PLOT_CONFIG });
  if (figure.timeline) {
    await startTimeline(plot, Plotly, figure.timeline, atFrame);
  } else if (figure.frames && figure.frames.length) {
    if (atFrame) {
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
// agent's moves, one byte per agent and timestep ((dx + 1) * 3 + (dy + 1), timestep-major, base64), and every
// collision with its timestep. The positions of all timesteps are decoded once; the slider and the play buttons
// (method "skip") restyle the agents and the collisions at t.
const TIMELINE_FRAME_MS = 200;

function decodeTimeline(timeline, x0, y0) {
  const n = timeline.agents, steps = timeline.steps;
  const moves = atob(timeline.moves);
  const xs = new Float32Array(n * steps), ys = new Float32Array(n * steps);
  xs.set(x0);
  ys.set(y0);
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
  return { n, steps, xs, ys, collisions };
}

// Moves the crowd grid to timestep t: one restyle of the two traces at t (WebGL), and the slider when asked.
function showTimestep(plot, t, { moveSlider = false } = {}) {
  const state = plot._timeline;
  if (!state) return Promise.resolve();
  const { n, xs, ys, collisions, Plotly, traces } = state;
  state.t = t;
  const now = collisions[t];
  const update = Plotly.restyle(plot, { x: [xs.subarray(t * n, (t + 1) * n), now.x],
                                        y: [ys.subarray(t * n, (t + 1) * n), now.y], text: [null, now.text] }, traces);
  return moveSlider ? update.then(() => Plotly.relayout(plot, { "sliders[0].active": t })) : update;
}

function stopTimeline(plot) {
  if (plot._timeline && plot._timeline.timer) clearTimeout(plot._timeline.timer);
  if (plot._timeline) plot._timeline.timer = null;
}

async function startTimeline(plot, Plotly, timeline, atFrame) {
  stopTimeline(plot);
  const agents = plot.data[timeline.agents_trace];
  plot._timeline = { ...decodeTimeline(timeline, agents.x, agents.y), Plotly, t: 0, timer: null,
                     traces: [timeline.agents_trace, timeline.collisions_trace] };
  plot.removeAllListeners("plotly_sliderchange");
  plot.removeAllListeners("plotly_buttonclicked");
  plot.on("plotly_sliderchange", (event) => showTimestep(plot, Number(event.step.value)));
  plot.on("plotly_buttonclicked", (event) => {
    stopTimeline(plot);
    if (!String(event.button.label).includes("Play")) return; // the other button pauses
    const state = plot._timeline;
    const step = async () => {
      const next = state.t + 1 < state.steps ? state.t + 1 : 0;
      await showTimestep(plot, next, { moveSlider: true });
      if (next < state.steps - 1) state.timer = setTimeout(step, TIMELINE_FRAME_MS);
    };
    step();
  });
  if (atFrame) await showTimestep(plot, Math.min(atFrame, plot._timeline.steps - 1), { moveSlider: true });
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
