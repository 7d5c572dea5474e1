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
  if (window.vistadFreeze) return; // a test holds the picture still to compare two draws
  last = snap;
  const st = snap.status;
  const nav = st.navigation || {};
  const pos = nav.position_mm || [null, null, null];
  $("state").dataset.state = st.state;
  setText("state", st.state);
  const op = snap.operator || {};
  // the cause in plain words with the action (vistad/reasons.py), not the machine code
  setText("reason", st.state === "HOLD" || st.state === "SAFE_STOP" || st.resume_pending ? (op.headline || st.reason || "").replace(/^\S+ — /, "") : "");
  setText("session", st.session || "—");
  setText("x", fmt(pos[0], 2)); setText("y", fmt(pos[1], 2)); setText("z", fmt(pos[2], 2));
  // one numbering everywhere: the index over the last index ("7/19"), made by the server
  setText("milestone", op.milestone_label || "—");
  setText("leg", op.leg_label && op.leg_label !== "-" ? op.leg_label : "—");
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
    const treePts = twin.graph ? twin.graph.edges.flatMap((e) => e.centerline_mm) : [];
    for (const p of pts.concat(twin.milestones_mm, magnets, treePts)) for (let k = 0; k < 3; k++) { lo[k] = Math.min(lo[k], p[k]); hi[k] = Math.max(hi[k], p[k]); }
    twin.center = lo.map((v, k) => (v + hi[k]) / 2);
    twin.lo = lo; twin.hi = hi;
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

// colours shared with the legend (style.css) and the browser test (which counts LUMEN pixels)
const COL = {
  lumen: "#1d5a80", ring: "#3b8fc4", centerline: "#00c8ff", milestone: "#ffd700", current: "#3ce63c",
  robot: "#ff4040", magnet: "#ff9f1c", field: "#b07cff", arm: "#a9b4bf", grid: "#26313b", text: "#c9d3dc",
  tree: "#4a5560", offRoute: "#ff2d55",
};
const show = { lumen: true };

function sub(a, b) { return [a[0] - b[0], a[1] - b[1], a[2] - b[2]]; }
function cross(a, b) { return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]; }
function unit(a) { const n = Math.hypot(a[0], a[1], a[2]) || 1; return [a[0] / n, a[1] / n, a[2] / n]; }
function along(p, d, L) { return [p[0] + L * d[0], p[1] + L * d[1], p[2] + L * d[2]]; }

// a "nice" grid step (1, 2, 5 x 10^k mm) giving about `n` cells over `span`
function niceStep(span, n) {
  const raw = span / n, k = Math.pow(10, Math.floor(Math.log10(raw)));
  return [1, 2, 5, 10].map((m) => m * k).find((m) => m >= raw) || 10 * k;
}

// rings around the centerline: the lumen as a tube of the twin's radius
function tubeRings(pts, r, nRings = 90, nSides = 14) {
  const rings = [];
  const stride = Math.max(1, Math.floor(pts.length / nRings));
  for (let i = 0; i < pts.length; i += stride) {
    const a = pts[Math.max(0, i - 1)], b = pts[Math.min(pts.length - 1, i + 1)];
    const t = unit(sub(b, a));
    const up = Math.abs(t[2]) < 0.9 ? [0, 0, 1] : [1, 0, 0];
    const n1 = unit(cross(t, up)), n2 = cross(t, n1);
    const ring = [];
    for (let k = 0; k < nSides; k++) {
      const th = (2 * Math.PI * k) / nSides, c = Math.cos(th) * r, s = Math.sin(th) * r;
      ring.push([pts[i][0] + c * n1[0] + s * n2[0], pts[i][1] + c * n1[1] + s * n2[1], pts[i][2] + c * n1[2] + s * n2[2]]);
    }
    rings.push(ring);
  }
  return rings;
}

function arrow(g, P, from, dir, L, colour, label) {
  const a = P(from), b = P(along(from, dir, L));
  g.strokeStyle = colour; g.fillStyle = colour; g.lineWidth = 2.5;
  g.beginPath(); g.moveTo(a[0], a[1]); g.lineTo(b[0], b[1]); g.stroke();
  const ang = Math.atan2(b[1] - a[1], b[0] - a[0]);
  g.beginPath(); g.moveTo(b[0], b[1]);
  g.lineTo(b[0] - 9 * Math.cos(ang - 0.4), b[1] - 9 * Math.sin(ang - 0.4));
  g.lineTo(b[0] - 9 * Math.cos(ang + 0.4), b[1] - 9 * Math.sin(ang + 0.4));
  g.closePath(); g.fill();
  if (label) { g.font = "12px sans-serif"; g.fillText(label, b[0] + 5, b[1] - 4); }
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
  const pts = twin.centerline_mm;
  // the twin's lumen radius; without one, a nominal tube (3 % of the scene) marks the vessel
  const r = twin.lumen_radius_mm || Math.max(1.5, 0.03 * twin.radius);
  // grid on the plane below the scene, and a scale bar
  const step = niceStep(2 * twin.radius, 10);
  const z0 = twin.lo[2] - r, c = twin.center, half = Math.ceil(twin.radius / step + 1) * step;
  g.strokeStyle = COL.grid; g.lineWidth = 1;
  for (let d = -half; d <= half + 1e-9; d += step) {
    const x = Math.round(c[0] / step) * step + d, y = Math.round(c[1] / step) * step + d;
    const cx = Math.round(c[0] / step) * step, cy = Math.round(c[1] / step) * step;
    let a = P([x, cy - half, z0]), b = P([x, cy + half, z0]);
    g.beginPath(); g.moveTo(a[0], a[1]); g.lineTo(b[0], b[1]); g.stroke();
    a = P([cx - half, y, z0]); b = P([cx + half, y, z0]);
    g.beginPath(); g.moveTo(a[0], a[1]); g.lineTo(b[0], b[1]); g.stroke();
  }
  const s0 = P(c), s1 = P(along(c, [1, 0, 0], step)), sx = Math.hypot(s1[0] - s0[0], s1[1] - s0[1]);
  g.strokeStyle = COL.text; g.fillStyle = COL.text; g.lineWidth = 2; g.font = "12px sans-serif";
  const bx = canvas.width - 20 - sx, by = canvas.height - 18;
  g.beginPath(); g.moveTo(bx, by); g.lineTo(bx + sx, by); g.moveTo(bx, by - 4); g.lineTo(bx, by + 4); g.moveTo(bx + sx, by - 4); g.lineTo(bx + sx, by + 4); g.stroke();
  g.fillText(`${step} mm (grid)`, bx, by - 8);
  // a vessel tree (#17): every branch in grey with its edge id, nodes with their ids (squares:
  // junctions, rings: ends), as `vistad twin show` draws them; the route is drawn over it
  if (twin.graph) {
    g.strokeStyle = COL.tree; g.lineWidth = 4; g.lineCap = "round"; g.font = "11px sans-serif";
    for (const e of twin.graph.edges) {
      g.beginPath(); e.centerline_mm.forEach((p, i) => { const q = P(p); if (i) g.lineTo(q[0], q[1]); else g.moveTo(q[0], q[1]); }); g.stroke();
      const m = P(e.centerline_mm[Math.floor(e.centerline_mm.length / 2)]);
      g.fillStyle = COL.tree; g.fillText(`e${e.id}`, m[0] + 6, m[1] + 12);
    }
    g.lineCap = "butt";
    for (const n of twin.graph.nodes) {
      const q = P(n.position_mm);
      g.strokeStyle = COL.text; g.fillStyle = COL.text; g.lineWidth = 1.5;
      if (n.kind === "junction") g.fillRect(q[0] - 4, q[1] - 4, 8, 8);
      else { g.beginPath(); g.arc(q[0], q[1], 5, 0, 2 * Math.PI); g.stroke(); }
      g.fillText(String(n.id), q[0] + 7, q[1] - 7);
    }
  }
  // the lumen: a filled tube (wide stroke of the projected diameter) with rings over it
  if (show.lumen) {
    const q0 = P(c), q1 = P(along(c, [0, 0, 1], r));
    g.strokeStyle = COL.lumen; g.lineCap = "round"; g.lineJoin = "round";
    g.lineWidth = Math.max(3, 2 * Math.hypot(q1[0] - q0[0], q1[1] - q0[1]));
    g.beginPath(); pts.forEach((p, i) => { const q = P(p); if (i) g.lineTo(q[0], q[1]); else g.moveTo(q[0], q[1]); }); g.stroke();
    g.lineCap = "butt"; g.lineJoin = "miter";
    if (!twin.rings) twin.rings = tubeRings(pts, r);
    g.strokeStyle = COL.ring; g.lineWidth = 0.8;
    for (const ring of twin.rings) {
      g.beginPath(); ring.forEach((p, k) => { const q = P(p); if (k) g.lineTo(q[0], q[1]); else g.moveTo(q[0], q[1]); }); g.closePath(); g.stroke();
    }
  }
  // centerline
  g.strokeStyle = COL.centerline; g.lineWidth = 1.5; g.beginPath();
  pts.forEach((p, i) => { const q = P(p); if (i) g.lineTo(q[0], q[1]); else g.moveTo(q[0], q[1]); });
  g.stroke();
  const st = last ? last.status : null;
  const nav = st && st.navigation ? st.navigation : null;
  const current = nav ? nav.milestone : null;
  // milestones, numbered by index (0..N-1) as everywhere else
  const n = twin.milestones_mm.length, every = Math.max(1, Math.ceil(n / 12));
  g.font = "11px sans-serif";
  twin.milestones_mm.forEach((p, i) => {
    const q = P(p);
    g.beginPath();
    g.fillStyle = i === current ? COL.current : COL.milestone;
    g.arc(q[0], q[1], i === current ? 6 : 3, 0, 2 * Math.PI);
    g.fill();
    if (i % every === 0 || i === n - 1 || i === current) { g.fillStyle = COL.text; g.fillText(String(i), q[0] + 6, q[1] - 6); }
  });
  // the arm: base, joint origins, flange (measured joints, twin frame)
  const links = last ? last.arm_links_mm : null;
  if (links && links.length) {
    g.strokeStyle = COL.arm; g.lineWidth = 5; g.lineCap = "round"; g.beginPath();
    links.forEach((p, i) => { const q = P(p); if (i) g.lineTo(q[0], q[1]); else g.moveTo(q[0], q[1]); });
    g.stroke(); g.lineCap = "butt";
    g.fillStyle = COL.arm;
    for (const p of links) { const q = P(p); g.beginPath(); g.arc(q[0], q[1], 3.5, 0, 2 * Math.PI); g.fill(); }
    const f = P(links[links.length - 1]);
    g.fillStyle = COL.text; g.font = "12px sans-serif"; g.fillText("flange", f[0] + 8, f[1] + 4);
  }
  // magnet (spin axis) and robot (the field's rotation axis at the robot)
  const magnet = last ? last.magnet : null;
  const robot = nav && nav.position_mm && nav.position_mm[0] !== null ? nav.position_mm : null;
  const L = 0.18 * twin.radius;
  if (magnet) {
    const m = P(magnet.position_mm);
    if (magnet.flange_mm) {
      const f = P(magnet.flange_mm);
      g.strokeStyle = COL.arm; g.lineWidth = 3; g.beginPath(); g.moveTo(f[0], f[1]); g.lineTo(m[0], m[1]); g.stroke();
    }
    if (robot) {
      const q = P(robot);
      g.setLineDash([4, 4]); g.strokeStyle = "#ff9f1c88"; g.lineWidth = 1;
      g.beginPath(); g.moveTo(m[0], m[1]); g.lineTo(q[0], q[1]); g.stroke(); g.setLineDash([]);
    }
    arrow(g, P, magnet.position_mm, unit(magnet.spin_axis || [0, 0, 1]), L, COL.magnet, "spin axis");
    g.fillStyle = COL.magnet; g.fillRect(m[0] - 7, m[1] - 7, 14, 14);
  }
  if (robot) {
    const act = current !== null && current !== undefined ? twin.actuator_milestones[current] : null;
    if (act && act.field_axis) arrow(g, P, robot, unit(act.field_axis), 0.7 * L, COL.field, "field axis");
    const q = P(robot);
    g.beginPath(); g.fillStyle = COL.robot; g.arc(q[0], q[1], 7, 0, 2 * Math.PI); g.fill();
    g.strokeStyle = nav.off_route ? COL.offRoute : "#ffffff"; g.lineWidth = nav.off_route ? 3 : 1.5; g.stroke();
  }
  // a wrong turn: where, in words (the robot's position is held at that junction meanwhile)
  if (nav && nav.off_route) {
    g.fillStyle = COL.offRoute; g.font = "bold 14px sans-serif";
    g.fillText(`off route after junction ${nav.off_route_junction} (entered edge e${nav.off_route_edge}, ${nav.off_route_mm} mm in)`, 16, 28);
    const j = twin.route && twin.route.junctions[nav.off_route_junction];
    if (j) { const q = P(j.position_mm); g.strokeStyle = COL.offRoute; g.lineWidth = 2; g.beginPath(); g.arc(q[0], q[1], 11, 0, 2 * Math.PI); g.stroke(); }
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

// -- the frame at native resolution: fit, 1:1, 2:1, wheel zoom about the cursor, drag to pan ------
const frameView = { scale: null, x: 0, y: 0 }; // scale null: fit the box
function applyFrameView() {
  const img = $("frame"), box = $("frame-box");
  if (!img.naturalWidth) return;
  const fit = Math.min(box.clientWidth / img.naturalWidth, box.clientHeight / img.naturalHeight);
  const s = frameView.scale === null ? fit : frameView.scale;
  img.style.width = `${img.naturalWidth * s}px`;
  img.style.height = `${img.naturalHeight * s}px`;
  if (frameView.scale === null) { frameView.x = (box.clientWidth - img.naturalWidth * s) / 2; frameView.y = (box.clientHeight - img.naturalHeight * s) / 2; }
  img.style.transform = `translate(${frameView.x}px, ${frameView.y}px)`;
  setText("frame-zoom", `${Math.round(100 * s)} %${s === 1 ? " (native)" : ""} · ${img.naturalWidth}×${img.naturalHeight} px`);
}
function zoomFrame(scale, cx, cy) {
  const img = $("frame"), box = $("frame-box");
  const old = frameView.scale === null ? Math.min(box.clientWidth / img.naturalWidth, box.clientHeight / img.naturalHeight) : frameView.scale;
  if (cx === undefined) { cx = box.clientWidth / 2; cy = box.clientHeight / 2; }
  // keep the image point under (cx, cy) where it is
  frameView.x = cx - ((cx - frameView.x) * scale) / old;
  frameView.y = cy - ((cy - frameView.y) * scale) / old;
  frameView.scale = scale;
  applyFrameView();
}
function installFrameView() {
  const box = $("frame-box"), img = $("frame");
  img.addEventListener("load", applyFrameView);
  window.addEventListener("resize", applyFrameView);
  $("zoom-fit").addEventListener("click", () => { frameView.scale = null; applyFrameView(); });
  $("zoom-1").addEventListener("click", () => zoomFrame(1));
  $("zoom-2").addEventListener("click", () => zoomFrame(2));
  box.addEventListener("wheel", (e) => {
    e.preventDefault();
    const r = box.getBoundingClientRect();
    const cur = frameView.scale === null ? Math.min(box.clientWidth / img.naturalWidth, box.clientHeight / img.naturalHeight) : frameView.scale;
    zoomFrame(Math.max(0.1, Math.min(8, cur * Math.exp(-e.deltaY * 0.0015))), e.clientX - r.left, e.clientY - r.top);
  }, { passive: false });
  let drag = null;
  box.addEventListener("mousedown", (e) => { drag = [e.clientX, e.clientY]; e.preventDefault(); });
  window.addEventListener("mouseup", () => { drag = null; });
  window.addEventListener("mousemove", (e) => {
    if (!drag) return;
    if (frameView.scale === null) frameView.scale = Math.min(box.clientWidth / img.naturalWidth, box.clientHeight / img.naturalHeight);
    frameView.x += e.clientX - drag[0]; frameView.y += e.clientY - drag[1];
    drag = [e.clientX, e.clientY];
    applyFrameView();
  });
  $("show-lumen").addEventListener("change", (e) => { show.lumen = e.target.checked; draw3d(); });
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
  installFrameView();
  connect();
  pollFrame();
});
