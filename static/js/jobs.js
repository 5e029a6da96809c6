// The runs page: start a solve, list every run with its outcome, refresh while runs are active.
"use strict";

const REFRESH_ACTIVE_MS = 1500;
const REFRESH_IDLE_MS = 8000;
let refreshTimer = null;

function presetNames(data) {
  const list = Array.isArray(data) ? data : (data && (data.data || data.presets)) || [];
  return list.map((p) => (typeof p === "string" ? p : p.name)).filter(Boolean);
}

async function loadPresets() {
  const select = document.getElementById("preset");
  try {
    const names = presetNames(await api("/presets"));
    if (names.length) select.replaceChildren(...names.map((n) => el("option", { value: n, text: n })));
  } catch (err) {
    document.getElementById("solve-error").textContent = `Could not load the presets: ${err.message}`;
  }
}

// The LLM profiles (GET /llm/profiles): choosing one runs its LLM planner, whatever the planner field says.
function profileLabel(p) {
  const price = p.price_input_per_mtok == null ? "no prices"
    : `$${p.price_input_per_mtok}/$${p.price_output_per_mtok} per Mtok`;
  return `${p.name} · ${p.kind} · ${p.model || "no model"} · ${price}`;
}

async function loadProfiles() {
  const select = document.getElementById("profile");
  try {
    const profiles = (await api("/llm/profiles")).data || [];
    select.append(...profiles.map((p) => el("option", { value: p.name, text: profileLabel(p) })));
  } catch (err) {
    document.getElementById("solve-error").textContent = `Could not load the LLM profiles: ${err.message}`;
  }
}

function sourceChanged() {
  const source = document.querySelector('input[name="source"]:checked').value;
  document.getElementById("preset-fields").hidden = source !== "preset";
  document.getElementById("instance-fields").hidden = source !== "instance";
  document.getElementById("movingai-fields").hidden = source !== "movingai";
}

// The multipart body of POST /instances/movingai, or an Error naming the field that is missing.
function movingaiUpload() {
  const files = {};
  for (const [name, id] of [["map", "movingai-map"], ["scen", "movingai-scen"]]) {
    const file = document.getElementById(id).files[0];
    if (!file) throw new Error(`${name}: choose the .${name} file`);
    files[name] = file;
  }
  const agents = document.getElementById("movingai-agents").value.trim();
  if (!/^[0-9]+$/.test(agents) || Number(agents) < 1) throw new Error("agents: enter a number of agents from 1");
  const upload = new FormData();
  upload.append("map", files.map, files.map.name);
  upload.append("scen", files.scen, files.scen.name);
  upload.append("agents", agents);
  return upload;
}

// The request body, or an Error naming the field that is wrong before anything is sent.
function solveBody(form) {
  const number = (id) => {
    const input = document.getElementById(id);
    const value = input.value.trim();
    if (value === "" || Number.isNaN(Number(value))) throw new Error(`${input.name}: enter a number`);
    return Number(value);
  };
  const config = {
    planner: form.planner.value,
    method: form.method.value,
    max_iterations: number("max-iterations"),
    repair: form.repair.value,
    noise: number("noise"),
  };
  if (form.profile.value) config.llm = { profile: form.profile.value };
  if (document.getElementById("source-preset").checked) {
    return { preset: form.preset.value, seed: number("seed"), config };
  }
  if (document.getElementById("source-movingai").checked) return { upload: movingaiUpload(), config };
  const text = document.getElementById("instance-json").value.trim();
  if (!text) throw new Error("instance: paste the instance JSON");
  let instance;
  try { instance = JSON.parse(text); } catch (err) { throw new Error(`instance: not valid JSON (${err.message})`); }
  return { instance, config };
}

async function submitSolve(event) {
  event.preventDefault();
  const form = event.target;
  const errorBox = document.getElementById("solve-error");
  const status = document.getElementById("solve-status");
  const button = document.getElementById("submit-solve");
  errorBox.textContent = "";
  let body;
  try { body = solveBody(form); } catch (err) { errorBox.textContent = err.message; return; }
  button.disabled = true;
  status.textContent = "Submitting…";
  try {
    if (body.upload) {
      status.textContent = "Importing the MovingAI files…";
      body = { instance: await api("/instances/movingai", { method: "POST", body: body.upload }), config: body.config };
      status.textContent = "Submitting…";
    }
    const accepted = await api("/solve", { method: "POST", body });
    status.replaceChildren("Started ", el("a", { href: `/dashboard/jobs/${accepted.job_id}`, text: accepted.job_id }), ".");
    await refreshRuns();
  } catch (err) {
    status.textContent = "";
    errorBox.textContent = err.message;
  } finally {
    button.disabled = false;
  }
}

function outcome(job) {
  const s = job.summary;
  if (!s) return job.error ? el("span", { class: "pill failed", title: job.error, text: "error" }) : "—";
  const pills = [el("span", { class: `pill ${s.converged ? "converged" : "not-converged"}`,
                              text: s.converged ? "converged" : "not converged" })];
  if (s.repaired) pills.push(" ", el("span", { class: "pill repaired", text: "repaired" }));
  const u = job.usage || {};
  if (u.planner_fallbacks) {  // amber: plans the planner did not make
    pills.push(" ", el("span", { class: "pill fallback",
                                 text: `${u.planner_fallbacks} of ${u.planner_calls} plans from the fallback` }));
  }
  return el("span", {}, ...pills);
}

function configText(job) {
  const c = job.config || {};
  const source = job.source && job.source.kind === "preset" ? `${job.source.preset} #${job.source.seed}` : job.instance_name;
  return `${source} · ${job.n_agents} agents · ${c.planner || "builtin"} · ${c.method || "tensor_coord"}`;
}

function usageText(usage) {
  const u = usage || {};
  const cost = u.cost_usd == null ? "" : ` · $${u.cost_usd.toFixed(4)}`;
  return `${u.planner_calls || 0} · ${(u.prompt_tokens || 0) + (u.completion_tokens || 0)}${cost}`;
}

function runRow(job) {
  const s = job.summary;
  const progress = job.progress ? `${job.progress.iteration}/${job.progress.max_iterations}` : "—";
  return el("tr", { "data-job": job.id },
    el("td", {}, el("a", { href: `/dashboard/jobs/${job.id}`, title: job.id, text: job.id.slice(0, 10) })),
    el("td", {}, el("span", { class: `pill ${job.status}`, text: job.status })),
    el("td", { text: configText(job) }),
    el("td", { class: "num", text: progress }),
    el("td", { class: "num", text: s ? s.conflicts : "—" }),
    el("td", { class: "num", text: s ? fixed(s.cc) : "—" }),
    el("td", { class: "num", text: usageText(job.usage) }),
    el("td", {}, outcome(job)),
    el("td", { class: "muted", text: new Date(job.created_at).toLocaleString() }));
}

async function refreshRuns() {
  clearTimeout(refreshTimer);
  const box = document.getElementById("runs");
  let active = false;
  try {
    const page = await api("/jobs?limit=100");
    const jobs = page.data || [];
    document.getElementById("runs-count").textContent = `${page.count} run${page.count === 1 ? "" : "s"}`;
    active = jobs.some((j) => j.status === "queued" || j.status === "running");
    if (!jobs.length) {
      box.replaceChildren(el("div", { class: "state", text: "No runs yet: start a solve above." }));
    } else {
      const head = el("thead", {}, el("tr", {}, ...["Run", "Status", "Configuration", "Iteration", "Conflicts", "CC",
        "Planner calls · tokens · cost", "Outcome", "Created"].map((h, i) => el("th", { class: i >= 3 && i <= 6 ? "num" : null, text: h }))));
      box.replaceChildren(el("table", { id: "runs-table" }, head, el("tbody", {}, ...jobs.map(runRow))));
    }
  } catch (err) {
    box.replaceChildren(el("div", { class: "state error", role: "alert", text: `Could not load the runs: ${err.message}` }));
  }
  refreshTimer = setTimeout(refreshRuns, active ? REFRESH_ACTIVE_MS : REFRESH_IDLE_MS);
}

document.addEventListener("DOMContentLoaded", () => {
  document.querySelectorAll('input[name="source"]').forEach((r) => r.addEventListener("change", sourceChanged));
  document.getElementById("solve-form").addEventListener("submit", submitSolve);
  document.getElementById("api-key").addEventListener("change", refreshRuns);
  loadPresets();
  loadProfiles();
  refreshRuns();
});
