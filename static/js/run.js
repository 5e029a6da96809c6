// The run page: one job, its iterations and every panel of the selected one, live while the job runs.
"use strict";

const jobId = decodeURIComponent(location.pathname.split("/").filter(Boolean).pop());
const FINISHED = new Set(["succeeded", "failed", "cancelled"]);
const POLL_MS = 2000;

// `drawing` counts the draws of the panels (a new iteration or agent), `showing` the iterations selected;
// `reveal`: the next grid drawn scrolls the highlighted agent's start into view (once per pick or shared link).
const initialAgent = new URLSearchParams(location.search).get("agent") || null;
const state = { job: null, iterations: [], colors: {}, selected: null, pinned: false, drawing: 0, showing: 0, drawnKey: null,
                agent: initialAgent, reveal: Boolean(initialAgent) };

function renderJob(job) {
  document.title = `Run ${job.id} · Tensor-Coord`;
  document.getElementById("job-id").textContent = job.id;
  const pill = document.getElementById("job-status");
  pill.textContent = job.status;
  pill.className = `pill ${job.status}`;
  const c = job.config || {};
  const source = job.source && job.source.kind === "preset" ? `preset ${job.source.preset}, seed ${job.source.seed}`
                                                            : `instance ${job.instance_name}`;
  document.getElementById("job-config").textContent =
    `${source} · ${job.n_agents} agents · planner ${c.planner} · method ${c.method} · up to ${c.max_iterations} ` +
    `iterations · detector ${c.detector} · repair ${c.repair} · γ ${c.gamma} · ε ${c.epsilon} · τ ${c.tau}`;
  const box = document.getElementById("job-summary");
  const s = job.summary;
  if (!s) {
    const p = job.progress || {};
    const badge = fallbackBadge(job.usage);
    box.replaceChildren(statCard("status", job.status), statCard("iteration", `${p.iteration || 0} / ${p.max_iterations || "?"}`),
      ...(badge ? [el("div", { class: "stat", id: "badge" }, el("div", { class: "v" }, badge))] : []),
      ...usageCards(job.usage));
  } else {
    const verdict = outcome(s);
    const badge = fallbackBadge(job.usage);  // never a bare CONVERGED over plans the planner did not make
    box.replaceChildren(
      el("div", { class: "stat", id: "badge" }, el("div", { class: "v" },
        el("span", { class: `pill ${verdict.pill}`, text: verdict.label }), ...(badge ? [" ", badge] : [])),
        el("div", { class: "k", text: verdict.detail })),
      statCard("final conflicts", s.conflicts), ...analysisCards(job),
      statCard("iterations", s.iterations), statCard("best iteration", s.best_iteration),
      statCard("repaired", s.repaired ? "yes" : "no"), statCard("task success", s.success ? "yes" : "no"),
      statCard("sum of costs", s.sum_of_costs), statCard("makespan", s.makespan), ...usageCards(job.usage));
  }
  const errorBox = document.getElementById("job-error");
  errorBox.textContent = job.error ? `This run failed: ${job.error}` : "";
  renderRepair(job.repair);
}

// CC and R* of the final plans; at large N their analysis follows the plans (analysis_status), and says so.
function analysisCards(job) {
  const s = job.summary;
  const status = job.analysis_status || "done";
  if (status === "done") return [statCard("CC", fixed(s.cc)), statCard("R*", fmt(s.cp_rank))];
  const label = { pending: "analysing…", skipped: "skipped", failed: "failed" }[status] || status;
  const card = statCard("CC, R*", label, "analysis-status");
  if (job.analysis_message) card.title = job.analysis_message;
  return [card];
}

// What the final plan is: conflict-free by the loop alone, conflict-free after repair, or neither.
function outcome(s) {
  const undone = s.success ? "" : "; not every task is done (see task success)";
  if (s.converged) {
    return { pill: "converged", label: "CONVERGED", detail: `zero exact conflicts by the loop${undone}` };
  }
  if (s.conflicts === 0) {
    return { pill: "repaired", label: "REPAIRED",
             detail: (s.repaired ? "the loop left conflicts; repair removed them" : "conflict-free") + undone };
  }
  return { pill: "not-converged", label: "NOT CONFLICT-FREE",
           detail: `${s.conflicts} exact conflict${s.conflicts === 1 ? "" : "s"} in the final plan` };
}

// The amber badge of plans that came from the fallback, not from the planner (null when there are none).
function fallbackBadge(usage) {
  const u = usage || {};
  if (!u.planner_fallbacks) return null;
  const kinds = Object.entries(u.planner_errors || {}).map(([kind, n]) => `${kind} ${n}`).join(", ");
  return el("span", { class: "pill fallback", id: "fallback-badge", title: kinds ? `planner errors: ${kinds}` : "",
                      text: `${u.planner_fallbacks} of ${u.planner_calls} plans from the fallback` });
}

function usageCards(usage) {
  const u = usage || {};
  return [statCard("planner calls", u.planner_calls || 0, "stat-planner-calls"),
          statCard("LLM tokens (prompt / completion)", `${u.prompt_tokens || 0} / ${u.completion_tokens || 0}`,
                   "stat-tokens"),
          statCard("LLM cost", u.cost_usd == null ? "— (no prices)" : `$${u.cost_usd.toFixed(4)}`, "stat-cost"),
          statCard("replayed calls (recorded answers)", u.cached_calls || 0, "stat-replayed")];
}

function renderRepair(repair) {
  const box = document.getElementById("job-repair");
  if (!repair || repair.method === "none") { box.replaceChildren(); return; }
  const changed = agentList(repair.changed_agents || []);
  box.replaceChildren(el("p", { class: "hint", id: "repair-text" },
    `Repair (${repair.method}): ${repair.solved ? "solved" : "not solved"}; changed ${changed}; sum of costs ` +
    `${repair.sum_of_costs_before} → ${repair.sum_of_costs_after}. ${repair.message || ""}`));
}

// Agent ids for a sentence: all of a few, the count and the first ones of many (a 200-agent repair changes 200).
const LISTED_AGENTS = 20;
function agentList(ids) {
  if (!ids.length) return "no agent";
  if (ids.length <= LISTED_AGENTS) return ids.join(", ");
  return `${ids.length} agents (${ids.slice(0, LISTED_AGENTS).join(", ")}, …)`;
}

function renderSelector() {
  const select = document.getElementById("iteration");
  const options = state.iterations.map((it) => el("option", { value: String(it.index),
    text: `${it.index}: ${it.n_conflicts} conflict${it.n_conflicts === 1 ? "" : "s"}, CC ${fixed(it.cc)}` }));
  if (hasFinal()) {
    const job = state.job;
    const what = isRepaired(job) ? "after repair" : `iteration ${job.summary ? job.summary.best_iteration : "?"}`;
    options.push(el("option", { value: "final", text: `final plan (${what})` }));
  }
  select.replaceChildren(...options);
  select.disabled = !options.length;
  if (state.selected !== null) select.value = String(state.selected);
}

// Whether the final plan is the repair's: the job says so in its summary (it has no field of its own).
function isRepaired(job) {
  return Boolean(job && job.summary && job.summary.repaired);
}

function hasFinal() {
  return Boolean(state.job && FINISHED.has(state.job.status) && state.job.final_plans);
}

function showEmpty(text) {
  const empty = document.getElementById("empty");
  empty.hidden = !text;
  empty.textContent = text || "";
  document.getElementById("panels").hidden = Boolean(text);
}

function figureQuery(panel) {
  const query = new URLSearchParams({ iteration: String(state.selected) });
  if (panel.agent && state.agent) query.set("agent", state.agent);
  return query.toString();
}

// Draws the given panels of the selected iteration; a newer call (another iteration or agent) wins. The first
// (the grid) comes before the others: until it is drawn the page is short and every panel would look near the
// screen, so their figures would be built and drawn at the same time as the one the reader waits for.
async function drawPanels(panels, ticket) {
  const [first, ...rest] = panels;
  if (first) await drawPanel(first, ticket);
  await Promise.all(rest.map((p) => drawPanel(p, ticket)));
}

// A panel asks for its figure when it comes near the screen.
async function drawPanel(panel, ticket) {
  try {
    await nearViewport(document.getElementById(`fig-${panel.name}`));
    if (ticket !== state.drawing) return;
    const request = api(`/jobs/${jobId}/figures/${panel.name}?${figureQuery(panel)}`);
    loadPlotly("2d");  // its evaluation blocks the page (a few hundred ms): once the figure is being built
    const figure = await request;
    const current = () => ticket === state.drawing;
    if (current()) await drawFigure(panel.name, figure, { knownAgent: (id) => id in state.colors, current });
    if (current() && panel.name === "grid" && state.reveal && state.agent) {
      state.reveal = false;
      revealTrace(document.getElementById("fig-grid"), `${state.agent} path`);
    }
  } catch (err) {
    if (ticket !== state.drawing) return;
    if (err.status === 422) showPanelState(panel.name, err.message);  // this figure does not apply to this run
    else showPanelState(panel.name, `Could not load this figure: ${err.message}`, true);
  }
}

function iterationInfo(value) {
  const best = state.job && state.job.summary ? state.job.summary.best_iteration : null;
  if (value === "final") {
    return isRepaired(state.job) ? `the final joint plan: iteration ${best}'s, repaired` : `the final joint plan: iteration ${best}'s`;
  }
  const it = state.iterations.find((summary) => String(summary.index) === String(value));
  if (!it) return "";
  return `${it.n_conflicts} exact (${it.n_vertex} vertex, ${it.n_swap} swap), ${it.n_residual} residual ` +
         `detections; ${it.n_replanned} agent${it.n_replanned === 1 ? "" : "s"} replanned`;
}

async function selectIteration(value) {
  state.selected = value;
  const ticket = ++state.drawing;
  const shown = ++state.showing;
  document.getElementById("iteration").value = String(value);
  showEmpty("");
  PANELS.forEach((p) => showPanelState(p.name, "Loading…"));
  document.getElementById("iteration-info").textContent = iterationInfo(value);
  drawPanels(PANELS, ticket);  // not awaited: a panel draws when scrolled to, and the page goes on following the run
  // The constraints and planner calls (a 200-agent iteration's record is about a megabyte) load when scrolled to.
  // The final plan comes from the best iteration (repaired or not): its constraints and calls led to it.
  const best = state.job && state.job.summary ? state.job.summary.best_iteration : null;
  const recordNumber = value === "final" ? best : value;
  const constraintsBox = document.getElementById("constraints");
  const callsBox = document.getElementById("planner-calls");
  [constraintsBox, callsBox].forEach((box) => box.replaceChildren(el("div", { class: "state", text: "Loading…" })));
  await nearViewport(constraintsBox);
  if (shown !== state.showing) return;
  try {
    // the planner calls with their prompts and answers, which the iteration's document leaves out
    const [constraints, calls] = recordNumber ? await Promise.all([
      api(`/jobs/${jobId}/iterations/${recordNumber}/constraints`),
      api(`/jobs/${jobId}/iterations/${recordNumber}/planner-calls`)]) : [null, null];
    if (shown !== state.showing) return;
    renderConstraints(constraintsBox, constraints ? constraints.data : [], state.colors);
    renderPlannerCalls(callsBox, calls ? calls.data : [], state.colors);
  } catch (err) {
    if (shown !== state.showing) return;
    constraintsBox.replaceChildren(el("div", { class: "state error", text: err.message }));
    callsBox.replaceChildren();
  }
}

// ---------------------------------------------------------------- highlighting one agent

function renderAgentChoices() {
  const ids = Object.keys(state.colors);
  const list = document.getElementById("agent-ids");
  if (list.children.length !== ids.length) list.replaceChildren(...ids.map((id) => el("option", { value: id })));
}

function renderAgentInfo(problem) {
  const info = document.getElementById("agent-info");
  const input = document.getElementById("agent");
  input.setAttribute("aria-invalid", problem ? "true" : "false");
  info.classList.toggle("error", Boolean(problem));
  if (problem) { info.textContent = problem; return; }
  if (!state.agent) { info.textContent = "Type or pick an agent id, or click an agent in a figure."; return; }
  info.replaceChildren(el("span", { class: "swatch", style: `background:${state.colors[state.agent]}` }),
    el("b", { text: state.agent }), " highlighted: its path on the grid, its conflicts, its rows; the others dimmed.");
}

// Highlights `id` (null: none) in every panel that shows agents, keeping the iteration shown.
async function pickAgent(id) {
  const wanted = id ? id.trim() : "";
  if (wanted && !(wanted in state.colors)) {
    const ids = Object.keys(state.colors);
    renderAgentInfo(`No agent "${wanted}" in this run (its agents: ${ids.slice(0, 6).join(", ")}` +
                    `${ids.length > 6 ? ", …" : ""}).`);
    return;
  }
  if ((wanted || null) === state.agent) { renderAgentInfo(null); return; }
  state.agent = wanted || null;
  state.reveal = Boolean(state.agent);
  document.getElementById("agent").value = state.agent || "";
  const url = new URL(location.href);
  if (state.agent) url.searchParams.set("agent", state.agent); else url.searchParams.delete("agent");
  history.replaceState(null, "", url);
  renderAgentInfo(null);
  if (state.selected === null) return;
  await drawPanels(PANELS.filter((p) => p.agent), ++state.drawing);
}

async function refresh() {
  const [job, iterations, index] = await Promise.all([
    api(`/jobs/${jobId}`), api(`/jobs/${jobId}/iterations`), api(`/jobs/${jobId}/figures`)]);
  state.job = job;
  state.iterations = iterations.data || [];
  state.colors = index.agent_colors || {};
  if (state.agent && !(state.agent in state.colors)) {
    renderAgentInfo(`No agent "${state.agent}" in this run.`);
    state.agent = null;
  } else if (state.agent) {
    renderAgentInfo(null);
  }
  const latest = state.iterations.length ? state.iterations[state.iterations.length - 1].index : null;
  // a finished run opens on its final plan (repaired if it was); a running one follows its latest iteration
  if (!state.pinned || state.selected === null) state.selected = hasFinal() ? "final" : latest;
  renderSelector();
  const key = drawKey(state.selected);
  // the grid's figure is asked for first, then the summary and the agent list are rendered while it is built
  const selecting = latest !== null && key !== state.drawnKey ? selectIteration(state.selected) : null;
  if (selecting) state.drawnKey = key;
  renderJob(job);
  renderAgentChoices();
  if (latest === null) {
    showEmpty(FINISHED.has(job.status) ? "This run recorded no iterations." : "Waiting for the first iteration…");
  }
  await selecting;
}

// What the panels drawn show: a new iteration, the job's end or its final analysis landing redraws them.
function drawKey(selected) {
  return `${selected}:${state.iterations.length}:${state.job.status}:${state.job.analysis_status}`;
}

// Events come in bursts (a replay of the past on connect): refresh once per burst.
let refreshPending = null;
function scheduleRefresh() {
  if (refreshPending) return;
  refreshPending = setTimeout(() => { refreshPending = null; refresh().catch(() => {}); }, 200);
}

function setLive(text) { document.getElementById("live").textContent = text; }

// While the job runs: follow its server-sent events; fall back to polling if the stream breaks, and
// reconnect with Last-Event-ID so the server sends only the iterations not seen yet.
async function follow() {
  let lastEventId = null;
  while (state.job && !FINISHED.has(state.job.status)) {
    setLive("● live");
    const stream = streamEvents(`/jobs/${jobId}/events`, scheduleRefresh, { lastEventId });
    try {
      await stream.done;
    } catch (err) {
      setLive("● live (polling)");
      await new Promise((resolve) => setTimeout(resolve, POLL_MS));
    }
    lastEventId = stream.lastEventId() || lastEventId;
    await refresh();
  }
  while (state.job && state.job.analysis_status === "pending") {  // the plans are out; their analysis follows
    setLive("● analysing the final plans");
    await new Promise((resolve) => setTimeout(resolve, POLL_MS));
    await refresh();
  }
  setLive("");
}

document.addEventListener("DOMContentLoaded", async () => {
  buildPanels(document.getElementById("panels"));
  document.getElementById("iteration").addEventListener("change", (event) => {
    state.pinned = true;
    state.drawnKey = drawKey(event.target.value);
    selectIteration(event.target.value);
  });
  document.getElementById("agent").value = state.agent || "";
  document.getElementById("agent-form").addEventListener("submit", (event) => {
    event.preventDefault();
    pickAgent(document.getElementById("agent").value);
  });
  document.getElementById("agent").addEventListener("change", (event) => pickAgent(event.target.value));
  document.getElementById("agent-clear").addEventListener("click", () => pickAgent(null));
  onAgentPicked(pickAgent);
  try {
    await refresh();
  } catch (err) {
    document.getElementById("job-error").textContent =
      err.status === 404 ? `There is no run ${jobId}.` : `Could not load this run: ${err.message}`;
    document.getElementById("job-summary").replaceChildren();
    document.getElementById("panels").hidden = true;
    return;
  }
  follow();
});
