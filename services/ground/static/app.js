// LARS ground station dashboard: live state over Server-Sent Events (/events, polling
// /api/state as fallback), the map from /api/map, the preview from /preview.jpg.
"use strict";

const $ = (id) => document.getElementById(id);
const MAP_BG = "#10141a";
const ALARM_PHASES = new Set(["ABORTED", "FAILED", "HOLD", "RETURN"]);
const DONE_PHASES = new Set(["LANDED", "DISARMED"]);
const CONFIRM = { land_now: "Land now, here, without a chosen site?", return: "Return to launch?" };

let config = { role: "observer", buttons: [], classes: [] };
let state = null;
let lastEvent = 0;
let previewSeq = -1, previewLoading = false;
let mapData = null, mapSeq = -1, mapFetching = false, lastMapFetch = 0;

function fmt(v, digits = 1) {
  return v === null || v === undefined || Number.isNaN(v) ? "–" : Number(v).toFixed(digits);
}
function fmtDuration(s) {
  if (s === null || s === undefined) return "–";
  if (s < 90) return `${s.toFixed(0)} s`;
  if (s < 5400) return `${(s / 60).toFixed(1)} min`;
  return `${(s / 3600).toFixed(1)} h`;
}
function el(tag, text, cls) {
  const e = document.createElement(tag);
  if (text !== undefined) e.textContent = text;
  if (cls) e.className = cls;
  return e;
}
function rgb(c) { return `rgb(${c[0]},${c[1]},${c[2]})`; }
function yawOf(q) {  // quat_xyzw -> yaw (rad) about z, map frame ENU
  const [x, y, z, w] = q;
  return Math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z));
}

// ---- commands (operator role only; the server refuses them for an observer) ----
function buildButtons() {
  const box = $("commands");
  box.replaceChildren();
  if (config.role !== "operator") { box.hidden = true; return; }
  for (const cmd of config.buttons) {
    const b = el("button", cmd.replace("_", " "));
    b.id = `cmd-${cmd}`;
    b.dataset.command = cmd;
    if (cmd === "abort") b.className = "danger";
    b.addEventListener("click", () => sendCommand(cmd));
    box.appendChild(b);
  }
  box.hidden = false;
}

async function sendCommand(cmd) {
  if (CONFIRM[cmd] && !window.confirm(CONFIRM[cmd])) return;
  const log = $("command-log");
  log.textContent = `${cmd}: sending…`;
  try {
    const r = await fetch(`/api/command/${cmd}`, {
      method: "POST", headers: { "Content-Type": "application/json" }, body: "{}",
    });
    const j = await r.json();
    log.textContent = r.ok ? `${cmd}: sent (request ${j.request_id}) at ${new Date().toLocaleTimeString()}`
                           : `${cmd}: refused (${r.status}): ${j.error}`;
    log.className = r.ok ? "command-log ok" : "command-log bad";
  } catch (e) {
    log.textContent = `${cmd}: failed: ${e}`;
    log.className = "command-log bad";
  }
}

// ---- header, pose, sites, health ----
function renderHeader(s) {
  const fs = s.state;
  const phase = $("phase");
  phase.textContent = fs ? fs.phase : "–";
  phase.className = "phase" + (fs && ALARM_PHASES.has(fs.phase) ? " alarm" : "") + (fs && DONE_PHASES.has(fs.phase) ? " done" : "");
  $("reason").textContent = fs ? `${fs.reason || ""}${fs.previous_phase ? ` (from ${fs.previous_phase})` : ""} · ${fmt(fs.phase_time_s)} s in phase` : "waiting for flight/state";
  $("approval").hidden = !(fs && fs.awaiting_approval);
  $("mission-time").textContent = fs ? fmtDuration(fs.mission_time_s) : "–";
  $("role").textContent = s.role;
  for (const cmd of ["approve", "reject"]) {
    const b = $(`cmd-${cmd}`);
    if (b) b.className = fs && fs.awaiting_approval ? "attention" : "";
  }
}

function renderPose(s) {
  const rows = [];
  const t = s.telemetry, o = s.odometry;
  if (t) {
    rows.push(["autopilot position (m)", t.position_m.map((v) => fmt(v, 2)).join(", ")]);
    rows.push(["speed (m/s)", fmt(Math.hypot(...t.velocity_mps), 2)]);
    rows.push(["heading (°)", fmt(yawOf(t.quat_xyzw) * 180 / Math.PI, 0)]);
    rows.push(["armed / in air", `${t.armed ? "armed" : "disarmed"} / ${t.landed_state}`]);
    rows.push(["flight mode", t.flight_mode]);
    rows.push(["battery", t.battery_remaining === null ? "–" : `${(t.battery_remaining * 100).toFixed(0)} %`]);
    rows.push(["telemetry age", `${fmt(t.age_s, 1)} s`]);
  } else rows.push(["telemetry", "none yet"]);
  if (o) {
    rows.push(["odometry position (m)", o.position_m.map((v) => fmt(v, 2)).join(", ")]);
    rows.push(["odometry", `${o.degenerate ? "DEGENERATE " + o.degenerate_axes.join(" ") : "ok"} · ${o.n_features} features · ${fmt(o.age_s, 1)} s`]);
  } else rows.push(["odometry", "none yet"]);
  const tb = $("pose").tBodies[0];
  tb.replaceChildren(...rows.map(([k, v]) => { const tr = el("tr"); tr.append(el("td", k), el("td", v)); return tr; }));
}

function renderSites(s) {
  const ls = s.sites;
  const tb = $("sites").tBodies[0];
  tb.replaceChildren();
  if (!ls) { $("sites-info").textContent = "none yet"; return; }
  const target = s.state && s.state.target_m;
  $("sites-info").textContent = ls.sites.length ? `${ls.sites.length} sites, ${ls.n_map_points} map points`
                                                : `no site: ${ls.no_site_reason || "none found"}`;
  const sorted = ls.sites.map((x, i) => [i, x]).sort((a, b) => b[1].score - a[1].score);
  for (const [i, site] of sorted.slice(0, 10)) {
    const tr = el("tr");
    const chosen = target && Math.hypot(target[0] - site.position_m[0], target[1] - site.position_m[1]) < 0.5;
    if (chosen) tr.className = "best";
    const cls = config.classes[site.class_id];
    tr.append(el("td", `${i}${chosen ? " ★" : ""}`), el("td", site.position_m.map((v) => fmt(v, 1)).join(", ")),
              el("td", fmt(site.score, 2)), el("td", cls ? cls.name : site.class_id),
              el("td", fmt(site.sigma_z_m, 3)), el("td", fmt(site.slope_rad * 180 / Math.PI, 1)),
              el("td", fmt(site.edge_distance_m, 1)),
              el("td", site.transit_top_m == null ? "unmapped" : fmt(site.transit_top_m - site.position_m[2], 1)));
    tb.appendChild(tr);
  }
}

function ratesText(rates) {
  const items = Object.entries(rates || {}).sort((a, b) => b[1] - a[1]);
  return items.length ? items.map(([k, v]) => `${k} ${v.toFixed(1)}`).join("\n") : "–";
}

function renderHealth(s) {
  const tb = $("health").tBodies[0];
  tb.replaceChildren();
  for (const row of s.services) {
    const tr = el("tr");
    tr.dataset.service = row.service;
    const alive = el("td", row.alive ? "● alive" : `○ gone${row.gone_for_s !== null ? ` ${fmt(row.gone_for_s, 0)} s` : ""}`,
                     row.alive ? "ok" : "bad");
    const st = el("td", row.state || "–", row.state === "ok" ? "ok" : row.state === "degraded" ? "warn" : row.state ? "bad" : "");
    const drops = el("td", String(row.drops_total));
    drops.title = Object.entries(row.drops).map(([k, v]) => `${k}: ${v}`).join("\n");
    const rates = el("td", ratesText(row.rates_hz), "rates");
    rates.style.whiteSpace = "pre";
    const age = el("td", row.health_age_s === null ? "–" : `${fmt(row.health_age_s, 1)} s`,
                   row.health_age_s !== null && row.health_age_s > 3 ? "warn" : "");
    tr.append(el("td", row.service), alive, st, el("td", fmtDuration(row.uptime_s)), rates, drops,
              el("td", row.last_error || "", "err"), age);
    tb.appendChild(tr);
  }
  if (!s.services.length) {
    const tr = el("tr"); const td = el("td", "no service seen yet"); td.colSpan = 8; tr.appendChild(td); tb.appendChild(tr);
  }
  const link = s.link || {};
  const rx = Object.entries(link.rates_hz || {}).filter(([k]) => k.startsWith("rx:")).map(([k, v]) => `${k.slice(3)} ${v.toFixed(1)}`);
  const nd = Object.values(link.drops || {}).reduce((a, b) => a + b, 0);
  $("link-info").textContent = `ground rx Hz: ${rx.join(" · ") || "–"}${nd ? ` · ${nd} dropped` : ""}`;
}

// ---- camera preview and track overlay ----
function updatePreview(s) {
  const p = s.preview;
  if (!p || p.seq === previewSeq || previewLoading) { drawOverlay(); return; }
  previewLoading = true;
  const img = $("preview");
  img.onload = () => { previewLoading = false; $("preview-none").hidden = true; drawOverlay(); };
  img.onerror = () => { previewLoading = false; };
  previewSeq = p.seq;
  img.src = `/preview.jpg?seq=${p.seq}`;
  $("preview-info").textContent = `${p.width}×${p.height} · ${fmt(p.age_s, 1)} s`;
}

function rectCorners(r) {  // cv2.minAreaRect convention: centre, size, angle in degrees
  const a = r.angle_deg * Math.PI / 180, c = Math.cos(a), s = Math.sin(a);
  return [[-1, -1], [1, -1], [1, 1], [-1, 1]].map(([u, v]) => {
    const x = u * r.w / 2, y = v * r.h / 2;
    return [r.cx + x * c - y * s, r.cy + x * s + y * c];
  });
}

function strokePoly(ctx, pts, sx, sy) {
  ctx.beginPath();
  pts.forEach(([x, y], i) => (i ? ctx.lineTo(x * sx, y * sy) : ctx.moveTo(x * sx, y * sy)));
  ctx.closePath();
  ctx.stroke();
}

function drawOverlay() {
  const img = $("preview"), cv = $("overlay");
  if (!img.naturalWidth) return;
  if (cv.width !== img.naturalWidth || cv.height !== img.naturalHeight) {
    cv.width = img.naturalWidth; cv.height = img.naturalHeight;
  }
  const ctx = cv.getContext("2d");
  ctx.clearRect(0, 0, cv.width, cv.height);
  const lw = Math.max(1.5, cv.width / 300);
  const c = state && state.candidates;
  if (c && c.age_s < 3 && c.width > 0) {
    const sx = cv.width / c.width, sy = cv.height / c.height;
    ctx.strokeStyle = "rgba(255,255,0,0.7)"; ctx.lineWidth = lw * 0.7;
    ctx.fillStyle = "rgba(255,255,0,0.9)"; ctx.font = `${Math.round(lw * 6)}px sans-serif`;
    for (const cand of c.candidates) {
      strokePoly(ctx, rectCorners(cand.rect), sx, sy);
      ctx.fillText(`${cand.id}:${cand.score.toFixed(2)}`, cand.rect.cx * sx, cand.rect.cy * sy);
    }
  }
  const t = state && state.track;
  const info = $("track-info");
  if (!t) { info.textContent = "track: none yet"; return; }
  info.textContent = `track ${t.state} · score ${fmt(t.score, 2)} · request ${t.request_id}${t.reacquired ? " · re-acquired" : ""}` +
                     `${t.offset_m ? ` · offset ${t.offset_m.map((v) => fmt(v, 2)).join(", ")} m` : ""} · ${fmt(t.age_s, 1)} s`;
  if (t.state !== "TRACKING" || t.age_s > 3 || !(t.width > 0)) return;
  const sx = cv.width / t.width, sy = cv.height / t.height;
  ctx.lineWidth = lw * 1.5;
  if (t.outline_px && t.outline_px.length > 2) {
    ctx.strokeStyle = "rgba(0,255,255,0.95)";
    strokePoly(ctx, t.outline_px, sx, sy);
  }
  if (t.rect) {
    ctx.strokeStyle = "rgba(0,255,0,0.95)";
    strokePoly(ctx, rectCorners(t.rect), sx, sy);
    ctx.beginPath();
    ctx.arc(t.rect.cx * sx, t.rect.cy * sy, lw * 2, 0, 2 * Math.PI);
    ctx.stroke();
  }
}

// ---- top-down map ----
function maybeFetchMap(s) {
  const now = Date.now();
  const changed = s.map && s.map.seq !== mapSeq;
  if (mapFetching || (!changed && now - lastMapFetch < 1000)) { return; }
  mapFetching = true;
  lastMapFetch = now;
  fetch(`/api/map?have=${mapSeq}`).then((r) => r.json()).then((j) => {
    if (j.map && !j.map.unchanged) { mapSeq = j.map.seq; mapData = j; }
    else if (mapData) { mapData = { ...j, map: mapData.map }; }
    else mapData = j;
    drawMap();
  }).catch(() => {}).finally(() => { mapFetching = false; });
}

function drawMap() {
  const cv = $("map"), ctx = cv.getContext("2d");
  const W = cv.width, H = cv.height;
  ctx.fillStyle = MAP_BG; ctx.fillRect(0, 0, W, H);
  if (!mapData) return;
  const m = mapData.map;
  const xs = [], ys = [];
  if (m && m.bounds) { xs.push(m.bounds[0], m.bounds[2]); ys.push(m.bounds[1], m.bounds[3]); }
  for (const tr of Object.values(mapData.trajectory)) for (const p of tr) { xs.push(p[0]); ys.push(p[1]); }
  for (const s of mapData.sites) { xs.push(s.position_m[0]); ys.push(s.position_m[1]); }
  if (mapData.target_m) { xs.push(mapData.target_m[0]); ys.push(mapData.target_m[1]); }
  const st = state && state.telemetry;
  if (st) { xs.push(st.position_m[0]); ys.push(st.position_m[1]); }
  if (!xs.length) { ctx.fillStyle = "#8b95a1"; ctx.fillText("no map yet", 10, 20); return; }
  let x0 = Math.min(...xs), x1 = Math.max(...xs), y0 = Math.min(...ys), y1 = Math.max(...ys);
  const pad = Math.max(2, 0.05 * Math.max(x1 - x0, y1 - y0));
  x0 -= pad; x1 += pad; y0 -= pad; y1 += pad;
  const scale = Math.min(W / (x1 - x0), H / (y1 - y0));
  const ox = (W - (x1 - x0) * scale) / 2, oy = (H - (y1 - y0) * scale) / 2;
  const X = (x) => ox + (x - x0) * scale, Y = (y) => H - (oy + (y - y0) * scale);  // y (north) up

  if (m && m.x_m) {
    const size = Math.max(1.5, m.cell_m * scale + 0.5);  // overlap a little: no seams
    const colours = config.classes.map((c) => rgb(c.rgb));
    for (let i = 0; i < m.x_m.length; i++) {
      ctx.fillStyle = colours[m.label[i]] || "#fff";
      ctx.fillRect(X(m.x_m[i]) - size / 2, Y(m.y_m[i]) - size / 2, size, size);
    }
    $("map-info").textContent = `${m.n_points} points (${m.x_m.length} drawn) · ${fmt(m.cell_m, 2)} m cells`;
  }
  const line = (pts, colour) => {
    if (pts.length < 2) return;
    ctx.strokeStyle = colour; ctx.lineWidth = 1.5; ctx.beginPath();
    pts.forEach((p, i) => (i ? ctx.lineTo(X(p[0]), Y(p[1])) : ctx.moveTo(X(p[0]), Y(p[1]))));
    ctx.stroke();
  };
  line(mapData.trajectory.telemetry, "rgba(255,255,255,0.8)");
  line(mapData.trajectory.odometry, "rgba(0,220,255,0.9)");

  ctx.font = "12px sans-serif";
  const best = Math.max(...mapData.sites.map((s) => s.score), 0);
  for (const s of mapData.sites) {
    const px = X(s.position_m[0]), py = Y(s.position_m[1]);
    ctx.strokeStyle = s.score === best ? "#ffd000" : "#ffffff"; ctx.lineWidth = 2;
    ctx.beginPath(); ctx.arc(px, py, 6, 0, 2 * Math.PI); ctx.stroke();
    ctx.fillStyle = "#ffffff"; ctx.fillText(s.score.toFixed(2), px + 8, py - 6);
  }
  if (mapData.target_m) {
    const px = X(mapData.target_m[0]), py = Y(mapData.target_m[1]);
    ctx.strokeStyle = "#ff3cac"; ctx.lineWidth = 3;
    ctx.beginPath(); ctx.arc(px, py, 11, 0, 2 * Math.PI); ctx.stroke();
    ctx.beginPath(); ctx.moveTo(px - 16, py); ctx.lineTo(px + 16, py); ctx.moveTo(px, py - 16); ctx.lineTo(px, py + 16); ctx.stroke();
    ctx.fillStyle = "#ff3cac"; ctx.fillText("target", px + 13, py + 14);
  }
  if (st) {  // vehicle: a triangle along its heading
    const px = X(st.position_m[0]), py = Y(st.position_m[1]), a = yawOf(st.quat_xyzw);
    const pt = (r, da) => [px + r * Math.cos(a + da), py - r * Math.sin(a + da)];
    ctx.fillStyle = "#58a6ff"; ctx.strokeStyle = "#000"; ctx.lineWidth = 1;
    ctx.beginPath(); ctx.moveTo(...pt(12, 0)); ctx.lineTo(...pt(8, 2.5)); ctx.lineTo(...pt(8, -2.5)); ctx.closePath();
    ctx.fill(); ctx.stroke();
  }
  // scale bar
  const nice = [1, 2, 5, 10, 20, 50, 100, 200, 500].find((v) => v * scale > 60) || 1000;
  ctx.strokeStyle = "#d8dee6"; ctx.lineWidth = 2; ctx.beginPath();
  ctx.moveTo(10, H - 12); ctx.lineTo(10 + nice * scale, H - 12); ctx.stroke();
  ctx.fillStyle = "#d8dee6"; ctx.fillText(`${nice} m`, 14, H - 18);
}

function buildLegend() {
  const box = $("legend");
  box.replaceChildren();
  for (const c of config.classes) {
    const s = el("span"); const i = el("i"); i.style.background = rgb(c.rgb);
    s.append(i, document.createTextNode(c.name)); box.appendChild(s);
  }
  const extra = [["#ffffff", "autopilot track"], ["#00dcff", "odometry"], ["#ffd000", "best site"], ["#ff3cac", "target"]];
  for (const [col, name] of extra) {
    const s = el("span"); const i = el("i"); i.style.background = col; s.append(i, document.createTextNode(name)); box.appendChild(s);
  }
}

// ---- live updates ----
function render(s) {
  state = s;
  lastEvent = Date.now();
  const link = $("link");
  link.textContent = "live"; link.className = "ok";
  renderHeader(s); renderPose(s); renderSites(s); renderHealth(s);
  updatePreview(s);
  maybeFetchMap(s);
}

function poll() {
  fetch("/api/state").then((r) => r.json()).then(render).catch(() => {
    const link = $("link"); link.textContent = "server unreachable"; link.className = "bad";
  });
}

async function start() {
  try { config = await (await fetch("/api/config")).json(); } catch (e) { /* keep defaults, retry below */ }
  $("vehicle").textContent = config.vehicle || "";
  buildButtons(); buildLegend(); drawMap();
  if (window.EventSource) {
    const es = new EventSource("/events");
    es.addEventListener("state", (ev) => render(JSON.parse(ev.data)));
    es.onerror = () => { const link = $("link"); link.textContent = "reconnecting"; link.className = "bad"; };
  }
  poll();
  setInterval(() => { if (Date.now() - lastEvent > 3000) poll(); }, 1000);  // fallback when SSE is silent
  setInterval(() => { if (state) maybeFetchMap(state); }, 1000);  // trajectory grows without a new map
}

start();
