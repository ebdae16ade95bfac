// Experiments panel: start a condition, follow its progress, download its recording.
// Uses api(), $, detailText() and showResult() of app.js (loaded first).
"use strict";

const EXP_ACTIVE_MS = 1000;   // poll period while a run is active
const EXP_IDLE_MS = 5000;     // and otherwise
const expUi = { timer: null, available: true };

function experimentBody() {
  const choice = $("exp-condition").value;
  const body = { realtime: $("exp-realtime").checked };
  const duration = parseFloat($("exp-duration").value);
  if (isFinite(duration)) body.duration_s = duration;
  const mode = $("exp-mode").value;
  if (mode && choice !== "1" && choice !== "2") body.assist_mode = mode;
  if (choice === "seq") body.sequence = ["1", "2", "3"];
  else body.condition = choice;
  if (choice === "frf") delete body.duration_s; // the chirp sets its own length
  return body;
}

async function startExperiment(ev) {
  ev.preventDefault();
  const r = await api("POST", "/api/experiments", experimentBody());
  if (r.ok) showResult("exp-result", "started " + (r.data && r.data.id), "ok");
  else showResult("exp-result", "refused (" + r.status + "): " + detailText(r.data), "refused");
  loadExperiments();
}

async function saveCapture() {
  const r = await api("POST", "/api/capture", { note: "dashboard" });
  if (r.ok) showResult("exp-result", "capture accepted: the window around now is being saved", "ok");
  else showResult("exp-result", "capture refused (" + r.status + "): " + detailText(r.data), "refused");
}

async function cancelExperiment(id) {
  const r = await api("POST", "/api/experiments/" + encodeURIComponent(id) + "/cancel");
  if (!r.ok) showResult("exp-result", "cancel refused (" + r.status + "): " + detailText(r.data), "refused");
  loadExperiments();
}

function link(href, text) {
  const a = document.createElement("a");
  a.href = href; a.textContent = text;
  return a;
}

function summaryTable(rows) {
  // One row per condition; the columns are whatever the summary table carries.
  const table = document.createElement("table");
  table.className = "readout exp-table";
  const cols = Object.keys(rows[0]);
  const head = table.insertRow();
  for (const c of cols) { const th = document.createElement("th"); th.textContent = c; head.append(th); }
  for (const row of rows) {
    const tr = table.insertRow();
    for (const c of cols) {
      const v = row[c];
      tr.insertCell().textContent = typeof v === "number" ? num(v, 2) : (v === null || v === undefined ? "—" : String(v));
    }
  }
  return table;
}

function renderRun(run) {
  const li = document.createElement("li");
  li.className = "exp-run";
  li.dataset.id = run.id;
  li.dataset.status = run.status;
  const title = document.createElement("div");
  const progress = typeof run.progress === "number" ? " " + Math.round(run.progress * 100) + " %" : "";
  const what = (run.conditions || []).filter((c) => c !== null).join(" → ") || run.kind || "";
  title.textContent = run.id + " · " + what + " · " + run.status + progress + (run.error ? " · " + run.error : "");
  li.append(title);
  const links = document.createElement("div");
  links.className = "row small";
  const base = "/api/experiments/" + encodeURIComponent(run.id);
  links.append(link(base + "/data.csv", "CSV"), link(base + "/data.mcap", "MCAP"), link(base, "summary (JSON)"));
  if (run.status === "done" && (run.conditions || []).length > 1) links.append(link(base + "/comparison.png", "comparison PNG"));
  if (run.status === "done" && (run.conditions || []).some((c) => c && String(c).startsWith("frf"))) {
    links.append(link(base + "/frequency-response", "measured vs model FRF"));
  }
  if (run.status === "running" || run.status === "queued") {
    const b = document.createElement("button");
    b.className = "btn"; b.type = "button"; b.textContent = "Cancel";
    b.addEventListener("click", () => cancelExperiment(run.id));
    links.append(b);
  }
  li.append(links);
  if (Array.isArray(run.table) && run.table.length) li.append(summaryTable(run.table));
  return li;
}

async function loadExperiments() {
  const el = $("experiments");
  let r;
  try { r = await api("GET", "/api/experiments"); } catch (_) { r = { ok: false, status: 0 }; }
  if (r.status === 404 || r.status === 405) {
    expUi.available = false;
    el.textContent = "not available on this server";
    $("exp-start").disabled = true;
    return EXP_IDLE_MS;
  }
  if (!r.ok) { el.textContent = "not available (" + r.status + ")"; return EXP_IDLE_MS; }
  const runs = Array.isArray(r.data) ? r.data : [];
  el.replaceChildren();
  if (!runs.length) { el.textContent = "no runs yet"; return EXP_IDLE_MS; }
  const ul = document.createElement("ul");
  ul.className = "exp-list";
  for (const run of runs.slice(0, 20)) ul.append(renderRun(run));
  el.append(ul);
  const active = runs.some((x) => ["queued", "running", "analysing"].includes(x.status));
  return active ? EXP_ACTIVE_MS : EXP_IDLE_MS;
}

async function experimentsLoop() {
  const next = await loadExperiments().catch(() => EXP_IDLE_MS);
  expUi.timer = setTimeout(experimentsLoop, next);
}

$("exp-form").addEventListener("submit", startExperiment);
$("exp-capture").addEventListener("click", saveCapture);
experimentsLoop();
