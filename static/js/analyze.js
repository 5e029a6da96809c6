// The analyze page: score a pasted or uploaded joint plan and draw the same panels as a run.
"use strict";

const EXAMPLE = {
  plans: {
    r0: ["move-E", "move-E", "move-E", "move-E", "wait", "wait"],
    r1: ["move-N", "move-N", "move-N", "move-N", "wait", "wait"],
    r2: ["move-W", "move-W", "move-S", "move-S", "move-W", "move-S"],
  },
  instance: {
    name: "crossing",
    grid: { width: 5, height: 5, obstacles: [[1, 1], [3, 3]] },
    horizon: 6,
    agents: [
      { id: "r0", start: [0, 2], goal: [4, 2] },
      { id: "r1", start: [2, 0], goal: [2, 4] },
      { id: "r2", start: [4, 4], goal: [1, 0] },
    ],
  },
};

function analyzeBody() {
  const text = document.getElementById("plan-json").value.trim();
  if (!text) throw new Error("plans: paste a joint plan or upload a file");
  let doc;
  try { doc = JSON.parse(text); } catch (err) { throw new Error(`plans: not valid JSON (${err.message})`); }
  if (Array.isArray(doc) || (doc && doc.plans === undefined)) doc = { plans: doc };
  const params = {};
  for (const name of ["gamma", "epsilon", "tau"]) {
    const value = document.getElementById(name).value.trim();
    if (value === "") continue;
    if (Number.isNaN(Number(value))) throw new Error(`params.${name}: enter a number`);
    params[name] = Number(value);
  }
  return { ...doc, params: { ...(doc.params || {}), ...params } };
}

function renderScores(result) {
  const a = result.analysis || {};
  const box = document.getElementById("analysis-summary");
  const exact = result.conflicts;
  box.replaceChildren(
    statCard("CC = (R* − N) / N", fixed(a.cc), "stat-cc"), statCard("R*", fmt(a.cp_rank), "stat-rank"),
    statCard("exact conflicts", exact ? exact.length : "needs the instance", "stat-conflicts"),
    statCard("vertex: simulator / occupancy Σc O·O",
             exact ? `${a.vertex_conflicts} / ${a.occupancy_vertex_conflicts}` : "needs the instance", "stat-occupancy"),
    statCard("residual detections", (a.residual_conflicts || []).length + (a.residual_conflicts_omitted || 0)),
    statCard("CP error at R*", fmt(a.relative_error)));
  const notes = [];
  if (!exact) notes.push("Without the instance there are no positions: exact conflicts and the grid need it.");
  if (a.padded && Object.keys(a.padded).length) {
    notes.push(`Padded with wait to the horizon: ${Object.entries(a.padded).map(([k, v]) => `${k} +${v}`).join(", ")}.`);
  }
  const d = a.detector;
  if (d) {
    notes.push(`The residual detector flagged ${d.detected} (pair, timestep) cells, the simulator found ${d.actual} ` +
               `conflicts, ${d.true_positives} matched (precision ${fmt(d.precision)}, recall ${fmt(d.recall)}).`);
  }
  document.getElementById("analysis-notes").textContent = notes.join(" ");
  document.getElementById("scores").hidden = false;
}

async function submitAnalyze(event) {
  event.preventDefault();
  const errorBox = document.getElementById("analyze-error");
  const status = document.getElementById("analyze-status");
  const button = document.getElementById("submit-analyze");
  errorBox.textContent = "";
  let body;
  try { body = analyzeBody(); } catch (err) { errorBox.textContent = err.message; return; }
  button.disabled = true;
  status.textContent = "Analyzing…";
  try {
    const result = await api("/figures/analyze", { method: "POST", body });
    renderScores(result);
    document.getElementById("empty").hidden = true;
    const panels = document.getElementById("panels");
    panels.hidden = false;
    buildPanels(panels);
    // each panel draws when it is scrolled near
    PANELS.forEach((p) => drawFigure(p.name, result.figures[p.name]).catch((err) => showPanelState(p.name, err.message, true)));
    status.textContent = "Done.";
  } catch (err) {
    status.textContent = "";
    errorBox.textContent = err.message;
  } finally {
    button.disabled = false;
  }
}

function loadFile(event) {
  const file = event.target.files[0];
  if (!file) return;
  const reader = new FileReader();
  reader.onload = () => { document.getElementById("plan-json").value = reader.result; };
  reader.onerror = () => { document.getElementById("analyze-error").textContent = `Could not read ${file.name}.`; };
  reader.readAsText(file);
}

document.addEventListener("DOMContentLoaded", () => {
  loadPlotly("2d");  // ready by the time a plan is pasted and analysed
  document.getElementById("analyze-form").addEventListener("submit", submitAnalyze);
  document.getElementById("plan-file").addEventListener("change", loadFile);
  document.getElementById("load-example").addEventListener("click", () => {
    document.getElementById("plan-json").value = JSON.stringify(EXAMPLE, null, 2);
  });
});
