// One experiment (GET /experiments/{id}): its progress, the table per cell, and exact conflicts per iteration
// as the paper's Figure 4, one series per (problem, profile) of the tensor_coord method; refreshed until done.
"use strict";

const experimentId = decodeURIComponent(location.pathname.split("/").filter(Boolean).pop());
const REFRESH_MS = 2000;

function number(value, digits = 2) {
  return value == null ? "—" : Number(value).toFixed(digits);
}

function cellRows(cells) {
  const head = ["Problem", "Method", "Profile", "Jobs", "Success", "Mean iterations", "Conflicts per iteration",
                "Tokens", "Cost", "Mean wall time"];
  const rows = cells.map((c) => el("tr", {},
    ...[c.problem, c.method, c.profile || "—", `${c.finished}/${c.jobs}`,
        c.success_rate == null ? "—" : `${Math.round(100 * c.success_rate)}%`, number(c.mean_iterations),
        c.conflicts_per_iteration.map((v) => number(v, 1)).join(" → ") || "—",
        String(c.prompt_tokens + c.completion_tokens),
        c.cost_usd == null ? "—" : `$${c.cost_usd.toFixed(4)}`, `${number(c.wall_seconds)} s`]
      .map((text) => el("td", { text }))));
  return [el("thead", {}, el("tr", {}, ...head.map((text) => el("th", { text })))), el("tbody", {}, ...rows)];
}

async function drawFigure(cells) {
  const loop = cells.filter((c) => c.method === "tensor_coord" && c.conflicts_per_iteration.length);
  const box = document.getElementById("experiment-figure");
  if (!loop.length) {
    box.replaceChildren(el("p", { class: "state", text: "No tensor_coord cell has finished an iteration yet." }));
    return;
  }
  const Plotly = await loadPlotly("2d");
  const data = loop.map((c) => ({
    type: "scatter", mode: "lines+markers", name: `${c.problem} · ${c.profile || "no profile"}`,
    x: c.conflicts_per_iteration.map((_, k) => k + 1), y: c.conflicts_per_iteration,
  }));
  Plotly.react(box, data, { xaxis: { title: { text: "iteration" }, dtick: 1 },
                            yaxis: { title: { text: "mean exact conflicts" }, rangemode: "tozero" },
                            margin: { t: 10 }, height: 360 }, { displaylogo: false, responsive: true });
}

async function refresh() {
  const error = document.getElementById("experiment-error");
  try {
    const doc = await api(`/experiments/${experimentId}`);
    error.textContent = "";
    document.getElementById("experiment-progress").textContent =
      `${doc.progress.finished} of ${doc.progress.jobs} jobs finished`;
    document.getElementById("experiment-cells").replaceChildren(...cellRows(doc.cells));
    await drawFigure(doc.cells);
    if (doc.progress.finished < doc.progress.jobs) setTimeout(refresh, REFRESH_MS);
  } catch (err) {
    error.textContent = err.message;
  }
}

document.addEventListener("DOMContentLoaded", () => {
  document.getElementById("experiment-id").textContent = experimentId;
  document.getElementById("experiment-csv").href = `/experiments/${experimentId}.csv`;
  document.getElementById("api-key").addEventListener("change", refresh);
  refresh();
});
