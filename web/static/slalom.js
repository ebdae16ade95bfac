// Slalom panel (issue 22 item 7): the rider's steer-torque RMS against speed for the unloaded bike
// with the assist off, the loaded bike with the assist off, the loaded bike with the bicycle law and
// no torque sensor, and (optionally) the torque-sensor law K_p 1 — the bikes of
// `python -m server.experiments.slalom_study`, run as sweeps of a custom slalom condition on the batch
// engine (POST /api/sweeps, grid over the sim knob speed_m_s) and drawn on a canvas with a table.
//
// The course takes (10 + 5·8 m)/v: a sweep's duration is one for all its points, so by default
// (duration left blank) every bike and speed is its own one-point sweep lasting that speed's course,
// as the study does; a fixed duration makes it one sweep per bike over all the speeds (faster
// speeds then also ride straight on after the last cone, which lowers their RMS).
// Uses api(), $, num(), detailText(), showResult() of app.js.
"use strict";

const SLALOM_COURSE_M = 10 + 5 * 8;   // controller.conditions: first cone at 10 m, 8 cones 5 m apart
const SLALOM_POLL_MS = 700;
const SLALOM_MAX_SPEEDS = 10;
const SLALOM_FINAL = ["done", "failed", "cancelled", "interrupted"];
const SLALOM_BIKES = [
  { key: "unloaded", label: "unloaded, assist off", short: "unloaded, off", colour: "#868e96", loaded: false, mode: "off" },
  { key: "loaded", label: "loaded, assist off", short: "loaded, off", colour: "#d9302c", loaded: true, mode: "off" },
  { key: "bicycle", label: "bicycle law, no torque sensor", short: "bicycle law, no sensor", colour: "#2a6fdb", loaded: true, mode: "bicycle", noSensor: true },
  { key: "sensor", label: "torque-sensor law K_p 1", short: "sensor law K_p 1", colour: "#2b8a3e", loaded: true, mode: "proportional", gain: 1.0, optional: true },
];
const slalomUi = { run: null, result: null };  // run: the one in progress ({sweeps, cancelled}); result: last drawn

function courseSeconds(speed) { return Math.round(10 * SLALOM_COURSE_M / speed) / 10; }  // as slalom_study, 0.1 s

function slalomInputs() {
  // The panel's inputs, checked here (nothing is sent when they are wrong): {load, speeds, duration|null, bikes}.
  const loadText = $("sl-load").value.trim();
  const load = Number(loadText);
  if (!loadText || !isFinite(load) || load <= 0 || load > 40) throw new Error("load: a number of kg above 0 and at most 40, got " + JSON.stringify(loadText));
  const parts = $("sl-speeds").value.split(",").map((s) => s.trim()).filter((s) => s.length);
  if (!parts.length) throw new Error("speeds: give at least one speed in m/s, e.g. 2, 3, 4");
  const speeds = parts.map((s) => {
    const v = Number(s);
    if (!isFinite(v) || v <= 0 || v > 10) throw new Error("speeds: each above 0 and at most 10 m/s (the slalom rider rides a rolling bike), got " + JSON.stringify(s));
    return v;
  });
  if (new Set(speeds).size !== speeds.length) throw new Error("speeds: each speed once");
  if (speeds.length > SLALOM_MAX_SPEEDS) throw new Error("speeds: at most " + SLALOM_MAX_SPEEDS);
  speeds.sort((a, b) => a - b);
  const durText = $("sl-duration").value.trim();
  let duration = null;
  if (durText) {
    duration = Number(durText);
    if (!isFinite(duration) || duration < 0.1 || duration > 600) throw new Error("duration: blank (the course at each speed) or 0.1…600 s, got " + JSON.stringify(durText));
  }
  const bikes = SLALOM_BIKES.filter((b) => !b.optional || $("sl-sensor").checked);
  return { load, speeds, duration, bikes };
}

function slalomBase(bike, load, speed, duration) {
  // The custom slalom condition of one bike (the sweep's grid sets speed_m_s on top of ground.speed_m_s).
  const sim = { ground: { speed_m_s: speed } };
  if (bike.noSensor) sim.torque_sensor = false;
  const custom = { mass_kg: bike.loaded ? load : 0, assist_mode: bike.mode, rider_profile: "slalom", rider_params: {},
    sim: sim, duration_s: duration };
  if (bike.gain !== undefined) custom.proportional_gain = bike.gain;
  return { custom: custom };
}

async function cancelSlalom(run) {
  run.cancelled = true;
  await Promise.all(run.sweeps.map((s) => api("POST", "/api/sweeps/" + encodeURIComponent(s.id) + "/cancel").catch(() => null)));
}

async function startSlalom() {
  if (slalomUi.run) {  // a second click cancels the run in progress
    $("sl-run").disabled = true;
    showResult("sl-result", "cancelling…", "");
    await cancelSlalom(slalomUi.run);
    return;
  }
  let inp;
  try { inp = slalomInputs(); } catch (e) { showResult("sl-result", String(e.message || e), "refused"); return; }
  const run = { sweeps: [], cancelled: false };
  slalomUi.run = run;
  $("sl-run").textContent = "Cancel";
  showResult("sl-result", "", "");
  try {
    // The plan: one sweep per bike over the speeds (fixed duration), else one per bike and speed.
    const plan = [];
    for (const bike of inp.bikes) {
      if (inp.duration !== null) plan.push({ bike, speeds: inp.speeds, duration: inp.duration });
      else for (const v of inp.speeds) plan.push({ bike, speeds: [v], duration: courseSeconds(v) });
    }
    for (const item of plan) {
      if (run.cancelled) break;
      const body = { base: slalomBase(item.bike, inp.load, item.speeds[0], item.duration), grid: { speed_m_s: item.speeds } };
      let r = await api("POST", "/api/sweeps", body);
      // 503: the server runs a few sweeps at once (server/experiments/registry.py MAX_UNFINISHED); the
      // rest of the plan waits for a place, started as the earlier sweeps end
      while (r.status === 503 && !run.cancelled) {
        $("sl-status").textContent = "started " + run.sweeps.length + " of " + plan.length + " sweeps; the next waits for one to end…";
        await new Promise((res) => setTimeout(res, SLALOM_POLL_MS));
        r = await api("POST", "/api/sweeps", body);
      }
      if (run.cancelled) break;
      if (!r.ok) {
        await cancelSlalom(run);  // the ones already started
        showResult("sl-result", "sweep refused (" + r.status + "): " + detailText(r.data), "refused");
        return;
      }
      run.sweeps.push({ id: r.data.id, bike: item.bike, points: r.data.points, body: r.data });
      $("sl-status").textContent = "starting: " + run.sweeps.length + " of " + plan.length + " sweeps…";
    }
    const bodies = await waitSlalom(run);
    const bad = bodies.filter((b) => b.status !== "done");
    slalomUi.result = { load: inp.load, speeds: inp.speeds, bikes: inp.bikes, duration: inp.duration, sweeps: run.sweeps };
    drawSlalom();
    const ids = run.sweeps.map((s) => s.id);
    $("sl-status").textContent = "sweeps " + ids.join(" ") + " · " + inp.load + " kg · " +
      (inp.duration === null ? "each speed for its course, (10 + 5·8 m)/v" : inp.duration + " s at every speed");
    if (run.cancelled) showResult("sl-result", "cancelled: the rows so far are shown", "refused");
    else if (bad.length) showResult("sl-result", bad.map((b) => "sweep " + b.id + " " + b.status + (b.error ? ": " + b.error : "")).join("; "), "refused");
    else showResult("sl-result", "done: " + bodies.reduce((n, b) => n + b.points_done, 0) + " runs", "ok");
  } catch (e) {
    showResult("sl-result", "slalom failed: " + (e.message || e), "refused");
  } finally {
    slalomUi.run = null;
    $("sl-run").textContent = "Run";
    $("sl-run").disabled = false;
  }
}

async function waitSlalom(run) {
  // Poll every unfinished sweep until all have ended; the progress over all their points.
  for (;;) {
    const open = run.sweeps.filter((s) => !SLALOM_FINAL.includes(s.body.status));
    await Promise.all(open.map(async (s) => {
      const r = await api("GET", "/api/sweeps/" + encodeURIComponent(s.id));
      if (!r.ok) throw new Error("sweep " + s.id + " status " + r.status + ": " + detailText(r.data));
      s.body = r.data;
    }));
    const total = run.sweeps.reduce((n, s) => n + s.body.points, 0);
    const done = run.sweeps.reduce((n, s) => n + (s.body.points_done || 0), 0);
    if (run.sweeps.every((s) => SLALOM_FINAL.includes(s.body.status))) return run.sweeps.map((s) => s.body);
    $("sl-status").textContent = "running: " + done + " of " + total + " runs (" + run.sweeps.length + " sweeps)…";
    await new Promise((res) => setTimeout(res, SLALOM_POLL_MS));
  }
}

function slalomRow(res, bikeKey, speed) {
  // The sweep row of one bike at one speed (null: not run, cancelled, or the sweep failed).
  for (const s of res.sweeps) {
    if (s.bike.key !== bikeKey) continue;
    for (const row of s.body.rows || []) if (row && Math.abs(row.speed_m_s - speed) < 1e-9) return { row, sweep: s.id };
  }
  return null;
}

function rmsOf(found) {
  return found && found.row.ran && typeof found.row.rider_torque_rms_nm === "number" ? found.row.rider_torque_rms_nm : null;
}

function drawSlalom() {
  const res = slalomUi.result;
  if (!res) return;
  const canvas = $("sl-plot");
  const ctx = canvas.getContext("2d");
  const W = canvas.width, H = canvas.height, L = 56, R = 14, T = 14, B = 42;
  ctx.clearRect(0, 0, W, H);
  const values = [];
  for (const b of res.bikes) for (const v of res.speeds) { const y = rmsOf(slalomRow(res, b.key, v)); if (y !== null) values.push(y); }
  let vMin = Math.min(...res.speeds), vMax = Math.max(...res.speeds);
  if (vMax - vMin < 1e-9) { vMin -= 0.5; vMax += 0.5; }
  const yMax = values.length ? Math.max(...values) / 0.68 : 1;  // the top third for the legend
  const x = (v) => L + (v - vMin) / (vMax - vMin) * (W - L - R);
  const y = (t) => H - B - t / yMax * (H - T - B);
  ctx.fillStyle = "#fff"; ctx.fillRect(0, 0, W, H);
  ctx.font = "12px system-ui, sans-serif"; ctx.strokeStyle = "#dde1e8"; ctx.fillStyle = "#687083"; ctx.lineWidth = 1;
  ctx.textAlign = "right"; ctx.textBaseline = "middle";
  const step = yMax > 4 ? 1 : yMax > 2 ? 0.5 : yMax > 0.8 ? 0.2 : 0.1;
  for (let t = 0; t <= yMax + 1e-9; t += step) {
    ctx.beginPath(); ctx.moveTo(L, y(t)); ctx.lineTo(W - R, y(t)); ctx.stroke();
    ctx.fillText(t.toFixed(1), L - 5, y(t));
  }
  ctx.textAlign = "center"; ctx.textBaseline = "top";
  for (const v of res.speeds) { ctx.beginPath(); ctx.moveTo(x(v), T); ctx.lineTo(x(v), H - B); ctx.stroke(); ctx.fillText(String(v), x(v), H - B + 4); }
  ctx.fillText("speed (m/s)", (L + W - R) / 2, H - 16);
  ctx.save(); ctx.translate(14, (T + H - B) / 2); ctx.rotate(-Math.PI / 2); ctx.fillText("rider torque RMS (N·m)", 0, -6); ctx.restore();
  ctx.strokeStyle = "#9aa1ad"; ctx.strokeRect(L, T, W - L - R, H - T - B);
  for (const b of res.bikes) {
    ctx.strokeStyle = b.colour; ctx.fillStyle = b.colour; ctx.lineWidth = 2;
    ctx.beginPath();
    let pen = false;
    for (const v of res.speeds) {
      const t = rmsOf(slalomRow(res, b.key, v));
      if (t === null) { pen = false; continue; }
      if (pen) ctx.lineTo(x(v), y(t)); else ctx.moveTo(x(v), y(t));
      pen = true;
    }
    ctx.stroke();
    for (const v of res.speeds) {
      const t = rmsOf(slalomRow(res, b.key, v));
      if (t !== null) { ctx.beginPath(); ctx.arc(x(v), y(t), 3.5, 0, 2 * Math.PI); ctx.fill(); }
    }
  }
  // legend, top left inside the frame
  ctx.textAlign = "left"; ctx.textBaseline = "middle"; ctx.font = "12px system-ui, sans-serif";
  const boxW = 12 + Math.max(...res.bikes.map((b) => ctx.measureText(b.label).width)) + 34, boxH = 8 + 17 * res.bikes.length;
  ctx.fillStyle = "rgba(255,255,255,0.9)"; ctx.fillRect(L + 6, T + 6, boxW, boxH);
  ctx.strokeStyle = "#dde1e8"; ctx.lineWidth = 1; ctx.strokeRect(L + 6, T + 6, boxW, boxH);
  res.bikes.forEach((b, i) => {
    const yy = T + 6 + 12 + 17 * i;
    ctx.strokeStyle = b.colour; ctx.lineWidth = 2.5;
    ctx.beginPath(); ctx.moveTo(L + 14, yy); ctx.lineTo(L + 36, yy); ctx.stroke();
    ctx.fillStyle = "#1d2330"; ctx.fillText(b.label, L + 42, yy);
  });
  slalomTable(res);
}

function slalomTable(res) {
  const tbody = $("sl-rows");
  const rows = [];
  for (const v of res.speeds) {
    const unloaded = rmsOf(slalomRow(res, "unloaded", v)), loaded = rmsOf(slalomRow(res, "loaded", v));
    for (const b of res.bikes) {
      const found = slalomRow(res, b.key, v);
      const rms = rmsOf(found);
      const tr = document.createElement("tr");
      tr.dataset.speed = String(v); tr.dataset.bike = b.key;
      if (found) tr.dataset.sweep = found.sweep;
      if (rms !== null) tr.dataset.rms = String(rms);
      let share = null;
      if (b.mode !== "off" && rms !== null && unloaded !== null && loaded !== null && Math.abs(loaded - unloaded) > 1e-9) {
        share = (loaded - rms) / (loaded - unloaded);
        tr.dataset.removed = String(share);
      }
      const note = !found ? "not run" : !found.row.ran ? "refused by the guard" + (found.row.guard ? ": " + found.row.guard : "")
        : found.row.safe_state_entered ? "safe state (" + (found.row.safe_state_cause || "?") + ")" : "";
      const cells = [String(v), b.short, num(rms, 2), share === null ? "—" : Math.round(100 * share) + " %",
        found && found.row.ran ? num(found.row.roll_rms_deg, 2) : "—", note];
      for (const c of cells) tr.insertCell().textContent = c;
      tr.cells[1].style.color = b.colour;
      tr.cells[1].title = b.label;
      rows.push(tr);
    }
  }
  tbody.replaceChildren(...rows);
}

$("sl-run").addEventListener("click", startSlalom);
