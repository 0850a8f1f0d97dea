// The admin dashboard: one JSON overview polled every few seconds (no reload), tables rebuilt with
// textContent only, and server-drawn SVG plots whose URLs change only when their data does.

import { api, setMessage } from "./api.js";

const app = document.getElementById("admin-app");
const REFRESH_MS = Number(app.dataset.refreshMs) || 5000;
const $ = (id) => document.getElementById(id);
// Costs are in the paper's units, where one analytical label costs 0.0001: three decimals.
const fmtCost = (x) => Number(x).toFixed(3);

function cell(row, text, cls) {
  const td = document.createElement("td");
  td.textContent = text;
  if (cls) td.className = cls;
  row.appendChild(td);
  return td;
}

function fillRows(body, rows, emptyText, columns) {
  // A refresh must not take the keyboard's place: the link that had the focus is found again
  // (by its href) among the new rows and focused there, else focus would fall to the page.
  const active = document.activeElement;
  const focusedHref = body.contains(active) ? active.getAttribute("href") : null;
  body.replaceChildren();
  if (!rows.length) {
    const tr = document.createElement("tr");
    const td = cell(tr, emptyText);
    td.colSpan = columns;
    body.appendChild(tr);
    return;
  }
  for (const r of rows) body.appendChild(r);
  if (focusedHref) {
    const again = [...body.querySelectorAll("a[href]")].find((a) => a.getAttribute("href") === focusedHref);
    if (again) again.focus({ preventScroll: true });
  }
}

function runRow(run) {
  const tr = document.createElement("tr");
  tr.dataset.runId = run.id;
  // The name links to the run's own page (its controls, rounds, roll-outs): the console.
  const link = document.createElement("a");
  link.href = `/admin/runs/${run.id}`;
  link.textContent = `${run.name} (#${run.id})`;
  cell(tr, "").appendChild(link);
  const pill = document.createElement("span");
  pill.className = `status-pill ${run.status}`;
  pill.textContent = run.status.replaceAll("_", " ");
  cell(tr, "").appendChild(pill);
  cell(tr, run.current_tier ? `${run.current_tier}${run.current_tier_simulated ? " (simulated)" : ""}` : "–");
  cell(tr, String(run.round), "num");
  cell(tr, run.tiers.map((t) => `${t.tier}${t.simulated ? " (simulated)" : ""} ×${t.demos}`).join(" → "));
  cell(tr, fmtCost(run.cost), "num");
  cell(tr, run.best_score == null ? "–" : `${run.best_score.toFixed(2)} / 2`, "num");
  const links = cell(tr, "");
  for (const [format, text] of [["jsonl", "JSON lines"], ["npz", "NPZ"]]) {
    const a = document.createElement("a");
    a.href = `/api/v1/runs/${run.id}/dataset?format=${format}`;
    a.textContent = text;
    a.setAttribute("aria-label", `Download run ${run.name}'s labels as ${text}`);
    if (links.childNodes.length) links.append(" · ");
    links.appendChild(a);
  }
  return tr;
}

function tierRow(t) {
  const tr = document.createElement("tr");
  cell(tr, t.simulated ? `${t.tier} (simulated)` : t.tier);
  cell(tr, String(t.labels), "num");
  cell(tr, String(t.demos), "num");
  cell(tr, fmtCost(t.cost), "num");
  return tr;
}

function personRow(p) {
  const tr = document.createElement("tr");
  cell(tr, p.username); // textContent: a name is never markup
  cell(tr, p.role);
  cell(tr, String(p.labels), "num");
  cell(tr, String(p.demos), "num");
  cell(tr, fmtCost(p.earned), "num");
  const practice = p.practice_answered ? ` (practice: ${p.practice_agreed} of ${p.practice_answered})` : "";
  cell(tr, `${p.known_answers ? `${p.agreed} of ${p.known_answers} agreed` : "none yet"}${practice}`, "num");
  cell(tr, p.quality == null ? "–" : `${Math.round(p.quality * 100)}%`, "num");
  return tr;
}

function setPlot(img, url) {
  if (img.getAttribute("src") !== url) img.setAttribute("src", url);
}

function runPlots(runs) {
  const box = $("run-plots");
  const wanted = new Set(runs.map((r) => String(r.id)));
  for (const fig of [...box.children]) if (!wanted.has(fig.dataset.runId)) fig.remove();
  for (const run of runs) {
    let fig = box.querySelector(`figure[data-run-id="${run.id}"]`);
    if (!fig) {
      fig = document.createElement("figure");
      fig.dataset.runId = String(run.id);
      const img = document.createElement("img");
      img.className = "score-plot";
      const cap = document.createElement("figcaption");
      fig.append(img, cap);
      box.appendChild(fig);
    }
    const img = fig.querySelector("img");
    img.alt = `Run ${run.name}: score against cumulative cost`;
    setPlot(img, run.score_plot_url);
    fig.querySelector("figcaption").textContent = `${run.name} (#${run.id}): ${run.evaluations} evaluated polic${run.evaluations === 1 ? "y" : "ies"}`;
  }
}

async function refresh() {
  try {
    const { data } = await api("GET", "/admin/overview");
    $("total-cost").textContent = fmtCost(data.totals.cost);
    $("total-labels").textContent = String(data.totals.labels);
    $("total-demos").textContent = String(data.totals.demos);
    $("total-runs").textContent = String(data.totals.runs);
    fillRows($("runs-body"), data.runs.map(runRow), "No runs yet.", 8);
    fillRows($("tiers-body"), data.by_tier.map(tierRow), "Nothing charged yet.", 4);
    fillRows($("people-body"), data.people.map(personRow), "No people yet.", 7);
    setPlot($("cost-over-time"), data.plots.cost_over_time);
    setPlot($("labels-by-tier"), data.plots.labels_by_tier);
    runPlots(data.runs);
    $("updated").textContent = `Updated ${new Date(data.generated_at).toLocaleTimeString()}.`;
    setMessage($("status"), "");
  } catch (err) {
    setMessage($("status"), `Could not refresh: ${err.message}. Retrying.`, "error");
  } finally {
    setTimeout(refresh, REFRESH_MS);
  }
}

window.ladder = { refresh };
refresh();
