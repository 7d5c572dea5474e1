// vistad dashboard: live state over /api/stream (WebSocket), the annotated frame from
// /api/frame.jpg, a canvas 3-D view of /api/twin with the robot and magnet, and the controls.
// No build step, no library: plain browser JavaScript.
"use strict";

const $ = (id) => document.getElementById(id);
const TOKEN_KEY = "vistad.token";
const FRAME_PERIOD_MS = 200; // the server rate-limits encodes too; this only bounds our polling

const view = { yaw: -0.6, pitch: 0.5, zoom: 1.0 };
let twin = null;        // /api/twin
let twinVersion = null; // snapshot.twin_version when `twin` was fetched
let last = null;        // the latest snapshot

// -- formatting ---------------------------------------------------------------------------------
function fmt(v, digits = 1) {
  return v === null || v === undefined || Number.isNaN(v) ? "—" : Number(v).toFixed(digits);
}
function setText(id, text) {
  const el = $(id);
  if (el && el.textContent !== text) el.textContent = text;
}

// -- the stream ---------------------------------------------------------------------------------
function connect() {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const ws = new WebSocket(`${proto}://${location.host}/api/stream`);
  ws.onopen = () => { setText("conn", "live"); $("conn").dataset.ok = "true"; };
  ws.onmessage = (ev) => {
    try { render(JSON.parse(ev.data)); } catch (e) { console.error("bad snapshot", e); }
  };
  ws.onclose = () => {
    setText("conn", "disconnected — retrying");
    $("conn").dataset.ok = "false";
    setTimeout(connect, 1000);
  };
}

function render(snap) {
  last = snap;
  const st = snap.status;
  const nav = st.navigation || {};
  const pos = nav.position_mm || [null, null, null];
  $("state").dataset.state = st.state;
  setText("state", st.state);
  const op = snap.operator || {};
  // the cause in plain words with the action (vistad/reasons.py), not the machine code
  setText("reason", st.state === "HOLD" || st.state === "SAFE_STOP" ? (op.headline || st.reason || "").replace(/^\S+ — /, "") : "");
  setText("session", st.session || "—");
  setText("x", fmt(pos[0], 2)); setText("y", fmt(pos[1], 2)); setText("z", fmt(pos[2], 2));
  // one numbering everywhere: the index over the last index ("7/19"), made by the server
  setText("milestone", op.milestone_label || "—");
  setText("s_mm", fmt(nav.s_mm, 1));
  setText("confidence", fmt(nav.confidence, 3));
  setText("elapsed", fmt(st.elapsed_s, 1));
  setText("speed", fmt(nav.speed_mm_s, 2));
  setText("speed1", fmt(nav.speed_1s_mm_s, 2));
  setText("speed10", fmt(nav.speed_10s_mm_s, 2));
  setText("arm-moves", String(st.arm_movements));
  setText("dose", fmt(st.dose_mgy, 4));
  setText("xray", fmt(st.xray_on_time_s, 1));
  setText("frames", String(st.frames));
  setText("dropped", String(st.frames_dropped));
  const m = snap.magnet;
  setText("magnet", m ? `${m.position_mm.map((x) => fmt(x, 1)).join(" / ")} mm (${m.source}${m.moving ? ", moving" : ""})` : "—");
  const r = snap.rotor;
  setText("rotor", r ? (r.on ? `${fmt(r.frequency_hz, 1)} Hz, sign ${r.sign > 0 ? "+" : "−"}` : "off") : "—");
  const lat = st.latency_ms || {};
  setText("lat-p50", fmt(lat.p50, 2)); setText("lat-p99", fmt(lat.p99, 2)); setText("lat-max", fmt(lat.max, 2));
  setText("budget", fmt(snap.budget_ms, 0));
  setText("misses", String(st.deadline_misses));
  $("misses").dataset.bad = st.deadline_misses > 0 ? "true" : "false";
  enableButtons(st.state);
  if (snap.twin_version !== twinVersion) loadTwin(snap.twin_version);
  drawSpark(snap.latency_ms_recent || [], snap.budget_ms);
  draw3d();
}

// which requests the supervisor accepts in each state (the server decides; this only guides)
const ALLOWED = {
  arm: ["IDLE", "DONE"], start: ["ARMED"], pause: ["NAVIGATING"], resume: ["PAUSED", "HOLD"],
  reverse: ["ARMED", "NAVIGATING", "PAUSED"], goal: ["ARMED", "NAVIGATING", "PAUSED"],
  stop: ["ARMED", "NAVIGATING", "PAUSED", "HOLD"], acknowledge: ["SAFE_STOP"],
};
function enableButtons(state) {
  for (const [what, states] of Object.entries(ALLOWED)) {
    const b = $(`btn-${what}`);
    if (!b) continue;
    b.disabled = !states.includes(state);
    // a disabled button says why (the title shows on hover and to screen readers)
    b.title = b.disabled ? `${what} is possible only in ${states.join(" or ")}; now ${state}` : "";
  }
}

// -- the frame ----------------------------------------------------------------------------------
let frameUrl = null;
async function pollFrame() {
  try {
    const resp = await fetch("/api/frame.jpg", { cache: "no-store" });
    if (resp.ok) {
      const blob = await resp.blob();
      const url = URL.createObjectURL(blob);
      const img = $("frame");
      img.onload = () => { if (frameUrl && frameUrl !== url) URL.revokeObjectURL(frameUrl); frameUrl = url; };
      img.src = url;
      setText("frame-seq", resp.headers.get("X-Frame-Seq") || "—");
      setText("frame-status", "live");
    } else {
      setText("frame-status", resp.status === 503 ? "waiting for the first frame" : `error ${resp.status}`);
    }
  } catch (e) {
    setText("frame-status", "no connection");
  }
  setTimeout(pollFrame, FRAME_PERIOD_MS);
}

// -- the twin, in 3-D ---------------------------------------------------------------------------
async function loadTwin(version) {
  twinVersion = version;
  try {
    const resp = await fetch("/api/twin", { cache: "no-store" });
    twin = resp.ok ? await resp.json() : null;
  } catch (e) {
    twin = null;
  }
  if (twin) {
    const pts = twin.centerline_mm;
    const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
    // the magnet's poses too: the view shows where the arm will carry it
    const magnets = twin.actuator_milestones.map((a) => a.position_mm);
    for (const p of pts.concat(twin.milestones_mm, magnets)) for (let k = 0; k < 3; k++) { lo[k] = Math.min(lo[k], p[k]); hi[k] = Math.max(hi[k], p[k]); }
    twin.center = lo.map((v, k) => (v + hi[k]) / 2);
    twin.radius = Math.max(1, Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]) / 2);
    $("goal-k").max = String(twin.milestones_mm.length - 1);
  }
  draw3d();
}

function rotate(p) {
  // twin mm -> camera: yaw about twin z, then pitch about the camera x axis
  const c = twin.center;
  const x = p[0] - c[0], y = p[1] - c[1], z = p[2] - c[2];
  const cy = Math.cos(view.yaw), sy = Math.sin(view.yaw), cp = Math.cos(view.pitch), sp = Math.sin(view.pitch);
  const x1 = cy * x - sy * y, y1 = sy * x + cy * y;
  return [x1, cp * y1 - sp * z, sp * y1 + cp * z];
}

function projector(canvas) {
  const w = canvas.width, h = canvas.height;
  const f = 3.0 * twin.radius; // camera distance: a mild perspective
  const s = (0.42 * Math.min(w, h) * view.zoom) / twin.radius;
  return (p) => {
    const q = rotate(p);
    const k = f / (f + q[1]);
    return [w / 2 + s * k * q[0], h / 2 - s * k * q[2], q[1]];
  };
}

function draw3d() {
  const canvas = $("view3d");
  const g = canvas.getContext("2d");
  g.clearRect(0, 0, canvas.width, canvas.height);
  if (!twin) {
    g.fillStyle = "#8d99a4"; g.font = "14px sans-serif";
    g.fillText("no twin (configure [navigation] twin)", 16, 28);
    return;
  }
  const P = projector(canvas);
  // centerline
  g.strokeStyle = "#00c8ff"; g.lineWidth = 2; g.beginPath();
  twin.centerline_mm.forEach((p, i) => { const q = P(p); if (i) g.lineTo(q[0], q[1]); else g.moveTo(q[0], q[1]); });
  g.stroke();
  const st = last ? last.status : null;
  const nav = st && st.navigation ? st.navigation : null;
  const current = nav ? nav.milestone : null;
  // milestones
  twin.milestones_mm.forEach((p, i) => {
    const q = P(p);
    g.beginPath();
    g.fillStyle = i === current ? "#3ce63c" : "#ffd700";
    g.arc(q[0], q[1], i === current ? 6 : 3, 0, 2 * Math.PI);
    g.fill();
  });
  // magnet and robot
  const magnet = last ? last.magnet : null;
  const robot = nav && nav.position_mm && nav.position_mm[0] !== null ? nav.position_mm : null;
  if (magnet) {
    const m = P(magnet.position_mm);
    if (robot) {
      const r = P(robot);
      g.setLineDash([4, 4]); g.strokeStyle = "#ff9f1c88"; g.lineWidth = 1;
      g.beginPath(); g.moveTo(m[0], m[1]); g.lineTo(r[0], r[1]); g.stroke(); g.setLineDash([]);
    }
    const a = magnet.spin_axis || [0, 0, 1];
    const L = 0.15 * twin.radius;
    const e = P([magnet.position_mm[0] + L * a[0], magnet.position_mm[1] + L * a[1], magnet.position_mm[2] + L * a[2]]);
    g.strokeStyle = "#ff9f1c"; g.lineWidth = 2; g.beginPath(); g.moveTo(m[0], m[1]); g.lineTo(e[0], e[1]); g.stroke();
    g.fillStyle = "#ff9f1c"; g.fillRect(m[0] - 7, m[1] - 7, 14, 14);
  }
  if (robot) {
    const r = P(robot);
    g.beginPath(); g.fillStyle = "#ff4040"; g.arc(r[0], r[1], 7, 0, 2 * Math.PI); g.fill();
    g.strokeStyle = "#ffffff"; g.lineWidth = 1.5; g.stroke();
  }
  drawAxes(g, canvas);
}

function drawAxes(g, canvas) {
  const o = [48, canvas.height - 40];
  const cy = Math.cos(view.yaw), sy = Math.sin(view.yaw), cp = Math.cos(view.pitch), sp = Math.sin(view.pitch);
  const axes = [["x", [1, 0, 0], "#ff6b6b"], ["y", [0, 1, 0], "#6bff8f"], ["z", [0, 0, 1], "#6bb8ff"]];
  g.font = "12px sans-serif"; g.lineWidth = 2;
  for (const [name, v, col] of axes) {
    const x1 = cy * v[0] - sy * v[1], y1 = sy * v[0] + cy * v[1];
    const sx = x1, sz = sp * y1 + cp * v[2];
    g.strokeStyle = col; g.fillStyle = col;
    g.beginPath(); g.moveTo(o[0], o[1]); g.lineTo(o[0] + 26 * sx, o[1] - 26 * sz); g.stroke();
    g.fillText(name, o[0] + 31 * sx - 3, o[1] - 31 * sz + 4);
  }
}

function installMouse() {
  const c = $("view3d");
  let drag = null;
  c.addEventListener("mousedown", (e) => { drag = [e.clientX, e.clientY]; c.style.cursor = "grabbing"; });
  window.addEventListener("mouseup", () => { drag = null; c.style.cursor = "grab"; });
  window.addEventListener("mousemove", (e) => {
    if (!drag) return;
    view.yaw += (e.clientX - drag[0]) * 0.01;
    view.pitch = Math.max(-1.5, Math.min(1.5, view.pitch + (e.clientY - drag[1]) * 0.01));
    drag = [e.clientX, e.clientY];
    draw3d();
  });
  c.addEventListener("wheel", (e) => {
    e.preventDefault();
    view.zoom = Math.max(0.2, Math.min(8, view.zoom * Math.exp(-e.deltaY * 0.001)));
    draw3d();
  }, { passive: false });
  c.addEventListener("dblclick", () => { view.yaw = -0.6; view.pitch = 0.5; view.zoom = 1; draw3d(); });
}

// -- latency sparkline --------------------------------------------------------------------------
function drawSpark(values, budget) {
  const c = $("spark");
  const g = c.getContext("2d");
  const w = c.width, h = c.height, pad = 4;
  g.clearRect(0, 0, w, h);
  if (!values.length) return;
  const top = Math.max(budget ? budget * 1.2 : 0, ...values) || 1;
  const y = (v) => h - pad - (v / top) * (h - 2 * pad);
  if (budget) {
    g.strokeStyle = "#f2545b"; g.setLineDash([5, 4]); g.lineWidth = 1;
    g.beginPath(); g.moveTo(0, y(budget)); g.lineTo(w, y(budget)); g.stroke(); g.setLineDash([]);
  }
  g.strokeStyle = "#29a8ff"; g.lineWidth = 1.5; g.beginPath();
  values.forEach((v, i) => {
    const x = values.length === 1 ? w : (i / (values.length - 1)) * w;
    if (i) g.lineTo(x, y(v)); else g.moveTo(x, y(v));
  });
  g.stroke();
}

// -- controls -----------------------------------------------------------------------------------
function say(text, ok) {
  const m = $("msg");
  m.textContent = text;
  m.dataset.ok = ok ? "true" : "false";
}

async function send(action) {
  const token = $("token").value.trim();
  if (!token) { say("enter the API token first (it is in the token file)", false); return; }
  const url = action === "reload" ? "/api/reload" : `/api/${action}`;
  const init = { method: "POST", headers: { Authorization: `Bearer ${token}` } };
  if (action === "goal") {
    init.headers["Content-Type"] = "application/json";
    init.body = JSON.stringify({ milestone: parseInt($("goal-k").value, 10) });
  }
  try {
    const resp = await fetch(url, init);
    const body = await resp.json().catch(() => ({}));
    if (resp.ok) say(action === "reload" ? body.result : `${action}: ${body.state}`, true);
    else if (resp.status === 401) say("401: wrong or missing token", false);
    else say(`${resp.status}: ${body.error || body.result || resp.statusText}`, false);
  } catch (e) {
    say(`${action}: no connection`, false);
  }
}

function installControls() {
  const t = $("token");
  t.value = sessionStorage.getItem(TOKEN_KEY) || "";
  t.addEventListener("input", () => sessionStorage.setItem(TOKEN_KEY, t.value.trim()));
  document.querySelectorAll("button[data-action]").forEach((b) => b.addEventListener("click", () => send(b.dataset.action)));
}

window.addEventListener("DOMContentLoaded", () => {
  installControls();
  installMouse();
  connect();
  pollFrame();
});
