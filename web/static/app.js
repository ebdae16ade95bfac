// Dashboard logic: polls the REST API, previews a config change (Bode + stability) before it is
// applied, applies it with PATCH, and shows the guard's refusal. Plain JS, no build step.
"use strict";

const TOKEN_KEY = "powersteer.token";
const STATE_PERIOD_MS = 200;   // /api/state at 5 Hz
const CONFIG_PERIOD_MS = 1000; // /api/config and /api/sim at 1 Hz (REST changes show within 1 s)
const STATUS_PERIOD_MS = 1000; // /api/status at 1 Hz
const PREVIEW_DEBOUNCE_MS = 250;

const $ = (id) => document.getElementById(id);
const CONFIG_FIELDS = ["omega_c_hz", "spring", "assist_mode", "proportional_gain", "standstill_mode", "handover_speed_m_s",
  "handover_hysteresis_m_s", "bicycle_low_gain", "estimate_load", "seat_load_kg"];
const SIM_FIELDS = ["mass_kg", "rider_profile"];
const NUMERIC = new Set(["omega_c_hz", "proportional_gain", "mass_kg", "handover_speed_m_s", "handover_hysteresis_m_s",
  "bicycle_low_gain", "seat_load_kg"]);
const BOOLEAN = new Set(["estimate_load"]);

const ui = {
  running: null,       // last GET /api/config body
  runningSim: null,    // last GET /api/sim body (null: no sim backend)
  shown: {},           // field -> value last mirrored into the form
  requiresToken: false,
  previewSeq: 0,
  previewTimer: null,
  lastEventCount: -1,
  estopPort: null,     // the e-stop port's number (GET /api/status loop.estop_port), null: none
};

const ESTOP_PORT_TIMEOUT_MS = 1000; // an e-stop port that has not answered by then: the REST path

// --- REST ---------------------------------------------------------------------------------

function token() { return sessionStorage.getItem(TOKEN_KEY) || ""; }

async function api(method, path, body) {
  const headers = { Accept: "application/json" };
  if (body !== undefined) headers["Content-Type"] = "application/json";
  if (method !== "GET" && token()) headers.Authorization = "Bearer " + token();
  const res = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  let data = null;
  try { data = await res.json(); } catch (_) { data = null; }
  return { ok: res.ok, status: res.status, data };
}

function detailText(data) {
  if (!data) return "";
  const d = data.detail !== undefined ? data.detail : data;
  if (typeof d === "string") return d;
  if (Array.isArray(d)) return d.map((e) => (e.loc ? e.loc.join(".") + ": " : "") + (e.msg || JSON.stringify(e))).join("; ");
  if (d && typeof d === "object") return d.message || JSON.stringify(d);
  return String(d);
}

// --- formatting ---------------------------------------------------------------------------

function num(v, digits) { return typeof v === "number" && isFinite(v) ? v.toFixed(digits) : "—"; }
function deg(rad) { return typeof rad === "number" ? num(rad * 180 / Math.PI, 2) : "—"; }
function cplx(p) { return p[0].toFixed(5) + (p[1] >= 0 ? "+" : "−") + Math.abs(p[1]).toFixed(5) + "j"; }

// --- live state and status ----------------------------------------------------------------

async function pollState() {
  try {
    const r = await api("GET", "/api/state");
    if (!r.ok) throw new Error(String(r.status));
    const s = r.data;
    $("s-t_s").textContent = num(s.t_s, 2);
    $("s-theta_h").textContent = deg(s.theta_h_rad);
    $("s-rider").textContent = num(s.rider_torque_nm, 3);
    $("s-rider_est").textContent = num(s.rider_torque_est_nm, 3);
    $("s-assist_cmd").textContent = num(s.assist_cmd_nm, 3);
    $("s-assist").textContent = num(s.assist_torque_nm, 3);
    $("s-roll").textContent = deg(s.roll_rad);
    $("s-safe").textContent = s.safe_state ? "SAFE STATE" : "assisting";
    setPill("conn", "connected", "ok");
  } catch (_) {
    setPill("conn", "no connection", "bad");
  }
}

function setPill(id, text, cls) {
  const el = $(id);
  el.textContent = text;
  el.className = "pill" + (cls ? " " + cls : "");
}

async function pollStatus() {
  let r;
  try { r = await api("GET", "/api/status"); } catch (_) { return; }
  if (!r.ok || !r.data) return;
  const st = r.data;
  const safety = st.safety || {};
  const recent = (st.timing && st.timing.recent) || {};
  setPill("safe-pill", safety.safe_state ? "SAFE STATE: " + (safety.cause || "?") : "assisting", safety.safe_state ? "bad" : "ok");
  const rate = typeof recent.rate_hz === "number" ? recent.rate_hz.toFixed(1) + " Hz" : "—";
  $("status-line").textContent =
    "backend " + (st.backend || "?") + " · loop " + rate + " · overruns " + (st.overruns ?? "—") +
    (safety.safe_state ? " · safe state: " + (safety.cause || "") + (safety.detail ? " (" + safety.detail + ")" : "") : "");
  takeEstopPort(st);
  keepHeartbeat(st.heartbeat);
  const bike = st.bicycle_law;
  $("bicycle-state").textContent = bike
    ? "now: " + (bike.blend >= 1 ? "bicycle law" : bike.blend <= 0 ? "standstill law" : "handing over (" + bike.blend.toFixed(2) + ")") +
      " · " + bike.speed_m_s.toFixed(1) + " m/s · load " + (bike.load_known ? bike.load_kg.toFixed(1) + " kg" : "not known yet")
    : "not running (another assist mode)";
  const events = st.events || [];
  if (events.length !== ui.lastEventCount || (events.length && events[events.length - 1].t !== ui.lastEventT)) {
    ui.lastEventCount = events.length;
    ui.lastEventT = events.length ? events[events.length - 1].t : null;
    const ol = $("events");
    ol.replaceChildren(...events.slice(-30).reverse().map((e) => {
      const li = document.createElement("li");
      const t = typeof e.t === "number" ? new Date(e.t * 1000).toLocaleTimeString() : "";
      li.textContent = [t, e.kind, e.cause, e.detail].filter(Boolean).join(" · ");
      return li;
    }));
  }
}

// While the server requires a client heartbeat (settings.heartbeat_timeout_s), send one at a
// third of the timeout (at most 1 s apart); the loop enters the safe state if they lapse.
function keepHeartbeat(hb) {
  const period = hb && hb.required && hb.timeout_s ? Math.min(1000, (1000 * hb.timeout_s) / 3) : 0;
  if (period === ui.heartbeatPeriod) return;
  clearInterval(ui.heartbeatTimer);
  ui.heartbeatPeriod = period;
  if (period) ui.heartbeatTimer = setInterval(() => api("POST", "/api/heartbeat").catch(() => {}), period);
}

// --- config form --------------------------------------------------------------------------

function fieldValue(name) {
  const el = $("f-" + name);
  if (NUMERIC.has(name)) { const v = parseFloat(el.value); return isFinite(v) ? v : null; }
  if (BOOLEAN.has(name)) return el.value === "true";
  return el.value;
}

function same(a, b) {
  if (typeof a === "number" && typeof b === "number") return Math.abs(a - b) <= 1e-9 * Math.max(1, Math.abs(a));
  return String(a) === String(b);
}

function mirror(fields, source) {
  const pending = [];
  for (const name of fields) {
    if (!source || !(name in source)) continue;
    const el = $("f-" + name);
    const edited = name in ui.shown && !same(fieldValue(name), ui.shown[name]);
    if (edited) { pending.push(name); el.classList.add("edited"); continue; }
    el.classList.remove("edited");
    if (!(name in ui.shown) || !same(source[name], ui.shown[name])) {
      if (el.tagName === "SELECT" && ![...el.options].some((o) => o.value === String(source[name]))) {
        el.add(new Option(String(source[name]), String(source[name])));
      }
      el.value = String(source[name]);
      ui.shown[name] = NUMERIC.has(name) ? Number(source[name]) : String(source[name]);
      if (fields === CONFIG_FIELDS) schedulePreview();
    }
  }
  return pending;
}

async function pollConfig() {
  let r;
  try { r = await api("GET", "/api/config"); } catch (_) { return; }
  if (r.ok && r.data) {
    ui.running = r.data;
    const c = r.data;
    $("running-config").textContent =
      "ω_c " + c.omega_c_hz + " Hz · spring " + c.spring + " · " + c.assist_mode + " · K_p " + c.proportional_gain +
      (c.forced_unstable ? " · FORCED UNSTABLE" : "");
    const pending = mirror(CONFIG_FIELDS, c);
    $("pending").textContent = pending.length ? "edited, not applied: " + pending.join(", ") : "";
  }
  try { r = await api("GET", "/api/sim"); } catch (_) { return; }
  if (r.ok && r.data) {
    ui.runningSim = r.data;
    $("sim-card").hidden = false;
    $("running-sim").textContent = "mass " + r.data.mass_kg + " kg · rider " + r.data.rider_profile;
    mirror(SIM_FIELDS, r.data);
  } else if (r.status === 404) {
    ui.runningSim = null;
    $("sim-card").hidden = true;
  }
}

function changedFields(fields, running) {
  const out = {};
  for (const name of fields) {
    const v = fieldValue(name);
    if (v === null) continue;
    if (!running || !same(v, running[name])) out[name] = v;
  }
  return out;
}

function showResult(id, text, cls) {
  const el = $(id);
  el.textContent = text;
  el.className = "result" + (cls ? " " + cls : "");
}

async function applyConfig(ev) {
  ev.preventDefault();
  const changes = changedFields(CONFIG_FIELDS, ui.running);
  if (!Object.keys(changes).length) { showResult("apply-result", "nothing to apply", ""); return; }
  $("apply").disabled = true;
  try {
    const r = await api("PATCH", "/api/config", changes);
    if (r.ok) {
      showResult("apply-result", "applied " + JSON.stringify(changes), "ok");
      for (const k of Object.keys(changes)) ui.shown[k] = changes[k];
    } else if (r.status === 409) {
      showResult("apply-result", "Refused by the stability guard (409): " + detailText(r.data), "refused");
    } else if (r.status === 401) {
      showResult("apply-result", "Refused (401): a valid bearer token is required — enter it under Access", "refused");
    } else {
      showResult("apply-result", "Refused (" + r.status + "): " + detailText(r.data), "refused");
    }
  } catch (e) {
    showResult("apply-result", "request failed: " + e, "refused");
  } finally {
    $("apply").disabled = false;
    pollConfig();
  }
}

function revertForm() {
  for (const name of CONFIG_FIELDS) delete ui.shown[name];
  if (ui.running) mirror(CONFIG_FIELDS, ui.running);
  $("pending").textContent = "";
  schedulePreview();
}

async function applySim(ev) {
  ev.preventDefault();
  const changes = changedFields(SIM_FIELDS, ui.runningSim);
  if (!Object.keys(changes).length) { showResult("sim-result", "nothing to apply", ""); return; }
  const r = await api("PATCH", "/api/sim", changes);
  if (r.ok) {
    showResult("sim-result", "applied " + JSON.stringify(changes), "ok");
    for (const k of Object.keys(changes)) ui.shown[k] = changes[k];
  } else {
    showResult("sim-result", "Refused (" + r.status + "): " + detailText(r.data), "refused");
  }
  pollConfig();
}

// --- preview: analysis of the proposed values before committing ----------------------------

function schedulePreview() {
  clearTimeout(ui.previewTimer);
  ui.previewTimer = setTimeout(preview, PREVIEW_DEBOUNCE_MS);
}

async function preview() {
  // One analysis request pair in flight at a time; edits meanwhile trigger one more at the end.
  if (ui.previewBusy) { ui.previewAgain = true; return; }
  ui.previewBusy = true;
  try { await previewOnce(); } finally {
    ui.previewBusy = false;
    if (ui.previewAgain) { ui.previewAgain = false; schedulePreview(); }
  }
}

async function previewOnce() {
  const omega = fieldValue("omega_c_hz");
  if (omega === null || omega < 0.5 || omega > 200) {
    $("verdict").textContent = "ω_c must be within 0.5…200 Hz";
    $("verdict").className = "verdict unstable";
    return;
  }
  const q = new URLSearchParams({ omega_c_hz: String(omega), assist_mode: fieldValue("assist_mode") });
  // A parameter set's own spring shows as "custom": the analysis then takes the running model's k.
  const spring = fieldValue("spring");
  if (spring === "A" || spring === "B") q.set("spring", spring);
  const seq = ++ui.previewSeq;
  const fq = new URLSearchParams(q); fq.set("f_min_hz", "0.05"); fq.set("f_max_hz", "200"); fq.set("n", "300");
  const [stab, fr] = await Promise.all([
    api("GET", "/api/analysis/stability?" + q), api("GET", "/api/analysis/frequency-response?" + fq),
  ]).catch(() => [null, null]);
  if (seq !== ui.previewSeq || !stab) return; // a newer preview is on its way
  if (stab.ok) renderVerdict(stab.data, omega);
  else { $("verdict").textContent = "analysis failed: " + detailText(stab.data); $("verdict").className = "verdict unstable"; }
  if (fr && fr.ok) drawBode($("bode"), fr.data);
}

function renderVerdict(s, omega) {
  const d = s.discrete, c = s.continuous;
  const ls = d.least_stable || {};
  const pole = ls.pole ? cplx(ls.pole) : "?";
  const poleText = "least-stable pole z = " + pole + " (|z| = " + num(ls.abs, 6) + ", " + num(ls.freq_hz, 2) +
    " Hz, ζ = " + num(ls.damping, 4) + ")";
  let contText = "continuous design " + (c.stable ? "stable" : "UNSTABLE");
  const k = s.against_contact;
  if (k) {
    // Not part of the guard: the same loop pushing against the rider's arms and a stuck tyre.
    contText += "; against a stuck tyre (K " + num(s.contact_stiffness_nm_per_rad, 0) + " N·m/rad) " +
      (k.stable ? "stable" : "UNSTABLE (|z| = " + num(k.max_abs, 5) + ")");
  }
  const el = $("verdict");
  if (d.stable) {
    el.textContent = "Stable at ω_c = " + omega + " Hz — discrete loop at " + d.sample_hz + " Hz: " + poleText + "; " + contText;
    el.className = "verdict stable";
  } else {
    el.textContent = "UNSTABLE at ω_c = " + omega + " Hz — " + poleText + "; " + contText + ". Apply will be refused.";
    el.className = "verdict unstable";
  }
}

// --- safety buttons -----------------------------------------------------------------------

// The e-stop port as GET /api/status last described it (its number: the page keeps its own host name).
function takeEstopPort(st) {
  const port = st && st.loop && st.loop.estop_port;
  ui.estopPort = port && port.alive ? port.port : null;
}

// One e-stop through the port: "applied", "failed" (unreachable, reset, refused by CORS: at once)
// or "slow" (no answer within ESTOP_PORT_TIMEOUT_MS), or the port's own refusal (its HTTP status).
async function estopThroughPort(body) {
  const headers = { "Content-Type": "application/json" };
  if (token()) headers.Authorization = "Bearer " + token();
  const abort = new AbortController();
  const timer = setTimeout(() => abort.abort(), ESTOP_PORT_TIMEOUT_MS);
  try {
    const url = location.protocol + "//" + location.hostname + ":" + ui.estopPort + "/api/estop";
    const res = await fetch(url, { method: "POST", headers, body: JSON.stringify(body), signal: abort.signal });
    return res.ok ? "applied" : res.status;
  } catch (_) {
    return abort.signal.aborted ? "slow" : "failed";
  } finally {
    clearTimeout(timer);
  }
}

// The e-stop goes to the e-stop port when the server has one: a process beside the loop, so it
// does not wait behind this server's other requests (server/api/estop_port.py). A port request
// that fails at once (its process died: the server replaces it, same port) reads the port from
// GET /api/status again and tries it once more; when there is none, or it does not answer 200,
// the same e-stop goes through POST /api/estop.
async function estop() {
  const body = { cause: "dashboard e-stop" };
  let outcome = ui.estopPort ? await estopThroughPort(body) : null;
  if (outcome === "failed") {
    await refreshEstopPort();
    outcome = ui.estopPort ? await estopThroughPort(body) : null;
  }
  if (outcome === "applied") {
    showResult("apply-result", "E-stop: safe state (through the e-stop port)", "ok");
    pollStatus();
    return;
  }
  await post("/api/estop", body, "E-stop");
}

// GET /api/status for the e-stop port only, within ESTOP_PORT_TIMEOUT_MS (else: no port, REST).
async function refreshEstopPort() {
  const abort = new AbortController();
  const timer = setTimeout(() => abort.abort(), ESTOP_PORT_TIMEOUT_MS);
  try {
    const res = await fetch("/api/status", { headers: { Accept: "application/json" }, signal: abort.signal });
    takeEstopPort(res.ok ? await res.json() : null);
  } catch (_) {
    ui.estopPort = null;
  } finally {
    clearTimeout(timer);
  }
}

async function post(path, body, label) {
  const r = await api("POST", path, body);
  if (!r.ok) showResult("apply-result", label + " refused (" + r.status + "): " + detailText(r.data), "refused");
  else showResult("apply-result", label + ": " + (r.data && r.data.safe_state ? "safe state (" + r.data.cause + ")" : "assisting"), "ok");
  pollStatus();
}

// --- view link, token, experiments --------------------------------------------------------

async function loadViewInfo() {
  const r = await api("GET", "/view-info");
  if (!r.ok) return;
  ui.requiresToken = !!r.data.writes_require_token;
  updateTokenNote();
  const link = $("view-link");
  if (r.data.viser_port) {
    ui.viewUrl = location.protocol + "//" + location.hostname + ":" + r.data.viser_port + "/";
    link.href = ui.viewUrl;
    link.textContent = "open the live view (port " + r.data.viser_port + ")";
  } else {
    link.removeAttribute("href");
    link.textContent = "live view disabled (no viser port)";
    $("embed-view").disabled = true;
  }
}

function updateTokenNote() {
  $("token-note").textContent = ui.requiresToken ? (token() ? "" : "writes need the token") : "no token needed";
}

function embedView() {
  if (!ui.viewUrl) return;
  const wrap = $("view-frame-wrap");
  if (wrap.firstChild) { wrap.replaceChildren(); $("embed-view").textContent = "Embed here"; return; }
  const f = document.createElement("iframe");
  f.src = ui.viewUrl; f.title = "live 3-D view";
  wrap.append(f);
  $("embed-view").textContent = "Hide embedded view";
}

// --- start --------------------------------------------------------------------------------

function init() {
  $("token").value = token();
  $("token").addEventListener("change", () => {
    const v = $("token").value.trim();
    if (v) sessionStorage.setItem(TOKEN_KEY, v); else sessionStorage.removeItem(TOKEN_KEY);
    updateTokenNote();
  });
  $("config-form").addEventListener("submit", applyConfig);
  $("config-form").addEventListener("input", () => { schedulePreview(); pollConfigSoon(); });
  $("config-form").addEventListener("change", schedulePreview);
  $("revert").addEventListener("click", revertForm);
  $("sim-form").addEventListener("submit", applySim);
  $("estop").addEventListener("click", estop);
  $("reset").addEventListener("click", () => post("/api/reset", undefined, "Reset"));
  $("embed-view").addEventListener("click", embedView);
  window.addEventListener("resize", () => schedulePreview());
  loadViewInfo();
  pollConfig();
  pollState();
  pollStatus();
  setInterval(pollState, STATE_PERIOD_MS);
  setInterval(pollConfig, CONFIG_PERIOD_MS);
  setInterval(pollStatus, STATUS_PERIOD_MS);
}

let soon = null;
function pollConfigSoon() { clearTimeout(soon); soon = setTimeout(() => { const p = mirror(CONFIG_FIELDS, ui.running); $("pending").textContent = p.length ? "edited, not applied: " + p.join(", ") : ""; }, 50); }

document.addEventListener("DOMContentLoaded", init);
