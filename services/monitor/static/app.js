// fsd dashboard: plots of the last 30 s. At load the page fills them from GET /history.json, then
// follows the /events Server-Sent Events stream (one frame per push, ~20 Hz). Plotting is uPlot,
// vendored in /vendor/uplot/ (version and licence in static/vendor/uplot/ of the fsd package):
// nothing comes from a CDN, so the page works offline.
"use strict";
(function () {
  const SENSORS = ["drill", "wrist", "phantom"];
  const AXES = ["x", "y", "z"];
  const AXIS_COLORS = ["#ff6b6b", "#51cf66", "#4dabf7"];
  const TIP_COLOR = "#ffd43b", WARN_COLOR = "#f08c00", LIMIT_COLOR = "#ff4040";
  const MIN_TIP_N = 1.0;   // the tip plot spans at least 0..max(limit, 1 N): noise never fills it
  const MIN_SPAN_N = 1.0;  // a sensor plot spans at least 1 N, for the same reason
  const GRID = { stroke: "#2a3038", width: 1 };
  const FONT = "11px system-ui, sans-serif", LABEL_FONT = "12px system-ui, sans-serif";
  const state = {
    updates: 0, last: null, boot: null, seq: 0, windowS: 30,
    t: [], tip: [], sensors: {}, marks: new Map(),
    levels: { warn: null, limit: null, source: null },
    plots: {}, drawn: {}, history: null, atFirstFrame: null, errors: [],
  };
  window.addEventListener("error", (e) => state.errors.push(String(e.message)));
  for (const s of SENSORS) state.sensors[s] = [[], [], []];
  window.fsdDash = state;  // for tests and curious users

  const num = (v) => (typeof v === "number" && isFinite(v) ? v : null);
  const fmtN = (u, v) => (v == null ? "-- N" : v.toFixed(3) + " N");  // legend values, with their unit
  const pad2 = (n) => String(n).padStart(2, "0");
  function fmtClock(t) {
    const d = new Date(t * 1000);
    return pad2(d.getHours()) + ":" + pad2(d.getMinutes()) + ":" + pad2(d.getSeconds());
  }
  const fmtTime = (t) => fmtClock(t) + "." + Math.floor((((t % 1) + 1) % 1) * 10);

  // --- data: one point per push, the same shape in /history.json and in each frame --------------

  function checkBoot(boot) {
    // a restarted server numbers its points and marks from 1 again: start over from its history
    if (state.boot !== null && boot !== state.boot) { location.reload(); throw new Error("dashboard restarted"); }
    state.boot = boot;
  }

  function addPoint(p) {
    const n = state.t.length;
    if (!p || typeof p.t !== "number" || p.seq <= state.seq || (n && p.t <= state.t[n - 1])) return false;
    state.seq = p.seq;
    state.t.push(p.t);
    state.tip.push(num(p.tip));
    for (const s of SENSORS) {
      const v = Array.isArray(p[s]) ? p[s] : null;
      for (let k = 0; k < 3; k++) state.sensors[s][k].push(v ? num(v[k]) : null);
    }
    return true;
  }

  function takeMarks(list) {
    let added = false;
    for (const m of list || []) {
      if (typeof m.t === "number" && !state.marks.has(m.id)) { state.marks.set(m.id, m); added = true; }
    }
    return added;
  }

  function trim() {
    const n = state.t.length;
    if (!n) return false;
    const t0 = state.t[n - 1] - state.windowS;
    let k = 0;
    while (k < n && state.t[k] < t0) k++;
    if (k) {
      state.t.splice(0, k); state.tip.splice(0, k);
      for (const s of SENSORS) for (const a of state.sensors[s]) a.splice(0, k);
    }
    let dropped = false;
    for (const [id, m] of state.marks) if (m.t < t0) { state.marks.delete(id); dropped = true; }
    return dropped;
  }

  const span = () => (state.t.length > 1 ? state.t[state.t.length - 1] - state.t[0] : 0);

  // --- plots -------------------------------------------------------------------------------------

  function markStyle(ev) {
    if (ev === "start") return { color: "#e599f7", dash: [] };
    if (ev === "stop") return { color: "#e599f7", dash: [6, 4] };
    return { color: "#ced4da", dash: [2, 3] };
  }

  function markText(m) {
    const who = [m.trial, m.label].filter(Boolean).join(" ");
    if (m.event === "start") return "start " + who;
    if (m.event === "stop") return "stop " + (m.trial || "") + (m.text ? " (" + m.text + ")" : "");
    return m.event + (m.text ? ": " + m.text : "");
  }

  function drawMarks(u, name) {  // uPlot draw hook: vertical lines with labels over the series
    const ctx = u.ctx, dpr = uPlot.pxRatio || 1;
    const { left, top, width, height } = u.bbox;
    const x0 = u.scales.x.min, x1 = u.scales.x.max;
    const shown = [...state.marks.values()].filter((m) => m.t >= x0 && m.t <= x1).sort((a, b) => a.t - b.t);
    ctx.save();
    ctx.beginPath(); ctx.rect(left, top, width, height); ctx.clip();
    ctx.font = (11 * dpr) + "px system-ui, sans-serif";
    ctx.textBaseline = "top";
    ctx.textAlign = "left";
    shown.forEach((m, i) => {
      const x = Math.round(u.valToPos(m.t, "x", true));
      const st = markStyle(m.event);
      ctx.strokeStyle = st.color; ctx.lineWidth = 2 * dpr; ctx.setLineDash(st.dash.map((d) => d * dpr));
      ctx.beginPath(); ctx.moveTo(x, top); ctx.lineTo(x, top + height); ctx.stroke();
      const text = markText(m), w = ctx.measureText(text).width;
      const tx = x + 5 * dpr + w > left + width ? x - 5 * dpr - w : x + 5 * dpr;
      const ty = top + (3 + (i % 3) * 15) * dpr;
      ctx.fillStyle = "rgba(13,16,20,0.85)"; ctx.fillRect(tx - 2 * dpr, ty - dpr, w + 4 * dpr, 14 * dpr);
      ctx.fillStyle = st.color; ctx.fillText(text, tx, ty);
    });
    ctx.restore();
    state.drawn[name] = shown.length;
  }

  function drawLevels(u) {  // tip plot: warn and limit across the whole window, with data or without
    const ctx = u.ctx, dpr = uPlot.pxRatio || 1;
    const { left, top, width, height } = u.bbox;
    ctx.save();
    ctx.beginPath(); ctx.rect(left, top, width, height); ctx.clip();
    ctx.font = (11 * dpr) + "px system-ui, sans-serif";
    ctx.textAlign = "left"; ctx.textBaseline = "bottom";
    for (const [name, color, sidx] of [["warn", WARN_COLOR, 2], ["limit", LIMIT_COLOR, 3]]) {
      const v = num(state.levels[name]);
      if (v === null || !u.series[sidx].show) continue;  // unknown, or hidden from its legend entry
      const y = Math.round(u.valToPos(v, "y", true));
      ctx.strokeStyle = color; ctx.lineWidth = 2 * dpr; ctx.setLineDash([8 * dpr, 5 * dpr]);
      ctx.beginPath(); ctx.moveTo(left, y); ctx.lineTo(left + width, y); ctx.stroke();
      ctx.fillStyle = color; ctx.fillText(name + " " + v.toFixed(2) + " N", left + 4 * dpr, y - 2 * dpr);
    }
    ctx.restore();
  }

  function xRange() {  // always the last window, also while it is not full yet
    const n = state.t.length;
    const hi = n ? state.t[n - 1] : Date.now() / 1000;
    return [hi - state.windowS, hi];
  }

  function tipRange(u, dmin, dmax) {
    const lv = state.levels;
    const hi = Math.max(MIN_TIP_N, num(lv.limit) || 0, num(lv.warn) || 0, num(dmax) || 0) * 1.1;
    return [Math.min(0, num(dmin) || 0), hi];
  }

  function sensorRange(u, dmin, dmax) {
    if (num(dmin) === null || num(dmax) === null) return [-MIN_SPAN_N / 2, MIN_SPAN_N / 2];
    if (dmax - dmin < MIN_SPAN_N) {
      const mid = (dmin + dmax) / 2;
      return [mid - MIN_SPAN_N / 2, mid + MIN_SPAN_N / 2];
    }
    const pad = (dmax - dmin) * 0.08;
    return [dmin - pad, dmax + pad];
  }

  function axis(label, size, extra) {
    return { stroke: "#aab", grid: GRID, ticks: GRID, font: FONT, label, labelFont: LABEL_FONT, labelSize: 16,
      size, ...extra };
  }

  function makePlot(name, height, series, yLabel, yRange) {
    const el = document.getElementById("plot-" + name);
    const opts = {
      width: Math.max(240, el.clientWidth), height,
      cursor: { drag: { x: false, y: false, setScale: false } },  // a live view: no zoom
      legend: { live: true },
      scales: { x: { time: true, range: xRange }, y: { range: yRange } },
      axes: [axis("time (dashboard host clock)", 30, { space: 64, values: (u, ticks) => ticks.map(fmtClock) }),
        axis(yLabel, 50)],
      series: [{ label: "time", value: (u, v) => (v == null ? "--" : fmtTime(v)) },
        ...series.map((s) => ({ width: 1.5, value: fmtN, points: { show: false }, ...s }))],
      hooks: { draw: [...(name === "tip" ? [drawLevels] : []), (u) => drawMarks(u, name)] },
    };
    const u = new uPlot(opts, [[], ...series.map(() => [])], el);
    u.fsdHeight = height;
    state.plots[name] = u;
  }

  function makePlots() {
    makePlot("tip", 260, [
      { label: "|F| tip", stroke: TIP_COLOR, width: 2 },
      // legend entries only: the lines are drawn by drawLevels across the whole window
      { label: "warn", stroke: WARN_COLOR, width: 2, paths: () => null },
      { label: "limit", stroke: LIMIT_COLOR, width: 2, paths: () => null },
    ], "|F| (N)", tipRange);
    for (const s of SENSORS) {
      makePlot(s, 190, AXES.map((a, k) => ({ label: "F" + a, stroke: AXIS_COLORS[k] })),
        "F (N)", sensorRange);
    }
    window.addEventListener("resize", () => {
      for (const [name, u] of Object.entries(state.plots)) {
        u.setSize({ width: Math.max(240, document.getElementById("plot-" + name).clientWidth),
          height: u.fsdHeight });
      }
    });
  }

  function setData(name, data) {
    const u = state.plots[name];
    if (!u) return;
    u.setData(data);
    if (u.cursor.left == null || u.cursor.left < 0) u.setLegend({ idx: data[0].length ? data[0].length - 1 : null });
  }

  function redraw() {
    const t = state.t, lv = state.levels;
    setData("tip", [t, state.tip, t.map(() => num(lv.warn)), t.map(() => num(lv.limit))]);
    for (const s of SENSORS) setData(s, [t, ...state.sensors[s]]);
  }

  // --- the rest of the page ----------------------------------------------------------------------

  function badge(id, text, cls) {
    const e = document.getElementById(id);
    e.textContent = text; e.className = "badge " + (cls || "none");
  }

  function text(id, t) { document.getElementById(id).textContent = t; }

  function renderMarks() {
    const ul = document.getElementById("marklist");
    ul.textContent = "";
    const marks = [...state.marks.values()].sort((a, b) => b.t - a.t);
    if (!marks.length) {
      const li = document.createElement("li"); li.className = "hint"; li.textContent = "none"; ul.appendChild(li);
    }
    for (const m of marks.slice(0, 8)) {
      const li = document.createElement("li");
      li.textContent = fmtTime(m.t) + "  " + markText(m) + (m.clock === "receipt" ? " (time of receipt)" : "");
      li.style.color = markStyle(m.event).color;
      ul.appendChild(li);
    }
    text("window", String(Math.round(state.windowS)));
  }

  function setLevels(lv) {
    if (!lv) return;
    state.levels = lv;
    const f = (v) => (num(v) === null ? "-" : v.toFixed(2));
    text("levels", "warn " + f(lv.warn) + " N, limit " + f(lv.limit) + " N" +
      (lv.source ? " (from " + lv.source + ")" : " (unknown: no tip/alarm, no session config)"));
  }

  function onFrame(f) {
    if (state.atFirstFrame === null) state.atFirstFrame = { points: state.t.length, span: span() };
    state.updates += 1; state.last = f;
    checkBoot(f.boot);
    if (typeof f.window_s === "number") state.windowS = f.window_s;
    setLevels(f.levels);
    addPoint(f.point);
    const marksChanged = takeMarks(f.marks) | trim();
    redraw();
    if (marksChanged || state.updates === 1) renderMarks();
    text("session", f.session);
    text("updates", state.updates + " updates");
    badge("conn", f.connected ? "connected" : "no router", f.connected ? "ok" : "down");
    const tip = f.tip || {};
    for (const name of SENSORS) {
      const st = f.streams["/" + name + "/measured_cf"];
      text("cap-" + name, st ? st.rate_hz.toFixed(0) + " Hz" + (st.age_s > 1 ? ", silent " + st.age_s.toFixed(0) + " s" : "")
        : "no data");
    }
    const alarm = tip.alarm || {};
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
    const warnings = Array.isArray(f.overload) ? f.overload.map(String) : [];
    const ov = document.getElementById("overload");
    ov.textContent = warnings.length ? "overload: " + warnings.join("; ") : "";
    ov.className = warnings.length ? "on" : "";
    const body = document.getElementById("services");
    body.textContent = "";
    const fixed = (v, d) => (typeof v === "number" && isFinite(v) ? v.toFixed(d) : "-");
    for (const [who, s] of Object.entries(f.services || {})) {
      const row = document.createElement("tr");
      const st = s.alive ? (s.state || "?") : "down";
      const load = s.load && typeof s.load === "object" ? s.load : {};
      const cells = [who, st, typeof s.rate_hz === "number" ? s.rate_hz.toFixed(0) : "-",
        fixed(load.cpu_pct, 0), fixed(load.lag_p99_ms, 0), fixed(load.stalls, 0),
        Object.entries(s.losses || {}).map(([k, v]) => k + "=" + v).join(", ") || (s.last_error || "-")];
      cells.forEach((c, i) => {
        const td = document.createElement("td");
        if (i === 1) {
          const b = document.createElement("span"); b.className = "badge " + st; b.textContent = st; td.appendChild(b);
        } else {
          td.textContent = c;
          if (i >= 2 && i <= 5) td.className = "num" + (i >= 3 && s.overloaded ? " hot" : "");
          if (i >= 3 && i <= 5 && s.overloaded) td.title = String(s.overloaded);
        }
        row.appendChild(td);
      });
      body.appendChild(row);
    }
  }

  function loadHistory() {
    return fetch("/history.json", { cache: "no-store" })
      .then((r) => (r.ok ? r.json() : Promise.reject(new Error("HTTP " + r.status))))
      .then((h) => {
        checkBoot(h.boot);
        if (typeof h.window_s === "number") state.windowS = h.window_s;
        setLevels(h.levels);
        let n = 0;
        for (const p of h.points || []) n += addPoint(p) ? 1 : 0;
        takeMarks(h.marks);
        trim();
        redraw();
        renderMarks();
        state.history = { points: n, span: span(), marks: state.marks.size };
      })
      .catch((e) => { console.error("history", e); state.history = { error: String(e) }; state.errors.push(String(e)); });
  }

  function connect() {
    const es = new EventSource("/events");
    es.onmessage = (ev) => {
      try { onFrame(JSON.parse(ev.data)); } catch (e) { console.error(e); state.errors.push(String(e)); }
    };
    es.onerror = () => badge("conn", "dashboard reconnecting", "down");
  }

  makePlots();
  redraw();
  loadHistory().then(connect);
})();
