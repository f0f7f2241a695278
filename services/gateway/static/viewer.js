// FreeCap live viewer: plain canvas 2D with our own perspective projection. No dependencies.
//
// Data (all from the gateway, same origin):
//   WebSocket /ws/poses   every new result {t, seq, persons: [{id, joints (24x3 m, world), sensors}]}
//   GET /cameras          ~1 Hz: estimated poses (R_cam_from_world, t_cam_from_world, K), health, rates
//   GET /viewer/points.bin ~2 Hz: the latest LiDAR sweep, downsampled, float32 xyz little-endian
//   GET /viewer/config    once: {mesh: bool, mesh_hz}. With an SMPL model at the gateway:
//   GET /mesh/faces       once: uint32 (F, 3) triangles;  GET /persons/{id}/mesh <= mesh_hz per person:
//                         float32 (V, 3) vertices, metres, world (both: uint32 H + H-byte JSON header + data)
//   A person with a mesh is drawn as flat-shaded triangles in its colour (headlight, back faces culled,
//   SMPL's counter-clockwise outward winding); without one, as a skeleton.
// World frame = LiDAR frame: z up, metres (docs/conventions.md).
//
// Stale updates are dropped, never queued: onmessage only keeps the newest raw message; the
// render loop (requestAnimationFrame) parses and draws just that one. window.freecapViewer.stats
// counts what arrived, what was drawn and what was superseded (the browser test reads it).
"use strict";

const PARENTS = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21];
// One colour per person id (id % 12); none is close to the frustum or point colours.
const PALETTE = [[255, 59, 59], [59, 139, 255], [255, 210, 59], [59, 255, 139], [210, 59, 255], [255, 139, 59],
                 [59, 255, 255], [255, 59, 210], [160, 255, 59], [139, 59, 255], [255, 160, 200], [200, 160, 100]];
// Shade levels of a person's colour on its mesh (1 = facing the viewer); the browser test mirrors them.
const SHADES = [1.0, 0.84, 0.68, 0.52, 0.4];
const HEALTH = { ok: "#6cc080", tracking: "#6cc080", searching: "#e0b050", waiting: "#808080",
                 lost: "#e06c5a", no_solution: "#e06c5a", dead: "#e06c5a" };

const canvas = document.getElementById("scene");
const ctx = canvas.getContext("2d");
const stats = { updates: 0, rendered: 0, dropped: 0, frames: 0, updateRate: 0, renderRate: 0, lastSeq: null,
                persons: 0, cameras: 0, points: 0, errors: 0,
                meshEnabled: false, meshes: 0, meshFetches: 0, meshTriangles: 0, meshBuildMs: 0 };
const view = { target: [0, 0, -1], dist: 9, az: -2.2, el: 0.45, fov: 0.9, framed: false };
let pendingMsg = null;   // newest raw WebSocket message not yet drawn
let scene = { persons: [], t: null };
let cameras = [];
let points = new Float32Array(0);
let config = { mesh: false, mesh_hz: 5 };
let faces = null;        // Uint32Array (3F) or null (no model / no faces: vertices drawn as points)
const meshes = new Map(); // person id -> {t, verts: Float32Array (3V)}
const arrivals = [];     // update arrival times (ms) over the last 2 s
const draws = [];

const colourOf = (id) => PALETTE[((id % PALETTE.length) + PALETTE.length) % PALETTE.length];
const css = (c) => `rgb(${c[0]},${c[1]},${c[2]})`;

// ------------------------------------------------------------------ camera & projection
function basis() {
  const ce = Math.cos(view.el), se = Math.sin(view.el);
  const dir = [ce * Math.cos(view.az), ce * Math.sin(view.az), se];    // target -> eye
  const eye = [view.target[0] + view.dist * dir[0], view.target[1] + view.dist * dir[1], view.target[2] + view.dist * dir[2]];
  const fwd = [-dir[0], -dir[1], -dir[2]];
  let right = [fwd[1], -fwd[0], 0];                                     // fwd x z-up
  const n = Math.hypot(right[0], right[1]) || 1;
  right = [right[0] / n, right[1] / n, 0];
  const up = [right[1] * fwd[2], -right[0] * fwd[2], right[0] * fwd[1] - right[1] * fwd[0]];
  return { eye, fwd, right, up };
}

function projector() {
  const b = basis();
  const w = canvas.width, h = canvas.height, f = 0.5 * h / Math.tan(0.5 * view.fov);
  return (x, y, z) => {
    const dx = x - b.eye[0], dy = y - b.eye[1], dz = z - b.eye[2];
    const zc = dx * b.fwd[0] + dy * b.fwd[1] + dz * b.fwd[2];
    if (zc < 0.05) return null;
    const xc = dx * b.right[0] + dy * b.right[1] + dz * b.right[2];
    const yc = dx * b.up[0] + dy * b.up[1] + dz * b.up[2];
    return [0.5 * w + f * xc / zc, 0.5 * h - f * yc / zc, zc];
  };
}

function line(P, a, b) {
  const p = P(a[0], a[1], a[2]), q = P(b[0], b[1], b[2]);
  if (!p || !q) return;
  ctx.moveTo(p[0], p[1]);
  ctx.lineTo(q[0], q[1]);
}

// ------------------------------------------------------------------ drawing
function groundZ() {
  // the ground is the lowest ankle/foot seen, else 1.8 m below the LiDAR (its default height)
  let z = Infinity;
  for (const p of scene.persons) for (const j of [7, 8, 10, 11]) z = Math.min(z, p.joints[j][2]);
  return Number.isFinite(z) ? z - 0.03 : -1.8;
}

function drawGrid(P) {
  const z = groundZ(), c = view.target, half = 10;
  const x0 = Math.round(c[0]), y0 = Math.round(c[1]);
  ctx.strokeStyle = "#323641";
  ctx.lineWidth = 1;
  ctx.beginPath();
  for (let i = -half; i <= half; i++) {
    line(P, [x0 + i, y0 - half, z], [x0 + i, y0 + half, z]);
    line(P, [x0 - half, y0 + i, z], [x0 + half, y0 + i, z]);
  }
  ctx.stroke();
  ctx.lineWidth = 2;                                // world axes at the LiDAR: x red-ish, y green-ish, z blue-ish
  for (const [d, col] of [[[1, 0, 0], "#a05050"], [[0, 1, 0], "#50a050"], [[0, 0, 1], "#5070b0"]]) {
    ctx.strokeStyle = col;
    ctx.beginPath();
    line(P, [0, 0, 0], d);
    ctx.stroke();
  }
}

function drawPoints(P) {
  ctx.fillStyle = "rgba(150,160,180,0.55)";
  for (let i = 0; i + 2 < points.length; i += 3) {
    const p = P(points[i], points[i + 1], points[i + 2]);
    if (p) ctx.fillRect(p[0] - 1, p[1] - 1, 2, 2);
  }
}

function drawCamera(P, c) {
  if (!c.R_cam_from_world || !c.t_cam_from_world || !c.K) return;
  const R = c.R_cam_from_world, t = c.t_cam_from_world, K = c.K;
  const C = [0, 1, 2].map((i) => -(R[0][i] * t[0] + R[1][i] * t[1] + R[2][i] * t[2]));
  const [w, h] = c.image_size || [2 * K[0][2], 2 * K[1][2]];
  const d = 0.6;                                      // frustum depth, metres
  const corner = (u, v) => {
    const xc = (u - K[0][2]) / K[0][0] * d, yc = (v - K[1][2]) / K[1][1] * d, zc = d;
    return [0, 1, 2].map((i) => C[i] + R[0][i] * xc + R[1][i] * yc + R[2][i] * zc);
  };
  const cs = [corner(0, 0), corner(w, 0), corner(w, h), corner(0, h)];
  const health = !c.alive ? "dead" : (c.status || "waiting");
  ctx.strokeStyle = HEALTH[health] || "#808080";
  ctx.lineWidth = 2;
  ctx.beginPath();
  for (let i = 0; i < 4; i++) { line(P, C, cs[i]); line(P, cs[i], cs[(i + 1) % 4]); }
  ctx.stroke();
  const p = P(C[0], C[1], C[2]);
  if (p) { ctx.fillStyle = ctx.strokeStyle; ctx.fillText(c.camera_id, p[0] + 4, p[1] - 4); }
}

function drawPerson(P, person) {
  const col = css(colourOf(person.id)), J = person.joints;
  ctx.strokeStyle = col;
  ctx.fillStyle = col;
  ctx.lineWidth = 3;
  ctx.beginPath();
  for (let j = 1; j < 24; j++) line(P, J[PARENTS[j]], J[j]);
  ctx.stroke();
  for (let j = 0; j < 24; j++) {
    const p = P(J[j][0], J[j][1], J[j][2]);
    if (p) ctx.fillRect(p[0] - 2, p[1] - 2, 5, 5);
  }
  const head = P(J[15][0], J[15][1], J[15][2] + 0.25);
  if (head) ctx.fillText(String(person.id), head[0] - 4, head[1]);
}

function shadeColour(c, k) {
  const s = SHADES[k];
  return `rgb(${Math.round(c[0] * s)},${Math.round(c[1] * s)},${Math.round(c[2] * s)})`;
}

// Drawing a mesh means projecting its vertices and building its triangles' paths (a full SMPL mesh:
// ~40-75 ms per person in headless Chromium on this loaded 2-core machine), then filling them. So
// each person's mesh is drawn once into its own layer (an offscreen canvas) and the frame only
// composites the layers. A layer is redrawn when the person's mesh or the view changed, at most one
// per frame and only after as much time without building as the last build took (so building takes
// at most about half of the time and the frame rate holds), the stalest first. A person whose layer
// is for another view (while orbiting) is drawn as a skeleton until it is redrawn.
const meshLayers = new Map();  // person id -> {mesh, viewKey, canvas, triangles, built}
let lastBuild = { end: -Infinity, ms: 0 };

function viewKey() {
  return `${view.target.join(",")},${view.dist},${view.az},${view.el},${canvas.width}x${canvas.height}`;
}

function buildMeshPaths(b, verts) {
  // project every vertex once: screen x, y (NaN behind the eye)
  const w = canvas.width, h = canvas.height, f = 0.5 * h / Math.tan(0.5 * view.fov);
  const n = verts.length / 3, scr = new Float32Array(2 * n);
  for (let i = 0; i < n; i++) {
    const dx = verts[3 * i] - b.eye[0], dy = verts[3 * i + 1] - b.eye[1], dz = verts[3 * i + 2] - b.eye[2];
    const zc = dx * b.fwd[0] + dy * b.fwd[1] + dz * b.fwd[2];
    if (zc < 0.05) { scr[2 * i] = NaN; scr[2 * i + 1] = NaN; continue; }
    scr[2 * i] = 0.5 * w + f * (dx * b.right[0] + dy * b.right[1] + dz * b.right[2]) / zc;
    scr[2 * i + 1] = 0.5 * h - f * (dx * b.up[0] + dy * b.up[1] + dz * b.up[2]) / zc;
  }
  if (!faces) {                                      // no triangles in the model file: dense points
    const dots = new Path2D();
    for (let i = 0; i < n; i++) if (scr[2 * i] === scr[2 * i]) dots.rect(scr[2 * i] - 1, scr[2 * i + 1] - 1, 3, 3);
    return { paths: null, dots, triangles: 0 };
  }
  const paths = SHADES.map(() => new Path2D());
  let drawn = 0;
  for (let k = 0; k + 2 < faces.length; k += 3) {
    const a = faces[k], c1 = faces[k + 1], c2 = faces[k + 2];
    if (a >= n || c1 >= n || c2 >= n) continue;
    const ax = verts[3 * a], ay = verts[3 * a + 1], az = verts[3 * a + 2];
    const ux = verts[3 * c1] - ax, uy = verts[3 * c1 + 1] - ay, uz = verts[3 * c1 + 2] - az;
    const vx = verts[3 * c2] - ax, vy = verts[3 * c2 + 1] - ay, vz = verts[3 * c2 + 2] - az;
    const nx = uy * vz - uz * vy, ny = uz * vx - ux * vz, nz = ux * vy - uy * vx;
    const ex = b.eye[0] - ax, ey = b.eye[1] - ay, ez = b.eye[2] - az;
    const dot = nx * ex + ny * ey + nz * ez;
    if (!(dot > 0)) continue;                          // back face (or degenerate)
    const cos = dot / Math.sqrt((nx * nx + ny * ny + nz * nz) * (ex * ex + ey * ey + ez * ez));
    const lvl = Math.min(SHADES.length - 1, Math.floor((1 - cos) * SHADES.length));
    const x0 = scr[2 * a], x1 = scr[2 * c1], x2 = scr[2 * c2];
    if (x0 !== x0 || x1 !== x1 || x2 !== x2) continue;
    const p = paths[lvl];
    p.moveTo(x0, scr[2 * a + 1]); p.lineTo(x1, scr[2 * c1 + 1]); p.lineTo(x2, scr[2 * c2 + 1]); p.closePath();
    drawn += 1;
  }
  return { paths, dots: null, triangles: drawn };
}

function renderLayer(b, id, m, key, now) {
  const t0 = performance.now();
  const built = buildMeshPaths(b, m.verts);
  const old = meshLayers.get(id);
  const layer = old ? old.canvas : document.createElement("canvas");
  if (layer.width !== canvas.width || layer.height !== canvas.height) { layer.width = canvas.width; layer.height = canvas.height; }
  const lc = layer.getContext("2d"), col = colourOf(id);
  lc.clearRect(0, 0, layer.width, layer.height);
  if (built.dots) { lc.fillStyle = css(col); lc.fill(built.dots); }
  else for (let l = SHADES.length - 1; l >= 0; l--) { lc.fillStyle = shadeColour(col, l); lc.fill(built.paths[l]); }
  meshLayers.set(id, { mesh: m, viewKey: key, canvas: layer, triangles: built.triangles, built: now });
  const t1 = performance.now();
  lastBuild = { end: t1, ms: t1 - t0 };
  stats.meshBuildMs = Math.round(t1 - t0);
}

function updateMeshLayers(b, persons, now) {
  const key = viewKey();
  for (const id of [...meshLayers.keys()]) if (!meshes.has(id)) meshLayers.delete(id);
  if (performance.now() - lastBuild.end < lastBuild.ms) return key;   // building <= ~half the time
  let best = null;
  for (const p of persons) {
    const m = meshes.get(p.id), c = meshLayers.get(p.id);
    if (!m || (c && c.mesh === m && c.viewKey === key)) continue;
    const age = c ? (c.viewKey !== key ? -1e12 : 0) + c.built : -Infinity;  // wrong view first, then stalest
    if (best === null || age < best[0]) best = [age, p.id, m];
  }
  if (best) renderLayer(b, best[1], best[2], key, now);
  return key;
}

function drawPersonOrMesh(P, key, person) {
  const c = config.mesh ? meshLayers.get(person.id) : undefined;
  if (!c || c.viewKey !== key) { drawPerson(P, person); return false; }
  const col = colourOf(person.id);
  ctx.drawImage(c.canvas, 0, 0);
  stats.meshTriangles += c.triangles;
  const J = person.joints, head = P(J[15][0], J[15][1], J[15][2] + 0.35);
  if (head) { ctx.fillStyle = css(col); ctx.fillText(String(person.id), head[0] - 4, head[1]); }
  return true;
}

function frameScene() {
  if (!scene.persons.length) return;
  const c = [0, 0, 0];
  for (const p of scene.persons) for (let i = 0; i < 3; i++) c[i] += p.joints[0][i] / scene.persons.length;
  let r = 1;
  for (const p of scene.persons) r = Math.max(r, Math.hypot(p.joints[0][0] - c[0], p.joints[0][1] - c[1]));
  view.target = c;
  view.dist = Math.min(60, 2.2 * r + 4);
  view.framed = true;
}

function resize() {
  const dpr = window.devicePixelRatio || 1;
  const w = Math.floor(canvas.clientWidth * dpr), h = Math.floor(canvas.clientHeight * dpr);
  if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
}

function rate(list, now) {
  while (list.length && list[0] < now - 2000) list.shift();
  return list.length / 2;
}

function render(now) {
  if (pendingMsg !== null) {
    try {
      const msg = JSON.parse(pendingMsg);
      scene = { persons: msg.persons || [], t: msg.t };
      stats.lastSeq = msg.seq;
      stats.rendered += 1;
      draws.push(now);
      if (!view.framed) frameScene();
      updatePeople();
    } catch (e) { stats.errors += 1; }
    pendingMsg = null;
  }
  resize();
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  ctx.font = `${Math.round(12 * (window.devicePixelRatio || 1))}px system-ui, sans-serif`;
  const P = projector();
  drawGrid(P);
  drawPoints(P);
  for (const c of cameras) drawCamera(P, c);
  const b = basis();
  const dist2 = (p) => (p.joints[0][0] - b.eye[0]) ** 2 + (p.joints[0][1] - b.eye[1]) ** 2 + (p.joints[0][2] - b.eye[2]) ** 2;
  const order = config.mesh ? [...scene.persons].sort((p, q) => dist2(q) - dist2(p)) : scene.persons;  // far first
  const key = config.mesh ? updateMeshLayers(b, scene.persons, now) : null;
  let nm = 0;
  stats.meshTriangles = 0;
  for (const p of order) if (drawPersonOrMesh(P, key, p)) nm += 1;
  stats.meshes = nm;
  stats.frames += 1;
  stats.updateRate = rate(arrivals, now);
  stats.renderRate = rate(draws, now);
  stats.persons = scene.persons.length;
  document.getElementById("rate").textContent = stats.updateRate.toFixed(1);
  document.getElementById("t").textContent = scene.t == null ? "–" : scene.t.toFixed(2);
  requestAnimationFrame(render);
}

// ------------------------------------------------------------------ side panel
function cell(text, cls) {
  const td = document.createElement("td");
  td.textContent = text;
  if (cls) td.className = cls;
  return td;
}

function fmt(v, digits) { return v == null || !Number.isFinite(v) ? "–" : v.toFixed(digits); }

function updateCameras() {
  const body = document.querySelector("#cameras tbody");
  body.replaceChildren(...cameras.map((c) => {
    const tr = document.createElement("tr");
    tr.dataset.camera = c.camera_id;
    const health = !c.alive ? "bad" : ({ ok: "ok", tracking: "ok", searching: "warn", waiting: "warn" }[c.status] || "bad");
    tr.append(cell(c.camera_id, health), cell(fmt(c.fps, 1)), cell(String(c.matches ?? 0)),
              cell(fmt(c.reproj_err_px, 1)), cell(fmt(c.clock_offset_s, 3)), cell(c.K ? fmt(c.K[0][0], 0) : "–"));
    return tr;
  }));
  document.getElementById("ncams").textContent = `(${cameras.length})`;
  stats.cameras = cameras.length;
}

function updatePeople() {
  const body = document.querySelector("#people tbody");
  const ps = [...scene.persons].sort((a, b) => a.id - b.id);
  body.replaceChildren(...ps.map((p) => {
    const tr = document.createElement("tr");
    tr.dataset.person = p.id;
    const td = cell(String(p.id));
    const sw = document.createElement("span");
    sw.className = "swatch";
    sw.style.background = css(colourOf(p.id));
    td.prepend(sw);
    tr.append(td, cell((p.sensors || []).join(", ")));
    return tr;
  }));
  document.getElementById("npeople").textContent = `(${ps.length})`;
}

// ------------------------------------------------------------------ data
function connect() {
  const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws/poses`);
  ws.onopen = () => { document.getElementById("conn").textContent = "live"; };
  ws.onmessage = (ev) => {
    if (pendingMsg !== null) stats.dropped += 1;   // superseded before it was drawn: dropped
    pendingMsg = ev.data;
    stats.updates += 1;
    arrivals.push(performance.now());
  };
  ws.onclose = () => {
    document.getElementById("conn").textContent = "reconnecting…";
    setTimeout(connect, 1000);
  };
}

async function poll(url, every_ms, handle, binary) {
  for (;;) {
    try {
      const r = await fetch(url, { cache: "no-store" });
      if (r.ok) handle(binary ? await r.arrayBuffer() : await r.json());
    } catch (e) { stats.errors += 1; }
    await new Promise((res) => setTimeout(res, every_ms));
  }
}

// header-framed binary arrays of the gateway: uint32 H, H bytes of JSON, then the data
function unpack(buf, Typed) {
  const n = new DataView(buf).getUint32(0, true);
  const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 4, n)));
  return { header, data: new Typed(buf, 4 + n) };
}

async function meshLoop() {
  // one round of fetches (one per person, in parallel) at a time, at most mesh_hz rounds a second:
  // a slow gateway makes rounds rarer, requests never pile up; each answer replaces the last (latest wins)
  const every = 1000 / Math.max(0.2, config.mesh_hz || 5);
  for (;;) {
    const start = performance.now();
    const ids = scene.persons.map((p) => p.id);
    for (const id of [...meshes.keys()]) if (!ids.includes(id)) meshes.delete(id);
    await Promise.all(ids.map(async (id) => {
      try {
        const r = await fetch(`/persons/${id}/mesh`, { cache: "no-store" });
        if (!r.ok) { meshes.delete(id); return; }      // e.g. 409: this result has no betas -> skeleton
        const { header, data } = unpack(await r.arrayBuffer(), Float32Array);
        const old = meshes.get(id);
        if (!old || header.t >= old.t) meshes.set(id, { t: header.t, verts: data });
        stats.meshFetches += 1;
      } catch (e) { stats.errors += 1; }
    }));
    await new Promise((res) => setTimeout(res, Math.max(0, every - (performance.now() - start))));
  }
}

async function startMeshes() {
  try {
    const r = await fetch("/viewer/config", { cache: "no-store" });
    if (r.ok) config = { ...config, ...(await r.json()) };
  } catch (e) { stats.errors += 1; }
  if (!config.mesh) return;                          // no SMPL model at the gateway: skeletons only
  try {
    const r = await fetch("/mesh/faces");
    if (r.ok) faces = unpack(await r.arrayBuffer(), Uint32Array).data;
  } catch (e) { stats.errors += 1; }
  stats.meshEnabled = true;
  meshLoop();
}

// ------------------------------------------------------------------ orbit / zoom / pan
let drag = null;
canvas.addEventListener("contextmenu", (e) => e.preventDefault());
canvas.addEventListener("mousedown", (e) => { drag = { x: e.clientX, y: e.clientY, pan: e.shiftKey || e.button === 2 }; });
window.addEventListener("mouseup", () => { drag = null; });
window.addEventListener("mousemove", (e) => {
  if (!drag) return;
  const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
  drag.x = e.clientX; drag.y = e.clientY;
  if (drag.pan) {
    const b = basis(), s = view.dist * 0.002;
    for (let i = 0; i < 3; i++) view.target[i] += -dx * s * b.right[i] + dy * s * b.up[i];
  } else {
    view.az -= dx * 0.008;
    view.el = Math.max(-1.4, Math.min(1.5, view.el + dy * 0.008));
  }
});
canvas.addEventListener("wheel", (e) => {
  e.preventDefault();
  view.dist = Math.max(1, Math.min(200, view.dist * Math.exp(e.deltaY * 0.001)));
}, { passive: false });
canvas.addEventListener("dblclick", () => frameScene());

window.freecapViewer = { stats, view, colourOf, PALETTE, SHADES };
connect();
startMeshes();
poll("/cameras", 1000, (cs) => { cameras = cs; updateCameras(); });
poll("/viewer/points.bin", 500, (buf) => { points = new Float32Array(buf); stats.points = points.length / 3; }, true);
requestAnimationFrame(render);
