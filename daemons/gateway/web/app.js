// The operator's page: renders the box's state from the gateway's admin listener.
// Data: Server-Sent Events at /api/events (one `state` a second, see operator.rs PageState),
// the latest frame pair at /api/frame/*, the static map from above at /api/map/static.
// It never writes to the box. No framework and no build step: plain DOM.
"use strict";

const $ = (id) => document.getElementById(id);
const SVG = "http://www.w3.org/2000/svg";
let shownFrame = null;
let staticMap = null;
let staticVersion = null;
let lastState = null;

function el(tag, attrs = {}, text) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (text !== undefined) e.textContent = text;
  return e;
}

function ago(unixMs) {
  const s = Math.max(0, (Date.now() - unixMs) / 1000);
  return s < 90 ? `${s.toFixed(0)} s ago` : s < 5400 ? `${(s / 60).toFixed(0)} min ago` : new Date(unixMs).toLocaleString();
}

function duration(s) {
  if (s < 120) return `${s.toFixed(0)} s`;
  if (s < 7200) return `${(s / 60).toFixed(0)} min`;
  return `${(s / 3600).toFixed(1)} h`;
}

function renderDaemons(daemons) {
  const body = $("daemons").tBodies[0];
  body.replaceChildren();
  for (const d of daemons) {
    const tr = el("tr", { "data-daemon": d.daemon, "data-state": d.state });
    tr.append(el("td", {}, d.daemon));
    const state = el("td");
    state.append(el("span", { class: `badge ${d.state}` }, d.state));
    tr.append(state, el("td", { class: "num" }, duration(d.uptime_s)), el("td", {}, d.note));
    tr.append(el("td", { class: "error-text" }, d.last_error));
    const counters = el("td", { class: "counters" });
    for (const [name, value] of Object.entries(d.metrics)) {
      const shown = Number.isInteger(value) ? value : value.toFixed(2);
      const item = el("span", {}, `${name} `);
      item.append(el("b", {}, String(shown)));
      counters.append(item, document.createTextNode("  "));
    }
    tr.append(counters);
    body.append(tr);
  }
}

function renderFrame(frame, tracks) {
  if (!frame) {
    $("frame-info").textContent = "(no frame pair yet)";
    return;
  }
  $("frame-info").textContent = `frame ${frame.frame_id}, ${frame.events} events, t = ${(frame.t_us / 1e6).toFixed(2)} s`;
  if (frame.frame_id !== shownFrame) {
    shownFrame = frame.frame_id;
    $("event-image").src = `/api/frame/event.png?frame=${frame.frame_id}`;
    if (frame.rgb_size[0] > 0) $("rgb-image").src = `/api/frame/rgb.jpg?frame=${frame.frame_id}`;
  }
  const svg = $("event-boxes");
  const [w, h] = frame.event_size;
  svg.setAttribute("viewBox", `0 0 ${w} ${h}`);
  svg.replaceChildren();
  const boxes = tracks ? tracks.tracks : [];
  for (const t of boxes) {
    const [x, y, bw, bh] = t.bbox;
    const r = document.createElementNS(SVG, "rect");
    r.setAttribute("class", t.missed_frames > 0 ? "track missed" : "track");
    r.setAttribute("data-track", t.id);
    r.setAttribute("x", x); r.setAttribute("y", y);
    r.setAttribute("width", bw); r.setAttribute("height", bh);
    svg.append(r);
    const label = document.createElementNS(SVG, "text");
    label.setAttribute("class", "track-id");
    label.setAttribute("x", x + 2); label.setAttribute("y", Math.max(10, y - 2));
    label.textContent = `#${t.id} ${(t.score * 100).toFixed(0)}%`;
    svg.append(label);
  }
  svg.dataset.boxes = String(boxes.length);
  $("tracks-info").textContent = tracks ? `(${boxes.length} on frame ${tracks.frame_id}, ${tracks.backend})` : "(no tracks yet)";
}

function trackColour(id) {
  const hue = (Number(id) * 137.5) % 360;
  return `hsl(${hue}, 80%, 65%)`;
}

function drawTopDown(state) {
  const canvas = $("topdown");
  const ctx = canvas.getContext("2d");
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  const live = state.live;
  const fixes = state.queries.filter((q) => q.position);
  // The view holds the static map's bounds and everything seen now.
  let [x0, y0, x1, y1] = staticMap && staticMap.points.length ? staticMap.bounds : [Infinity, Infinity, -Infinity, -Infinity];
  for (const p of live.points) { x0 = Math.min(x0, p.xy[0]); y0 = Math.min(y0, p.xy[1]); x1 = Math.max(x1, p.xy[0]); y1 = Math.max(y1, p.xy[1]); }
  for (const q of fixes) { x0 = Math.min(x0, q.position[0]); y0 = Math.min(y0, q.position[1]); x1 = Math.max(x1, q.position[0]); y1 = Math.max(y1, q.position[1]); }
  if (!isFinite(x0)) { x0 = 0; y0 = 0; x1 = 10; y1 = 10; }
  const pad = 0.5;
  const scale = Math.min((canvas.width - 20) / (x1 - x0 + 2 * pad), (canvas.height - 20) / (y1 - y0 + 2 * pad));
  // Map x to the right, y up (z up, seen from above), the venue centred.
  const left = (canvas.width - (x1 - x0 + 2 * pad) * scale) / 2;
  const bottom = (canvas.height - (y1 - y0 + 2 * pad) * scale) / 2;
  const px = (x) => left + (x - x0 + pad) * scale;
  const py = (y) => canvas.height - bottom - (y - y0 + pad) * scale;
  ctx.fillStyle = "#6e7681";
  if (staticMap) for (const [x, y] of staticMap.points) ctx.fillRect(px(x), py(y), 1.5, 1.5);
  for (const p of live.points) {
    ctx.fillStyle = p.layer === "scene_update" ? "#d2a8ff" : trackColour(p.track);
    ctx.fillRect(px(p.xy[0]) - 1.5, py(p.xy[1]) - 1.5, 3, 3);
  }
  ctx.strokeStyle = "#58a6ff"; ctx.fillStyle = "#58a6ff";
  for (const q of fixes) {
    ctx.beginPath();
    ctx.arc(px(q.position[0]), py(q.position[1]), Math.max(3, (q.accuracy_m || 0) * scale), 0, 2 * Math.PI);
    ctx.stroke();
    ctx.fillRect(px(q.position[0]) - 2, py(q.position[1]) - 2, 4, 4);
  }
  // A metre scale bar.
  ctx.fillStyle = "#8b95a3"; ctx.fillRect(14, canvas.height - 16, scale, 2);
  ctx.fillText("1 m", 14, canvas.height - 20);
  canvas.dataset.staticPoints = String(staticMap ? staticMap.points.length : 0);
  canvas.dataset.dynamicPoints = String(live.points.length);
  canvas.dataset.fixes = String(fixes.length);
  const tracks = new Set(live.points.filter((p) => p.layer === "dynamic").map((p) => p.track));
  $("venue-info").textContent = `(${staticMap ? staticMap.points_total : 0} static points, ${live.dynamic_points} moving in ${tracks.size} tracks, ${fixes.length} phone fixes)`;
}

function renderQueries(queries, total) {
  const body = $("queries").tBodies[0];
  body.replaceChildren();
  for (const q of queries) {
    const tr = el("tr", { class: "query", "data-code": q.code, "data-status": q.status });
    tr.append(el("td", {}, new Date(q.unix_ms).toLocaleTimeString()), el("td", {}, q.device || "—"));
    tr.append(el("td", { class: "num" }, String(q.status)));
    const result = el("td");
    result.append(el("span", { class: `badge ${q.code === "localized" ? "localized" : q.status >= 500 ? "error" : "warn"}` }, q.code));
    tr.append(result);
    tr.append(el("td", { class: "num" }, q.position ? q.position.map((v) => v.toFixed(2)).join(", ") : ""));
    tr.append(el("td", { class: "num" }, q.accuracy_m != null ? q.accuracy_m.toFixed(3) : ""));
    tr.append(el("td", { class: "num" }, q.inliers ? `${q.inliers[0]} + ${q.inliers[1]}` : ""));
    tr.append(el("td", { class: "num" }, q.total_ms.toFixed(0)), el("td", {}, q.reason));
    body.append(tr);
  }
  $("queries-info").textContent = `(${total} since the gateway started; the last ${queries.length} here)`;
}

function renderCalibration(c) {
  const box = $("calibration");
  box.replaceChildren();
  if (!c.dir) { box.append(el("p", {}, "No calibration directory configured ([depth] calibration_dir).")); return; }
  const dl = el("dl");
  dl.append(el("dt", {}, "directory"), el("dd", {}, c.dir));
  for (const f of c.files) {
    const dd = el("dd");
    dd.append(el("span", { class: `badge ${f.present ? "pass" : "fail"}` }, f.present ? "present" : "missing"));
    if (f.version != null) dd.append(document.createTextNode(` version ${f.version}`));
    if (f.modified_unix_s) dd.append(document.createTextNode(`, ${ago(f.modified_unix_s * 1000)}`));
    dl.append(el("dt", {}, f.name), dd);
  }
  dl.append(el("dt", {}, "registration"), el("dd", {}, c.registration_sigma_m != null ? `σ ${(c.registration_sigma_m * 1000).toFixed(1)} mm` : "not registered (evsbox calibrate register)"));
  const sync = el("dd", { id: "sync-check" });
  if (c.sync_check) {
    sync.append(el("span", { class: `badge ${c.sync_check.pass ? "pass" : "fail"}` }, c.sync_check.pass ? "pass" : "fail"));
    sync.append(document.createTextNode(` ${c.sync_check.summary} (${c.sync_check.mode}${c.sync_check.modified_unix_s ? ", " + ago(c.sync_check.modified_unix_s * 1000) : ""})`));
  } else sync.textContent = "never run (evsbox calibrate sync-check)";
  dl.append(el("dt", {}, "last sync-check"), sync);
  box.append(dl);
}

function renderMap(live) {
  const box = $("map");
  box.replaceChildren();
  const dl = el("dl");
  const row = (k, v) => dl.append(el("dt", {}, k), el("dd", {}, v));
  row("static map", staticMap && staticMap.path ? staticMap.path : live.status === 1 ? "none loaded" : "…");
  row("static version", String(live.static_version));
  row("static points", String(live.static_points));
  row("dynamic version", String(live.dynamic_version));
  row("dynamic points now", String(live.dynamic_points));
  row("scene-update points", String(live.scene_update_points));
  row("versions", "a lifelong map store keeps every version: `evsbox map versions --store DIR` lists them, `evsbox map rollback V` serves one again (the page does not change the map)");
  box.append(dl);
}

async function loadStaticMap(version) {
  try {
    const r = await fetch("/api/map/static");
    if (r.ok) { staticMap = await r.json(); staticVersion = version; if (lastState) drawTopDown(lastState); }
  } catch (_) { /* the next state retries */ }
}

function render(state) {
  lastState = state;
  $("version").textContent = `v${state.version}`;
  $("clock").textContent = new Date(state.unix_ms).toLocaleTimeString();
  renderDaemons(state.daemons);
  renderFrame(state.frame, state.tracks);
  if (state.live.static_version !== staticVersion || !staticMap || !staticMap.path) loadStaticMap(state.live.static_version);
  drawTopDown(state);
  renderQueries(state.queries, state.queries_total);
  renderCalibration(state.calibration);
  renderMap(state.live);
  document.body.dataset.updates = String(Number(document.body.dataset.updates || 0) + 1);
}

function connect() {
  const source = new EventSource("/api/events");
  source.addEventListener("open", () => { $("link").textContent = "live"; $("link").className = "badge live"; });
  source.addEventListener("state", (e) => render(JSON.parse(e.data)));
  source.addEventListener("error", () => { $("link").textContent = "reconnecting…"; $("link").className = "badge down"; });
}

fetch("/api/state").then((r) => r.json()).then(render).catch(() => {});
connect();
