// slamcal dashboard: the page. Plain JavaScript, canvas, no library, no build step.
// The server pushes JSON over one WebSocket ("fleet", "robot", "map"); the page sends only which robot it views.
// What is drawn is also written into the DOM (the marker's data-* attributes), so that tests read the page, not its code.
"use strict";

const TRACK_MAX = 5000;
const DRIFT_MAX = 3600;
const MARKER_COLOR = "rgb(214, 39, 40)";
const DEVICE_COLOR = "rgb(31, 119, 180)";
const PARAMS = ["tx", "ty", "tz", "rx", "ry", "rz"];
const PARAM_COLORS = ["#d62728", "#2ca02c", "#1f77b4", "#d62728", "#2ca02c", "#1f77b4"];
const SHOWN_STATUS = new Set(["stamp", "uptime_s", "prefix", "estimator", "inputs", "rejected", "notes", "outputs",
  "latency_ms", "queue_depth", "residuals", "health", "solver_failures", "estimator_errors", "last_error",
  "estimator_busy_s", "calibration", "hold_back", "last_footprint_stamp", "state_file", "state_saves",
  "state_errors", "restored", "tracking"]);

const app = {
  ws: null,
  backoff: 500,
  fleet: [],
  view: null,          // prefix of the robot shown, or null: the overview
  detail: null,        // the last "robot" message's detail
  status: null,        // the robot's last status (a "robot" message leaves it out while it is the same)
  track: [],           // [id, x, y, yaw, stamp]
  trackEpoch: null,
  drift: [],           // [id, heard at (wall clock, s), d[6], std[6], stamp]
  grid: null,          // {meta, canvas}
  bounds: null,        // the map view's extent in metres, only grows (until the trajectory restarts)
  drawPending: false,
};

// ------------------------------------------------------------------ small helpers

function $(id) { return document.getElementById(id); }

function el(tag, attrs, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === undefined || v === null) continue;
    if (k === "class") e.className = v;
    else if (k.startsWith("data-")) e.setAttribute(k, String(v));
    else e[k] = v;
  }
  for (const c of children) e.append(c instanceof Node ? c : document.createTextNode(c === null || c === undefined ? "" : String(c)));
  return e;
}

function isNum(v) { return typeof v === "number" && Number.isFinite(v); }
function fmt(v, digits = 3, unit = "") { return isNum(v) ? v.toFixed(digits) + unit : "–"; }
function fmtAge(s) {
  if (!isNum(s)) return "–";
  if (s < 60) return s.toFixed(1) + " s ago";
  if (s < 3600) return (s / 60).toFixed(1) + " min ago";
  return (s / 3600).toFixed(1) + " h ago";
}
function fmtDuration(s) {
  if (!isNum(s)) return "–";
  if (s < 120) return s.toFixed(0) + " s";
  if (s < 7200) return (s / 60).toFixed(1) + " min";
  return (s / 3600).toFixed(1) + " h";
}
function deg(rad) { return rad * 180 / Math.PI; }
function get(obj, ...path) {
  let v = obj;
  for (const p of path) { if (v === null || typeof v !== "object") return undefined; v = v[p]; }
  return v;
}
function dlRows(dl, rows) {
  dl.replaceChildren();
  for (const [name, value, field] of rows) {
    if (value === undefined) continue;
    dl.append(el("dt", {}, name), el("dd", { "data-field": field || name }, value === null ? "–" : value));
  }
}

// ------------------------------------------------------------------ connection and routing

function connect() {
  const scheme = location.protocol === "https:" ? "wss" : "ws";
  const ws = new WebSocket(`${scheme}://${location.host}/ws`);
  app.ws = ws;
  setConnection("connecting");
  ws.onopen = () => { app.backoff = 500; setConnection("open"); sendView(); };
  ws.onmessage = (ev) => {
    let msg;
    try { msg = JSON.parse(ev.data); } catch (e) { return; }
    if (msg.type === "fleet") onFleet(msg);
    else if (msg.type === "robot") onRobot(msg.detail);
    else if (msg.type === "map") onMap(msg);
  };
  ws.onclose = () => {
    setConnection("closed");
    setTimeout(connect, app.backoff);
    app.backoff = Math.min(app.backoff * 2, 5000);
  };
}

function setConnection(state) {
  const c = $("connection");
  c.dataset.state = state;
  c.textContent = state === "open" ? "live" : state === "closed" ? "disconnected: retrying" : "connecting";
}

function sendView() {
  if (app.ws && app.ws.readyState === WebSocket.OPEN) app.ws.send(JSON.stringify({ type: "view", prefix: app.view }));
}

function route() {
  const m = location.hash.match(/^#\/robot\/(.+)$/);
  const view = m ? decodeURIComponent(m[1]) : null;
  if (view !== app.view) {
    app.view = view;
    app.detail = null; app.status = null; app.track = []; app.trackEpoch = null; app.drift = []; app.grid = null;
    app.bounds = null;
    sendView();
  }
  $("fleet-view").hidden = view !== null;
  $("robot-view").hidden = view === null;
  $("crumb").textContent = view === null ? "fleet" : view;
  if (view !== null) {
    $("robot-view").dataset.prefix = view;
    $("robot-name").textContent = view;
  }
  renderFleet();
}

// ------------------------------------------------------------------ fleet overview

function onFleet(msg) {
  app.fleet = msg.robots || [];
  renderFleet();
}

function renderFleet() {
  const body = $("fleet-table").querySelector("tbody");
  $("fleet-empty").hidden = app.fleet.length > 0;
  $("fleet-view").dataset.count = app.fleet.length;
  body.replaceChildren(...app.fleet.map((r) => {
    const open = "#/robot/" + encodeURIComponent(r.prefix);
    const pos = r.position ? `${fmt(r.position.x, 2)}, ${fmt(r.position.y, 2)}` : "–";
    const row = el("tr", { class: "robot-row", "data-prefix": r.prefix, "data-state": r.state },
      el("td", {}, el("a", { href: open }, r.prefix)),
      el("td", {}, el("span", { class: "badge", "data-state": r.state }, r.state)),
      el("td", {}, r.tracking || "–"),
      el("td", { class: "num" }, pos),
      el("td", { class: "num" }, fmt(r.device_rate_hz, 1)),
      el("td", { class: "num" }, isNum(r.footprints) ? r.footprints : "–"),
      el("td", { class: "num", "data-field": "rejected" }, isNum(r.rejected) ? r.rejected : "–"),
      el("td", { class: "num" }, `${fmt(r.latency_p50_ms, 2)} / ${fmt(r.latency_p99_ms, 2)}`),
      el("td", { class: "num" }, fmtDuration(r.uptime_s)),
      el("td", { class: "num" }, r.restarts),
      el("td", { class: "num" }, fmtAge(r.last_seen_age_s)));
    row.onclick = (ev) => { if (ev.target.tagName !== "A") location.hash = open; };
    return row;
  }));
  if (app.view !== null) {
    const me = app.fleet.find((r) => r.prefix === app.view);
    if (me && !app.detail) setBadge(me.state);
  }
}

function setBadge(state) {
  const b = $("robot-state");
  b.dataset.state = state;
  b.textContent = state;
  $("robot-view").dataset.state = state;
}

// ------------------------------------------------------------------ one robot

function onRobot(d) {
  if (!d || d.prefix !== app.view) return;
  if ("status" in d) app.status = d.status;
  else d.status = app.status;
  app.detail = d;
  if (d.track.reset || d.track.epoch !== app.trackEpoch) { app.track = []; app.bounds = null; }
  app.trackEpoch = d.track.epoch;
  for (const p of d.track.points) app.track.push(p);
  if (app.track.length > TRACK_MAX) app.track.splice(0, app.track.length - TRACK_MAX);
  if (d.drift.reset) app.drift = [];
  for (const p of d.drift.points) app.drift.push(p);
  if (app.drift.length > DRIFT_MAX) app.drift.splice(0, app.drift.length - DRIFT_MAX);
  if (!d.grid) app.grid = null;
  renderRobot(d);
  scheduleDraw();
}

function onMap(msg) {
  if (msg.prefix !== app.view) return;
  const g = msg.grid;
  const bytes = Uint8Array.from(atob(g.data), (c) => c.charCodeAt(0));
  const canvas = document.createElement("canvas");
  canvas.width = g.width; canvas.height = g.height;
  const ctx = canvas.getContext("2d");
  const img = ctx.createImageData(g.width, g.height);
  for (let row = 0; row < g.height; row++) {
    const y = g.height - 1 - row;  // row 0 of the grid is at the origin (the bottom of the image)
    for (let col = 0; col < g.width; col++) {
      const v = (bytes[row * g.width + col] << 24) >> 24;  // int8
      const shade = v < 0 ? 205 : Math.round(255 - 2.55 * Math.min(v, 100));
      const i = 4 * (y * g.width + col);
      img.data[i] = img.data[i + 1] = img.data[i + 2] = shade;
      img.data[i + 3] = 255;
    }
  }
  ctx.putImageData(img, 0, 0);
  app.grid = { meta: g, canvas };
  app.bounds = null;
  scheduleDraw();
}

function renderRobot(d) {
  const s = d.status || {};
  setBadge(d.state);
  const view = $("robot-view");
  view.dataset.uptime = isNum(s.uptime_s) ? s.uptime_s : "";
  view.dataset.restarts = d.restarts;
  view.dataset.statusStamp = isNum(s.stamp) ? s.stamp : "";
  const meta = [];
  if (s.estimator) meta.push(s.estimator);
  if (isNum(s.uptime_s)) meta.push(`up ${fmtDuration(s.uptime_s)}`);
  if (d.restarts) meta.push(`restarted ${d.restarts}x (${fmtAge(d.restarted_age_s)})`);
  meta.push(d.status_age_s === null ? "no status yet" : `status ${fmtAge(d.status_age_s)}`);
  $("robot-meta").textContent = meta.join(" · ");
  renderPoseText(d);
  renderHealth(d, s);
  renderTiming(d, s);
  renderCalibration(d);
  renderInputs(d, s);
  renderCounts($("rejections"), s.rejected, "no rejections");
  renderCounts($("notes"), s.notes, "no notes");
  renderLatency(s);
  renderCapture(d);
  renderOther(s);
}

function renderPoseText(d) {
  const p = d.pose;
  const src = p ? (p.source === "pose" ? "navigation pose (<prefix>/pose) in " + p.frame
    : `footprint (<prefix>/footprint/pose) in ${p.frame}, seen from above (floor: ${d.floor.source})`) : "no pose yet";
  $("map-source").textContent = src;
  if (!p) { $("pose-text").textContent = "Waiting for the first footprint."; }
  else {
    const sx = Math.sqrt(Math.max(p.cov[0][0], 0)), sy = Math.sqrt(Math.max(p.cov[1][1], 0));
    $("pose-text").textContent = `footprint x ${fmt(p.x)} m, y ${fmt(p.y)} m, heading ${fmt(deg(p.yaw), 1)}°; ` +
      `σ x ${fmt(1e3 * sx, 1)} mm, y ${fmt(1e3 * sy, 1)} mm, heading ${fmt(deg(p.sigma_yaw), 2)}°; stamp ${fmt(p.stamp, 3)} s`;
  }
  const dv = d.device;
  $("device-text").textContent = dv ? `device (${dv.frame}): position [${dv.position.map((v) => fmt(v)).join(", ")}] m, ` +
    `quat_xyzw [${dv.quat_xyzw.map((v) => fmt(v, 4)).join(", ")}], stamp ${fmt(dv.stamp, 3)} s` : "device: no pose heard";
}

function renderHealth(d, s) {
  const h = s.health || {};
  const rows = [
    ["state", d.state, "state"],
    ["tracking", s.tracking === undefined ? undefined : (typeof s.tracking === "object" ? JSON.stringify(s.tracking) : String(s.tracking)), "tracking"],
    ["estimator", h.kind || s.estimator || null, "estimator"],
    ["X from", h.x_source, "x_source"],
    ["poses", h.poses, "poses"],
    ["keyframes", h.keyframes, "keyframes"],
    ["solve mean / max", isNum(h.solve_ms_mean) ? `${fmt(h.solve_ms_mean, 1)} / ${fmt(h.solve_ms_max, 1)} ms` : undefined, "solve_ms"],
    ["solver failures", s.solver_failures, "solver_failures"],
    ["rebuilds", h.rebuilds, "rebuilds"],
    ["drift so far", isNum(h.drift_rotation_rad) ? `${fmt(1e3 * h.drift_rotation_rad, 2)} mrad, ${fmt(1e3 * h.drift_translation_m, 2)} mm` : undefined, "drift"],
    ["joints age", isNum(h.joints_age_s) ? fmt(h.joints_age_s, 3, " s") : undefined, "joints_age_s"],
    ["estimator errors", s.estimator_errors ? JSON.stringify(s.estimator_errors) : undefined, "estimator_errors"],
    ["last error", s.last_error === undefined ? undefined : s.last_error, "last_error"],
    ["busy", isNum(s.estimator_busy_s) ? fmt(s.estimator_busy_s, 3, " s") : undefined, "estimator_busy_s"],
    ["queue", s.queue_depth, "queue_depth"],
    ["hold-back", s.hold_back ? `${s.hold_back.seconds} s: held ${s.hold_back.held}, waited ${s.hold_back.waited}, expired ${s.hold_back.expired}` : undefined, "hold_back"],
    ["uptime", isNum(s.uptime_s) ? fmtDuration(s.uptime_s) : undefined, "uptime_s"],
    ["restarts seen", d.restarts, "restarts"],
    ["state file", s.state_file === undefined ? undefined : `${s.state_file || "none"} (${s.state_saves} saves, ${s.state_errors} errors${s.restored ? ", restored" : ""})`, "state_file"],
    ["keys heard", Object.entries(d.keys).map(([k, a]) => `${k} ${fmtAge(a)}`).join("; "), "keys"],
  ];
  const errs = Object.entries(d.dashboard_errors || {});
  if (errs.length) rows.push(["undecodable here", errs.map(([k, n]) => `${k}: ${n}`).join(", ") + (d.dashboard_last_error ? ` (${d.dashboard_last_error})` : ""), "dashboard_errors"]);
  dlRows($("health"), rows);
}

function renderTiming(d, s) {
  const t = get(s, "calibration", "timing") || get(d, "calibration", "timing") || {};
  const ht = get(s, "health", "timing") || {};
  const pm = (v, sd, unit, k = 1e3) => isNum(v) ? `${fmt(k * v, 2)}${isNum(sd) ? " ± " + fmt(k * sd, 2) : ""} ${unit}` : null;
  dlRows($("timing"), [
    ["time offset (device − robot)", pm(t.time_offset_s, t.time_offset_std_s, "ms"), "time_offset_s"],
    ["joint latency", pm(t.joint_latency_s, t.joint_latency_std_s, "ms"), "joint_latency_s"],
    ["source", t.source || null, "timing_source"],
    ["clock skew", isNum(ht.clock_skew_ppm) ? fmt(ht.clock_skew_ppm, 2, " ppm") : undefined, "clock_skew_ppm"],
    ["joint shift", isNum(ht.joint_shift_s) ? fmt(1e3 * ht.joint_shift_s, 2, " ms") : undefined, "joint_shift_s"],
    ["filter updates / outliers", isNum(ht.updates) ? `${ht.updates} / ${ht.outliers}` : undefined, "timing_updates"],
    ["last footprint stamp", isNum(s.last_footprint_stamp) ? fmt(s.last_footprint_stamp, 3, " s") : undefined, "last_footprint_stamp"],
  ]);
}

function renderCalibration(d) {
  const c = d.calibration;
  const table = $("calibration");
  if (!c) { table.replaceChildren(el("tr", {}, el("td", { class: "none" }, "no calibration heard yet"))); $("calibration-meta").textContent = ""; return; }
  const latest = app.drift.length ? app.drift[app.drift.length - 1] : null;
  const head = el("tr", {}, el("th", {}, ""), el("th", { class: "num" }, "value"), el("th", { class: "num" }, "1σ"),
    el("th", { class: "num" }, "change"), el("th", {}, "observability"));
  const rows = PARAMS.map((name, i) => {
    const trans = i < 3;
    const value = trans ? c.translation[i] : c.rotvec[i - 3];
    const unit = trans ? "mm" : "mrad";
    const sd = c.std[name];
    const obs = c.observability[name] || {};
    const change = latest ? latest[2][i] : null;
    return el("tr", { "data-param": name },
      el("td", {}, name),
      el("td", { class: "num" }, fmt(1e3 * value, 2, " " + unit)),
      el("td", { class: "num" }, isNum(sd) && sd < 1e2 ? fmt(1e3 * sd, 3, " " + unit) : "undetermined"),
      el("td", { class: "num" }, isNum(change) ? fmt(1e3 * change, 3, " " + unit) : "–"),
      el("td", { class: "obs-" + obs.value, title: obs.source === "sigma" ? "from the live sigma (2 cm / 0.02 rad)" : "reported" }, obs.value || "–"));
  });
  table.replaceChildren(head, ...rows);
  $("calibration-meta").textContent = `mount frame ${c.frame}; quat_xyzw [${c.rotation_xyzw.map((v) => fmt(v, 5)).join(", ")}]; ` +
    `rotation as a rotation vector; change since the first calibration heard (its stamp ${fmt(c.first.stamp, 2)} s); received ${fmtAge(c.age_s)}`;
}

function renderInputs(d, s) {
  const inputs = s.inputs || {};
  const keys = [...new Set([...Object.keys(inputs), ...Object.keys(d.streams)])];
  const head = el("tr", {}, ...["stream", "rate [Hz]", "received", "accepted", "rejected", "last arrival", "stamp behind device pose"]
    .map((h, i) => el("th", { class: i ? "num" : "" }, h)));
  const rows = keys.map((k) => {
    const i = inputs[k] || {};
    const st = d.streams[k] || {};
    return el("tr", { "data-key": k },
      el("td", {}, k),
      el("td", { class: "num" }, fmt(i.rate_hz, 1)),
      el("td", { class: "num" }, isNum(i.received) ? i.received : "–"),
      el("td", { class: "num" }, isNum(i.accepted) ? i.accepted : "–"),
      el("td", { class: "num", "data-field": "rejected" }, isNum(i.rejected) ? i.rejected : "–"),
      el("td", { class: "num" }, fmtAge(st.arrived_age_s)),
      el("td", { class: "num" }, isNum(st.stamp_behind_device_s) ? fmt(1e3 * st.stamp_behind_device_s, 1, " ms") : "–"));
  });
  $("inputs").replaceChildren(head, ...rows);
}

function renderCounts(table, counts, empty) {
  const rows = [];
  for (const [key, reasons] of Object.entries(counts || {})) {
    for (const [reason, n] of Object.entries(reasons || {})) {
      rows.push(el("tr", { "data-key": key, "data-reason": reason },
        el("td", {}, key), el("td", {}, reason), el("td", { class: "num count" }, n)));
    }
  }
  if (!rows.length) rows.push(el("tr", {}, el("td", { class: "none" }, empty)));
  table.replaceChildren(...rows);
}

function renderLatency(s) {
  const l = s.latency_ms || {};
  dlRows($("latency"), [
    ["p50", fmt(l.p50, 3, " ms"), "latency_p50"],
    ["p99", fmt(l.p99, 3, " ms"), "latency_p99"],
    ["max", fmt(l.max, 3, " ms"), "latency_max"],
    ["over", isNum(l.n) ? `${l.n} poses` : null, "latency_n"],
    ["published", s.outputs ? Object.entries(s.outputs).map(([k, n]) => `${k} ${n}`).join(", ") : null, "outputs"],
  ]);
}

function captureText(c) {
  for (const v of [c.next, c.instruction, c.next_motion, c.message]) {
    if (typeof v === "string") return v;
    if (v && typeof v === "object") for (const k of ["text", "instruction", "description", "name"]) if (typeof v[k] === "string") return v[k];
  }
  return c.done ? "done: every parameter reached its target" : "";
}

function renderCapture(d) {
  const c = d.capture;
  const card = $("capture-card");
  card.hidden = !c;
  if (!c) return;
  $("capture-next").textContent = captureText(c) + (isNum(d.capture_age_s) && d.capture_age_s > 10 ? ` (heard ${fmtAge(d.capture_age_s)})` : "");
  const params = c.parameters || c.sigmas || c.progress || {};
  const bars = Object.entries(params).map(([name, v]) => {
    let frac = null, label = "";
    if (isNum(v)) { frac = v; label = `${fmt(100 * v, 0)} %`; }
    else if (v && typeof v === "object") {
      const sigma = isNum(v.sigma) ? v.sigma : v.std, target = v.target;
      if (isNum(v.progress)) frac = v.progress;
      else if (isNum(sigma) && isNum(target) && sigma > 0) frac = Math.min(1, target / sigma);
      const unit = /^r/.test(name) ? "mrad" : "mm";
      label = isNum(sigma) ? `σ ${fmt(1e3 * sigma, 2)} / target ${fmt(1e3 * target, 2)} ${unit}` : "";
      if (v.observability || v.reason) label += ` ${v.observability || ""} ${v.reason || ""}`;
    }
    frac = isNum(frac) ? Math.max(0, Math.min(1, frac)) : 0;
    return el("div", { class: "bar", "data-param": name, "data-progress": frac.toFixed(3) },
      el("div", { class: "label" }, el("span", {}, name), el("span", {}, label)),
      el("div", { class: "track" }, el("div", { class: "fill" + (frac >= 1 ? " done" : "") })));
  });
  const box = $("capture-bars");
  box.replaceChildren(...bars);
  box.querySelectorAll(".bar").forEach((b) => { b.querySelector(".fill").style.width = (100 * Number(b.dataset.progress)) + "%"; });
}

function renderOther(s) {
  const other = {};
  for (const [k, v] of Object.entries(s)) if (!SHOWN_STATUS.has(k)) other[k] = v;
  if (s.residuals && Object.keys(s.residuals).length) other.residuals = s.residuals;
  $("other").textContent = Object.keys(other).length ? JSON.stringify(other, null, 1) : "none";
}

// ------------------------------------------------------------------ drawing

function scheduleDraw() {
  if (app.drawPending) return;
  app.drawPending = true;
  requestAnimationFrame(() => { app.drawPending = false; drawMap(); drawDrift(); });
}

function sizeCanvas(canvas) {
  const w = canvas.clientWidth, h = canvas.clientHeight, dpr = window.devicePixelRatio || 1;
  if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(h * dpr)) {
    canvas.width = Math.round(w * dpr); canvas.height = Math.round(h * dpr);
  }
  const ctx = canvas.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  return [ctx, w, h];
}

function growBounds(b, x, y, pad = 0) {
  if (!isNum(x) || !isNum(y)) return b;
  if (!b) return { x0: x - pad, x1: x + pad, y0: y - pad, y1: y + pad };
  return { x0: Math.min(b.x0, x - pad), x1: Math.max(b.x1, x + pad), y0: Math.min(b.y0, y - pad), y1: Math.max(b.y1, y + pad) };
}

function gridCorners(g) {
  const [ox, oy, yaw] = g.origin, w = g.width * g.resolution, h = g.height * g.resolution;
  const c = Math.cos(yaw), s = Math.sin(yaw);
  return [[0, 0], [w, 0], [0, h], [w, h]].map(([u, v]) => [ox + c * u - s * v, oy + s * u + c * v]);
}

function drawMap() {
  const d = app.detail;
  const canvas = $("map");
  if (!d || canvas.clientWidth === 0) return;
  const [ctx, W, H] = sizeCanvas(canvas);
  ctx.clearRect(0, 0, W, H);
  const p = d.pose;
  const onGrid = app.grid && p && p.source === "pose";
  let b = app.bounds;
  for (const q of app.track) b = growBounds(b, q[1], q[2], 0.5);
  if (p) b = growBounds(b, p.x, p.y, 0.5);
  if (d.device && d.device.shown) b = growBounds(b, d.device.x, d.device.y, 0.2);
  if (onGrid) for (const [x, y] of gridCorners(app.grid.meta)) b = growBounds(b, x, y);
  if (!b) { ctx.fillStyle = "#6b7280"; ctx.fillText("waiting for a pose", 12, 20); return; }
  app.bounds = b;
  const margin = 24;
  const bw = Math.max(b.x1 - b.x0, 1.0), bh = Math.max(b.y1 - b.y0, 1.0);
  const scale = Math.min((W - 2 * margin) / bw, (H - 2 * margin) / bh);  // px per metre
  const mx = (b.x0 + b.x1) / 2, my = (b.y0 + b.y1) / 2;
  const toPx = (x, y) => [W / 2 + (x - mx) * scale, H / 2 - (y - my) * scale];

  if (onGrid) {
    const g = app.grid.meta, [ox, oy, yaw] = g.origin;
    const [px, py] = toPx(ox, oy);
    ctx.save();
    ctx.imageSmoothingEnabled = false;
    ctx.translate(px, py);
    ctx.rotate(-yaw);
    ctx.scale(scale * g.resolution, scale * g.resolution);
    ctx.drawImage(app.grid.canvas, 0, -g.height);
    ctx.restore();
  } else {
    drawMetreGrid(ctx, W, H, toPx, b, scale);
  }
  // trajectory
  if (app.track.length > 1) {
    ctx.strokeStyle = "rgba(80, 90, 110, 0.8)"; ctx.lineWidth = 1.5; ctx.beginPath();
    app.track.forEach((q, i) => { const [x, y] = toPx(q[1], q[2]); if (i) ctx.lineTo(x, y); else ctx.moveTo(x, y); });
    ctx.stroke();
  }
  // device
  if (d.device && d.device.shown) {
    const [x, y] = toPx(d.device.x, d.device.y);
    ctx.fillStyle = DEVICE_COLOR; ctx.beginPath(); ctx.arc(x, y, 4, 0, 2 * Math.PI); ctx.fill();
  }
  const marker = $("marker");
  if (p) {
    const [x, y] = toPx(p.x, p.y);
    if (p.ellipse) {
      ctx.save(); ctx.translate(x, y); ctx.rotate(-p.ellipse.angle);
      ctx.strokeStyle = "rgba(214, 39, 40, 0.9)"; ctx.fillStyle = "rgba(214, 39, 40, 0.12)"; ctx.lineWidth = 1;
      ctx.beginPath(); ctx.ellipse(0, 0, Math.max(p.ellipse.a * scale, 0.5), Math.max(p.ellipse.b * scale, 0.5), 0, 0, 2 * Math.PI);
      ctx.fill(); ctx.stroke(); ctx.restore();
    }
    // heading
    const len = 28;
    ctx.strokeStyle = MARKER_COLOR; ctx.lineWidth = 2.5; ctx.beginPath(); ctx.moveTo(x, y);
    ctx.lineTo(x + len * Math.cos(p.yaw), y - len * Math.sin(p.yaw)); ctx.stroke();
    ctx.fillStyle = MARKER_COLOR; ctx.beginPath(); ctx.arc(x, y, 6, 0, 2 * Math.PI); ctx.fill();
    Object.assign(marker.dataset, {
      source: p.source, stamp: String(p.stamp), x: String(p.x), y: String(p.y), yaw: String(p.yaw),
      px: x.toFixed(2), py: y.toFixed(2), scale: String(scale), view: JSON.stringify({ W, H, mx, my, scale }),
      e1: JSON.stringify(d.floor.e1), e2: JSON.stringify(d.floor.e2),
    });
    marker.textContent = `${fmt(p.x)} ${fmt(p.y)}`;
  }
  drawScaleBar(ctx, W, H, scale);
  $("map-legend").textContent = (onGrid ? "occupancy grid (<prefix>/map); " : (app.grid ? "an occupancy grid was heard, but no navigation pose to place the robot on it; " : "")) +
    `red: the footprint, its heading and its 95 % covariance ellipse; grey: its trajectory (${app.track.length} points)` +
    (d.device && d.device.shown ? "; blue: the device" : "") + `; ${fmt(scale, 1)} px/m`;
}

function niceStep(span) {
  const raw = span / 8, p = Math.pow(10, Math.floor(Math.log10(raw)));
  for (const m of [1, 2, 5, 10]) if (raw <= m * p) return m * p;
  return 10 * p;
}

function drawMetreGrid(ctx, W, H, toPx, b, scale) {
  const step = niceStep(Math.max(W, H) / scale);
  const x0 = b.x0 - W / scale, x1 = b.x1 + W / scale, y0 = b.y0 - H / scale, y1 = b.y1 + H / scale;
  ctx.strokeStyle = "#e8ebf0"; ctx.lineWidth = 1; ctx.beginPath();
  for (let x = Math.floor(x0 / step) * step; x <= x1; x += step) { const [px] = toPx(x, 0); ctx.moveTo(px, 0); ctx.lineTo(px, H); }
  for (let y = Math.floor(y0 / step) * step; y <= y1; y += step) { const [, py] = toPx(0, y); ctx.moveTo(0, py); ctx.lineTo(W, py); }
  ctx.stroke();
  const [ox, oy] = toPx(0, 0);
  ctx.strokeStyle = "#b9c0cc"; ctx.beginPath(); ctx.moveTo(ox, 0); ctx.lineTo(ox, H); ctx.moveTo(0, oy); ctx.lineTo(W, oy); ctx.stroke();
}

function drawScaleBar(ctx, W, H, scale) {
  const m = niceStep(W / scale / 2);
  const len = m * scale;
  ctx.strokeStyle = "#1d2330"; ctx.fillStyle = "#1d2330"; ctx.lineWidth = 2;
  ctx.beginPath(); ctx.moveTo(12, H - 12); ctx.lineTo(12 + len, H - 12); ctx.stroke();
  ctx.font = "11px system-ui, sans-serif";
  ctx.fillText(m >= 1 ? `${m} m` : `${Math.round(m * 100)} cm`, 14, H - 17);
}

function drawDrift() {
  const canvas = $("drift");
  if (!app.detail || canvas.clientWidth === 0) return;
  const [ctx, W, H] = sizeCanvas(canvas);
  ctx.clearRect(0, 0, W, H);
  ctx.font = "11px system-ui, sans-serif";
  if (app.drift.length === 0) { ctx.fillStyle = "#6b7280"; ctx.fillText("no calibration heard yet", 12, 20); return; }
  const t0 = app.drift[0][1];
  const tEnd = Math.max(app.drift[app.drift.length - 1][1] - t0, 1);
  const left = 56, right = 12, panelH = (H - 40) / 2;
  const panels = [{ name: "translation [mm]", idx: [0, 1, 2], top: 10 }, { name: "rotation [mrad]", idx: [3, 4, 5], top: 26 + panelH }];
  for (const panel of panels) {
    let range = 0, sigmas = [];
    for (const q of app.drift) for (const i of panel.idx) { range = Math.max(range, Math.abs(1e3 * q[2][i])); if (isNum(q[3][i])) sigmas.push(1e3 * q[3][i]); }
    sigmas.sort((a, b) => a - b);
    const typical = sigmas.length ? sigmas[Math.floor(sigmas.length / 2)] : 0;
    range = Math.max(range, Math.min(typical, 10 * Math.max(range, 0.1)), 0.1) * 1.25;
    const toX = (t) => left + (W - left - right) * (t - t0) / tEnd;
    const toY = (v) => panel.top + panelH / 2 - (panelH / 2) * (v / range);
    ctx.save();
    ctx.beginPath(); ctx.rect(left, panel.top, W - left - right, panelH); ctx.clip();
    ctx.strokeStyle = "#dde1e7"; ctx.beginPath(); ctx.moveTo(left, toY(0)); ctx.lineTo(W - right, toY(0)); ctx.stroke();
    for (const i of panel.idx) {
      const color = PARAM_COLORS[i];
      ctx.fillStyle = color + "18";
      ctx.beginPath();
      app.drift.forEach((q, k) => { const x = toX(q[1]), y = toY(1e3 * (q[2][i] + q[3][i])); if (k) ctx.lineTo(x, y); else ctx.moveTo(x, y); });
      for (let k = app.drift.length - 1; k >= 0; k--) { const q = app.drift[k]; ctx.lineTo(toX(q[1]), toY(1e3 * (q[2][i] - q[3][i]))); }
      ctx.closePath(); ctx.fill();
      ctx.strokeStyle = color; ctx.lineWidth = 1.5; ctx.beginPath();
      app.drift.forEach((q, k) => { const x = toX(q[1]), y = toY(1e3 * q[2][i]); if (k) ctx.lineTo(x, y); else ctx.moveTo(x, y); });
      ctx.stroke();
    }
    ctx.restore();
    ctx.strokeStyle = "#b9c0cc"; ctx.strokeRect(left, panel.top, W - left - right, panelH);
    ctx.fillStyle = "#1d2330";
    ctx.fillText(panel.name, left + 6, panel.top + 12);
    ctx.fillText(`+${range.toPrecision(2)}`, 4, panel.top + 10);
    ctx.fillText(`−${range.toPrecision(2)}`, 4, panel.top + panelH);
    let lx = W - right - 150;
    for (const i of panel.idx) { ctx.fillStyle = PARAM_COLORS[i]; ctx.fillRect(lx, panel.top + 5, 10, 3); ctx.fillText(PARAMS[i], lx + 13, panel.top + 10); lx += 45; }
  }
  ctx.fillStyle = "#1d2330";
  ctx.fillText("0 s", left, H - 4);
  ctx.fillText(`${tEnd.toFixed(0)} s (as heard, since the first)`, W - right - 170, H - 4);
}

// ------------------------------------------------------------------ start

if (new URLSearchParams(location.search).has("token")) {
  // The server has set its cookie: keep the token out of the address bar and the history.
  history.replaceState(null, "", location.pathname + location.hash);
}
window.addEventListener("hashchange", route);
window.addEventListener("resize", scheduleDraw);
route();
connect();
