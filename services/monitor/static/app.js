// fsd dashboard: live plots from the /events Server-Sent Events stream. No libraries, no CDN.
"use strict";
(function () {
  const WINDOW_S = 10;                 // seconds of history on the plots
  const COLORS = ["#ff6b6b", "#51cf66", "#4dabf7"];
  const state = { updates: 0, last: null, series: {} };
  window.fsdDash = state;              // for tests and curious users

  function push(name, t, values) {
    let s = state.series[name];
    if (!s) { s = state.series[name] = { t: [], v: [] }; }
    s.t.push(t); s.v.push(values);
    while (s.t.length && t - s.t[0] > WINDOW_S) { s.t.shift(); s.v.shift(); }
  }

  function draw(canvasId, name, levels) {
    const c = document.getElementById(canvasId);
    if (!c) return;
    const g = c.getContext("2d");
    const w = c.width, h = c.height;
    g.fillStyle = "#0d1014"; g.fillRect(0, 0, w, h);
    g.strokeStyle = "#2a3038"; g.lineWidth = 1;
    for (let i = 1; i < 4; i++) { g.beginPath(); g.moveTo(0, h * i / 4); g.lineTo(w, h * i / 4); g.stroke(); }
    const s = state.series[name];
    if (!s || s.t.length < 2) {
      g.fillStyle = "#667"; g.font = "14px sans-serif"; g.fillText("waiting for data", 10, 20); return;
    }
    let lo = Infinity, hi = -Infinity;
    for (const vals of s.v) for (const x of vals) { if (x < lo) lo = x; if (x > hi) hi = x; }
    for (const l of levels || []) { if (l > hi) hi = l; }
    if (hi - lo < 1e-3) { hi += 0.5; lo -= 0.5; }
    const pad = (hi - lo) * 0.1; lo -= pad; hi += pad;
    const t1 = s.t[s.t.length - 1], t0 = t1 - WINDOW_S;
    const X = (t) => (t - t0) / WINDOW_S * w, Y = (v) => h - (v - lo) / (hi - lo) * h;
    (levels || []).forEach((l, i) => {
      g.strokeStyle = i ? "#b3261e" : "#a67c00"; g.setLineDash([6, 4]);
      g.beginPath(); g.moveTo(0, Y(l)); g.lineTo(w, Y(l)); g.stroke(); g.setLineDash([]);
    });
    const n = s.v[0].length;
    for (let k = 0; k < n; k++) {
      g.strokeStyle = n === 1 ? "#ffd43b" : COLORS[k % 3]; g.lineWidth = 2; g.beginPath();
      for (let i = 0; i < s.t.length; i++) {
        const x = X(s.t[i]), y = Y(s.v[i][k]);
        if (i) g.lineTo(x, y); else g.moveTo(x, y);
      }
      g.stroke();
    }
    g.fillStyle = "#aab"; g.font = "12px sans-serif";
    g.fillText(hi.toFixed(2), 4, 12); g.fillText(lo.toFixed(2), 4, h - 4);
  }

  function badge(id, text, cls) {
    const e = document.getElementById(id);
    e.textContent = text; e.className = "badge " + (cls || "none");
  }

  function text(id, t) { document.getElementById(id).textContent = t; }

  function onFrame(f) {
    state.updates += 1; state.last = f;
    const t = f.stamp / 1e9;
    text("session", f.session);
    text("updates", state.updates + " updates");
    badge("conn", f.connected ? "connected" : "no router", f.connected ? "ok" : "down");
    const tip = f.tip || {};
    if (typeof tip.magnitude === "number") push("tip", t, [tip.magnitude]);
    for (const name of ["drill", "wrist", "phantom"]) {
      const st = f.streams["/" + name + "/measured_cf"];
      if (st && Array.isArray(st.force)) push(name, t, st.force);
      text("cap-" + name, st ? st.rate_hz.toFixed(0) + " Hz" : "no data");
    }
    const alarm = tip.alarm || {};
    const levels = [alarm.warn_level, alarm.limit_level].filter((x) => typeof x === "number");
    draw("plot-tip", "tip", levels);
    for (const name of ["drill", "wrist", "phantom"]) draw("plot-" + name, name, []);
    text("tipval", typeof tip.magnitude === "number" ? tip.magnitude.toFixed(3) : "-");
    text("tipflags", (tip.flags || []).join(", "));
    const tipst = f.streams["/tip/measured_cf"];
    text("tipcap", tipst ? tipst.rate_hz.toFixed(0) + " Hz" : "no data");
    badge("alarm", alarm.state || "none", alarm.state);
    const tr = f.trial || {};
    badge("trialstate", tr.state || "-", tr.state);
    text("trialid", [tr.trial, tr.label].filter(Boolean).join(" "));
    text("elapsed", typeof tr.elapsed_s === "number" ? tr.elapsed_s.toFixed(1) : "-");
    const cal = f.calibration || {};
    text("calib", (cal.id || "none") + (cal.state ? " (" + cal.state + ")" : ""));
    const body = document.getElementById("services");
    body.textContent = "";
    for (const [who, s] of Object.entries(f.services || {})) {
      const tr = document.createElement("tr");
      const st = s.alive ? (s.state || "?") : "down";
      const cells = [who, st, typeof s.rate_hz === "number" ? s.rate_hz.toFixed(0) : "-",
        Object.entries(s.losses || {}).map(([k, v]) => k + "=" + v).join(", ") || (s.last_error || "-")];
      cells.forEach((c, i) => {
        const td = document.createElement("td");
        if (i === 1) {
          const b = document.createElement("span"); b.className = "badge " + st; b.textContent = st; td.appendChild(b);
        } else {
          td.textContent = c;
          if (i === 2) td.className = "num";
        }
        tr.appendChild(td);
      });
      body.appendChild(tr);
    }
  }

  function connect() {
    const es = new EventSource("/events");
    es.onmessage = (ev) => { try { onFrame(JSON.parse(ev.data)); } catch (e) { console.error(e); } };
    es.onerror = () => badge("conn", "dashboard reconnecting", "down");
  }
  connect();
})();
