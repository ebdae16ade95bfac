// Bode plot on a <canvas>: magnitude (dB) above phase (deg), log frequency axis (Hz).
// drawBode(canvas, body) takes the GET /api/analysis/frequency-response body.
"use strict";

(function (global) {
  const CURVES = [
    { key: "ideal", colour: "#2b8a3e", dash: [] },
    { key: "with_mass", colour: "#868e96", dash: [] },
    { key: "closed_loop", colour: "#2a6fdb", dash: [] },
    { key: "closed_loop_discrete", colour: "#f08c00", dash: [6, 4] },
  ];

  function finite(v) { return typeof v === "number" && isFinite(v); }

  function niceStep(span, target) {
    const raw = span / target;
    const mag = Math.pow(10, Math.floor(Math.log10(raw)));
    for (const m of [1, 2, 5, 10]) if (m * mag >= raw) return m * mag;
    return 10 * mag;
  }

  function range(body, field) {
    let lo = Infinity, hi = -Infinity;
    for (const c of CURVES) {
      const b = body[c.key];
      if (!b) continue;
      for (const v of b[field]) if (finite(v)) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
    }
    if (!isFinite(lo)) { lo = -1; hi = 1; }
    if (hi - lo < 1e-6) { lo -= 1; hi += 1; }
    const pad = 0.05 * (hi - lo);
    return [lo - pad, hi + pad];
  }

  function panel(ctx, box, f, body, field, label) {
    const [x0, y0, w, h] = box;
    const lf0 = Math.log10(f[0]), lf1 = Math.log10(f[f.length - 1]);
    const [v0, v1] = range(body, field);
    const X = (fr) => x0 + ((Math.log10(fr) - lf0) / (lf1 - lf0)) * w;
    const Y = (v) => y0 + h - ((v - v0) / (v1 - v0)) * h;
    ctx.strokeStyle = "#dde1e8"; ctx.lineWidth = 1; ctx.fillStyle = "#687083";
    ctx.font = "11px system-ui, sans-serif"; ctx.setLineDash([]);
    // Decade grid.
    ctx.textAlign = "center"; ctx.textBaseline = "top";
    for (let d = Math.ceil(lf0); d <= Math.floor(lf1); d++) {
      const x = X(Math.pow(10, d));
      ctx.beginPath(); ctx.moveTo(x, y0); ctx.lineTo(x, y0 + h); ctx.stroke();
      ctx.fillText(Math.pow(10, d) >= 1 ? String(Math.pow(10, d)) : Math.pow(10, d).toPrecision(1), x, y0 + h + 3);
    }
    const step = niceStep(v1 - v0, 5);
    ctx.textAlign = "right"; ctx.textBaseline = "middle";
    for (let v = Math.ceil(v0 / step) * step; v <= v1; v += step) {
      const y = Y(v);
      ctx.beginPath(); ctx.moveTo(x0, y); ctx.lineTo(x0 + w, y); ctx.stroke();
      ctx.fillText(String(Math.round(v * 100) / 100), x0 - 4, y);
    }
    ctx.strokeStyle = "#9aa1ad"; ctx.strokeRect(x0, y0, w, h);
    ctx.save(); ctx.translate(12, y0 + h / 2); ctx.rotate(-Math.PI / 2);
    ctx.textAlign = "center"; ctx.fillStyle = "#1d2330"; ctx.fillText(label, 0, 0); ctx.restore();
    // Curves (gaps where a value is null, e.g. the discrete loop above Nyquist).
    ctx.save(); ctx.beginPath(); ctx.rect(x0, y0, w, h); ctx.clip();
    for (const c of CURVES) {
      const b = body[c.key];
      if (!b) continue;
      ctx.strokeStyle = c.colour; ctx.lineWidth = 1.8; ctx.setLineDash(c.dash);
      ctx.beginPath();
      let pen = false;
      b[field].forEach((v, i) => {
        if (!finite(v)) { pen = false; return; }
        const x = X(f[i]), y = Y(v);
        if (pen) ctx.lineTo(x, y); else { ctx.moveTo(x, y); pen = true; }
      });
      ctx.stroke();
    }
    ctx.restore();
  }

  function drawBode(canvas, body) {
    const dpr = global.devicePixelRatio || 1;
    const cssW = canvas.clientWidth || canvas.width, cssH = canvas.clientHeight || canvas.height;
    canvas.width = Math.round(cssW * dpr); canvas.height = Math.round(cssH * dpr);
    const ctx = canvas.getContext("2d");
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, cssW, cssH);
    if (!body || !body.f_hz || body.f_hz.length < 2) return;
    const left = 52, right = 10, gap = 26, top = 8, bottom = 30;
    const w = cssW - left - right, h = (cssH - top - bottom - gap) / 2;
    panel(ctx, [left, top, w, h], body.f_hz, body, "mag_db", "magnitude (dB)");
    panel(ctx, [left, top + h + gap, w, h], body.f_hz, body, "phase_deg", "phase (deg)");
    ctx.fillStyle = "#687083"; ctx.textAlign = "right"; ctx.textBaseline = "bottom";
    ctx.fillText("frequency (Hz)", left + w, cssH - 1);
  }

  global.drawBode = drawBode;
})(window);
