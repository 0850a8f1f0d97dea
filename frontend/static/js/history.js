// The person's own record (GET /api/v1/me/submissions): totals and one row per roll-out.

import { api, setMessage } from "./api.js";

const $ = (id) => document.getElementById(id);

function cell(text, className = "") {
  const td = document.createElement("td");
  td.textContent = text;
  if (className) td.className = className;
  return td;
}

async function main() {
  let data;
  try {
    data = (await api("GET", "/me/submissions")).data;
  } catch (err) {
    setMessage($("status"), `Could not load your record: ${err.message}`, "error");
    return;
  }
  $("earned").textContent = data.earned.toFixed(3);
  $("rollouts").textContent = String(data.rollouts);
  $("labels").textContent = String(data.labels);
  $("unsure").textContent = String(data.unsure);
  const t = data.tutorial;
  $("tutorial-state").textContent = t.finished
    ? `Tutorial finished (${t.answered} of ${t.total} practice frames answered).`
    : `Tutorial: ${t.answered} of ${t.total || "its"} practice frames answered.`;
  const body = $("history-body");
  body.replaceChildren();
  if (!data.submissions.length) {
    const tr = document.createElement("tr");
    const td = cell("Nothing submitted yet.");
    td.colSpan = 7;
    tr.append(td);
    body.append(tr);
    return;
  }
  for (const s of data.submissions) {
    const tr = document.createElement("tr");
    const when = new Date(s.submitted_at);
    tr.append(
      cell(Number.isNaN(when.getTime()) ? s.submitted_at : when.toLocaleString()),
      cell(`${s.run_name} (#${s.run_id})`),
      cell(String(s.rollout_id), "num"),
      cell(s.tier),
      cell(String(s.labels), "num"),
      cell(String(s.unsure), "num"),
      cell(s.cost.toFixed(3), "num"),
    );
    body.append(tr);
  }
}

main();
