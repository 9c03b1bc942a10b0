// drs-scan console page: plain JS + canvas, served by the console itself (no CDN).
// Sockets: /ws/control (JSON commands and replies, the state at 10 Hz) and /ws/video/<camera>
// (binary packets: 4-byte header length, JSON header, JPEG; one text ack per drawn frame).
"use strict";

const SERVICES = ["robot_io", "perception", "servo", "spectro", "recorder", "console"];
const $ = (id) => document.getElementById(id);
const wsUrl = (path) => (location.protocol === "https:" ? "wss://" : "ws://") + location.host + path;

const C = {
  state: null,          // the last state pushed by the console
  control: null,        // the control WebSocket
  nextId: 1,
  pending: new Map(),   // command id -> resolve
  drawn: null,          // {start: [u, v], end: [u, v]} drawn but not sent
  dragging: null,
  sentLine: "",         // the line id this page sent last
  overlay: {},          // features with the newest scene frame
  stats: {},            // per camera: frames, fps, delays (ms), last draw time
  messages: [],
};
window.drsConsole = C;   // for tests and the curious

// ------------------------------------------------------------------ commands

function send(cmd) {
  // Resolves with the console's reply. Over the control socket when it is open, else over HTTP
  // (so the e-stop works while the socket reconnects).
  const id = C.nextId++;
  const body = Object.assign({id: id}, cmd);
  if (C.control && C.control.readyState === WebSocket.OPEN) {
    return new Promise((resolve) => {
      C.pending.set(id, resolve);
      C.control.send(JSON.stringify(body));
    });
  }
  return fetch("/api/command", {method: "POST", headers: {"Content-Type": "application/json"},
                                body: JSON.stringify(body), credentials: "same-origin"})
    .then((r) => r.json()).catch((e) => ({ok: false, error: "console unreachable: " + e}));
}

function say(text, cls) {
  const el = $("message");
  el.textContent = text;
  el.className = "message " + (cls || "");
  C.messages.push({text: text, cls: cls || "", t: Date.now()});
}

function estop() {
  const b = $("estop");
  b.classList.add("flash");
  setTimeout(() => b.classList.remove("flash"), 300);
  send({type: "estop", reason: "operator (console)"}).then((r) => {
    if (r.ok) say("E-STOP engaged", "error"); else say("E-STOP FAILED: " + r.error, "error");
  });
}

function startScan() {
  if (!C.drawn) return;
  const common = {speed_mm_s: parseFloat($("speed").value), tissue: $("tissue").value};
  const cmd = C.drawn.polygon
    ? Object.assign({type: "area", polygon: C.drawn.polygon, spacing_mm: parseFloat($("spacing").value)}, common)
    : Object.assign({type: "line", start: C.drawn.start, end: C.drawn.end}, common);
  C.noticesAtSend = C.state && C.state.notice ? C.state.notice.n : 0;
  send(cmd).then((r) => {
    if (r.ok) { C.sentLine = r.line_id; say((cmd.type === "area" ? "area " : "line ") + r.line_id + " sent; waiting for servo", "ok");
                C.drawn = null; updateDrawn(); }
    else say("refused by the console: " + r.error, "refused");
  });
}

function abortScan() {
  send({type: "abort"}).then((r) => say(r.ok ? "abort sent" : "abort failed: " + r.error, r.ok ? "ok" : "error"));
}

function askRelease() {
  send({type: "release_request"}).then((r) => {
    if (!r.ok) { say("release: " + r.error, "error"); return; }
    const dlg = $("release-dialog");
    dlg.dataset.nonce = r.nonce;
    $("release-check").checked = false;
    $("release-confirm").disabled = true;
    $("release-msg").textContent = "Confirm within " + Math.round(r.confirm_s) + " s.";
    dlg.show();  // not modal: a modal dialog would make the e-stop button inert while it is open
  });
}

function confirmRelease() {
  const dlg = $("release-dialog");
  send({type: "release_confirm", nonce: dlg.dataset.nonce}).then((r) => {
    if (r.ok) { dlg.close(); say("e-stop released", "ok"); }
    else $("release-msg").textContent = r.error;
  });
}

// ------------------------------------------------------------------ control socket and state

function connectControl() {
  const ws = new WebSocket(wsUrl("/ws/control"));
  C.control = ws;
  ws.onopen = () => { $("conn").textContent = "control: connected"; $("conn").className = "chip ok"; };
  ws.onclose = () => {
    $("conn").textContent = "control: reconnecting"; $("conn").className = "chip bad";
    for (const resolve of C.pending.values()) resolve({ok: false, error: "connection lost"});
    C.pending.clear();
    setTimeout(connectControl, 500);
  };
  ws.onmessage = (ev) => {
    const msg = JSON.parse(ev.data);
    if (msg.type === "state") { C.state = msg; render(msg); }
    else if (msg.type === "reply" && C.pending.has(msg.id)) { C.pending.get(msg.id)(msg); C.pending.delete(msg.id); }
  };
}

function render(s) {
  const st = s.servo || {};
  const stage = st.stage || "–";
  $("stage").textContent = stage;
  $("stage").className = "chip stage-" + stage;
  const progress = Math.max(0, Math.min(1, st.progress || 0));
  $("progress-bar").style.width = (100 * progress).toFixed(1) + "%";
  $("progress-text").textContent = (100 * progress).toFixed(0) + " %";
  $("line-id").textContent = (st.line_id ? "line " + st.line_id : "") +
    (st.rows ? ` · row ${st.row + 1} of ${st.rows} · area ${(100 * (st.area_done || 0)).toFixed(0)} % done` : "");
  $("reason").textContent = st.reason ? "servo: " + st.reason : "";
  const rb = s.robot;
  $("robot-mode").textContent = rb ? rb.mode + (rb.faults.length ? " (" + rb.faults.join(", ") + ")" : "") : "no robot";
  $("robot-mode").className = "chip " + (rb ? (rb.estop ? "bad" : "ok") : "off");
  const latched = !!(rb && rb.estop);
  $("estop-state").textContent = latched ? "E-STOP LATCHED" : "e-stop clear";
  $("estop-state").className = "chip " + (latched ? "estop-on" : "estop-off");
  $("release").hidden = !latched;
  const alive = new Set(s.alive);
  $("alive").innerHTML = "";
  for (const name of SERVICES.concat(s.alive.filter((n) => !SERVICES.includes(n)))) {
    const el = document.createElement("span");
    el.className = "chip " + (alive.has(name) ? "ok" : "off");
    el.textContent = name;
    el.dataset.service = name;
    $("alive").appendChild(el);
  }
  renderTissues(s.tissues);
  renderLineOutcome(s);
  renderCommands(s.commands);
  plotSpectrum(s.spectrum);
  plotIntensity(s.intensity);
  if (!C.stats.wrist || !C.stats.wrist.frames) drawWristPlaceholder();
}

function renderTissues(tissues) {
  const sel = $("tissue");
  if (sel.options.length === tissues.length) return;
  sel.innerHTML = "";
  for (const t of tissues) {
    const o = document.createElement("option");
    o.value = t; o.textContent = t || "(the robot's sample)";
    sel.appendChild(o);
  }
}

function renderLineOutcome(s) {
  if (!C.sentLine) return;
  const rec = (s.lines || []).find((l) => l.line_id === C.sentLine);
  if (!rec) return;
  const notice = s.notice || {n: 0};
  if (rec.state === "sent" && notice.n > (C.noticesAtSend || 0)) say("servo: " + notice.text, "refused");
  else if (rec.state === "refused") say((rec.polygon ? "area " : "line ") + rec.line_id + " refused by servo: " + rec.reason, "refused");
  else if (rec.state === "done") say("line " + rec.line_id + " done", "ok");
  else if (rec.state === "aborted") say("line " + rec.line_id + " aborted: " + rec.reason, "error");
  else if (rec.state !== "sent") say("line " + rec.line_id + ": " + rec.state + " " +
                                     (100 * rec.progress).toFixed(0) + " %", "ok");
}

function renderCommands(cmds) {
  const ol = $("commands");
  const html = (cmds || []).slice().reverse().map((c) => {
    const li = document.createElement("li");
    li.textContent = `${c.command} from ${c.origin}: ${c.ok ? "ok" : "refused"} ${c.detail}`;
    return li.outerHTML;
  }).join("");
  if (ol.innerHTML !== html) ol.innerHTML = html;
}

// ------------------------------------------------------------------ plots

function plot(canvas, xs, ys, color, xlabel) {
  const g = canvas.getContext("2d");
  const w = canvas.width, h = canvas.height, m = 28;
  g.clearRect(0, 0, w, h);
  g.strokeStyle = "#3a3f47"; g.strokeRect(m, 4, w - m - 4, h - m);
  const pts = xs.map((x, i) => [x, ys[i]]).filter((p) => p[1] !== null && isFinite(p[1]));
  g.fillStyle = "#9aa3ad"; g.font = "10px sans-serif";
  g.fillText(xlabel, w / 2 - 30, h - 4);
  if (pts.length < 2) return;
  const x0 = Math.min(...pts.map((p) => p[0])), x1 = Math.max(...pts.map((p) => p[0]));
  let y0 = Math.min(...pts.map((p) => p[1])), y1 = Math.max(...pts.map((p) => p[1]));
  if (y1 - y0 < 1e-9) { y0 -= 0.5; y1 += 0.5; }
  const X = (x) => m + (x - x0) / Math.max(x1 - x0, 1e-9) * (w - m - 6);
  const Y = (y) => 4 + (1 - (y - y0) / (y1 - y0)) * (h - m - 2);
  g.fillText(y1.toPrecision(3), 0, 12); g.fillText(y0.toPrecision(3), 0, h - m);
  g.fillText(x0.toFixed(0), m, h - m + 12); g.fillText(x1.toFixed(0), w - 30, h - m + 12);
  g.strokeStyle = color; g.lineWidth = 1.5; g.beginPath();
  pts.forEach((p, i) => (i ? g.lineTo(X(p[0]), Y(p[1])) : g.moveTo(X(p[0]), Y(p[1]))));
  g.stroke();
}

function plotSpectrum(sp) {
  if (!sp) { $("spectrum-info").textContent = "(none yet)"; return; }
  $("spectrum-info").textContent = `μ_i ${sp.intensity.toFixed(3)} · ${sp.stage} · ${sp.line_id || ""}` +
    (sp.saturated ? " · SATURATED" : "");
  plot($("spectrum"), sp.wavelength_nm, sp.mu_drs, "#3fa7ff", "wavelength (nm)");
}

function plotIntensity(rows) {
  const t = rows.map((r) => r[0]), y = rows.map((r) => r[1]);
  plot($("intensity"), t, y, "#d2a8ff", "robot time (s)");
}

// ------------------------------------------------------------------ video

function connectVideo(camera, canvas) {
  const stats = C.stats[camera] = {frames: 0, fps: 0, delays: [], ages: [], log: [], draws: [], lastDraw: 0, header: null};
  let latest = null, scheduled = false;
  const ws = new WebSocket(wsUrl("/ws/video/" + camera));
  ws.binaryType = "arraybuffer";
  ws.onmessage = async (ev) => {
    const buf = ev.data;
    const n = new DataView(buf).getUint32(0);
    const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 4, n)));
    let bitmap;
    try { bitmap = await createImageBitmap(new Blob([new Uint8Array(buf, 4 + n)], {type: "image/jpeg"})); }
    catch (e) { ws.send("ack"); return; }
    if (latest) latest.bitmap.close();
    latest = {header: header, bitmap: bitmap};
    if (!scheduled) { scheduled = true; requestAnimationFrame(draw); }
  };
  function draw() {
    scheduled = false;
    if (!latest) return;
    const {header, bitmap} = latest;
    latest = null;
    const g = canvas.getContext("2d");
    g.drawImage(bitmap, 0, 0, canvas.width, canvas.height);
    bitmap.close();
    if (camera === "scene") { C.overlay = header.overlay || {}; drawOverlay(g, header); }
    const now = Date.now();
    stats.frames += 1; stats.header = header; stats.lastDraw = now;
    stats.delays.push(now - header.rx_ms); if (stats.delays.length > 300) stats.delays.shift();
    stats.log.push([header.seq, header.stamp_ns, now]); if (stats.log.length > 600) stats.log.shift();
    if (header.age_ms !== null) { stats.ages.push(header.age_ms); if (stats.ages.length > 300) stats.ages.shift(); }
    stats.draws.push(performance.now()); while (stats.draws.length > 2 && stats.draws[0] < performance.now() - 2000) stats.draws.shift();
    if (stats.draws.length > 1) stats.fps = 1000 * (stats.draws.length - 1) / (stats.draws[stats.draws.length - 1] - stats.draws[0]);
    ws.send("ack");
  }
  ws.onclose = () => setTimeout(() => connectVideo(camera, canvas), 1000);
}

function px(canvas, header) {
  const w = header ? header.width : 640, h = header ? header.height : 480;
  return [canvas.width / w, canvas.height / h];
}

function drawOverlay(g, header) {
  const [sx, sy] = px(g.canvas, header);
  const s = C.state;
  if (s && s.planned) {
    const p = s.planned;
    g.save();
    g.strokeStyle = p.state === "refused" ? "#ff5050" : (p.state === "done" ? "#7ee787" : "#33e0ff");
    g.lineWidth = 2;
    if (p.state === "refused") g.setLineDash([6, 4]);
    if (p.polygon) polyline(g, p.polygon, sx, sy, true);
    else line(g, p.start[0] * sx, p.start[1] * sy, p.end[0] * sx, p.end[1] * sy);
    g.restore();
  }
  if (s && s.spots && s.spots.length) drawSpots(g, s.spots, sx, sy);
  if (s && s.track && s.track.length > 1) {
    g.strokeStyle = "#ff4fd8"; g.lineWidth = 2; g.beginPath();
    s.track.forEach((q, i) => (i ? g.lineTo(q[0] * sx, q[1] * sy) : g.moveTo(q[0] * sx, q[1] * sy)));
    g.stroke();
  }
  const o = header.overlay || {};
  if (o.tip) {
    g.strokeStyle = o.tip_valid ? "#ff3030" : "#888"; g.lineWidth = 2;
    const [u, v] = [o.tip[0] * sx, o.tip[1] * sy];
    line(g, u - 7, v - 7, u + 7, v + 7); line(g, u - 7, v + 7, u + 7, v - 7);
  }
  if (o.light) {
    g.strokeStyle = o.light_valid ? "#30ff60" : "#888"; g.lineWidth = 2; g.beginPath();
    g.arc(o.light[0] * sx, o.light[1] * sy, 8, 0, 2 * Math.PI); g.stroke();
  }
  const d = C.dragging || C.drawn || C.region;
  if (d) {
    g.save(); g.strokeStyle = "#ffd200"; g.lineWidth = 2; g.setLineDash([8, 5]);
    if (d.polygon) polyline(g, d.polygon, sx, sy, d !== C.region);
    else line(g, d.start[0] * sx, d.start[1] * sy, d.end[0] * sx, d.end[1] * sy);
    g.restore();
  }
}

function line(g, x0, y0, x1, y1) { g.beginPath(); g.moveTo(x0, y0); g.lineTo(x1, y1); g.stroke(); }

function polyline(g, pts, sx, sy, closed) {
  g.beginPath();
  pts.forEach((q, i) => (i ? g.lineTo(q[0] * sx, q[1] * sy) : g.moveTo(q[0] * sx, q[1] * sy)));
  if (closed) g.closePath();
  g.stroke();
}

function drawSpots(g, spots, sx, sy) {
  // the map filling in: each spectrum's intensity at the light centre, blue (low) to yellow (high)
  const vals = spots.map((p) => p[2]);
  const lo = Math.min(...vals), hi = Math.max(...vals), span = Math.max(hi - lo, 1e-9);
  for (const [u, v, y] of spots) {
    const t = (y - lo) / span;
    g.fillStyle = `hsl(${Math.round(240 - 180 * t)}, 90%, ${Math.round(45 + 15 * t)}%)`;
    g.beginPath(); g.arc(u * sx, v * sy, 3, 0, 2 * Math.PI); g.fill();
  }
}

function drawWristPlaceholder() {
  const g = $("wrist").getContext("2d");
  g.fillStyle = "#000"; g.fillRect(0, 0, 320, 240);
  g.fillStyle = "#9aa3ad"; g.fillText("wrist camera: no frames yet", 90, 120);
}

function watchStalls() {
  const st = C.stats.scene;
  $("scene-stalled").hidden = !(st && st.frames && Date.now() - st.lastDraw > 1000);
  const d = st && st.delays.length ? st.delays.slice().sort((a, b) => a - b)[Math.floor(st.delays.length / 2)] : null;
  $("video-stats").textContent = st ? `scene ${st.fps.toFixed(1)} fps` + (d !== null ? `, delay ${d.toFixed(0)} ms` : "") : "";
}

// ------------------------------------------------------------------ drawing the line

function imagePoint(ev) {
  const canvas = $("scene"), r = canvas.getBoundingClientRect();
  const header = C.stats.scene && C.stats.scene.header;
  const [sx, sy] = px(canvas, header);
  const u = (ev.clientX - r.left) * (canvas.width / r.width) / sx;
  const v = (ev.clientY - r.top) * (canvas.height / r.height) / sy;
  return [Math.round(u * 10) / 10, Math.round(v * 10) / 10];
}

function mode() { return document.querySelector("input[name=mode]:checked").value; }

function updateDrawn() {
  const d = C.drawn;
  $("start").disabled = !d;
  $("drawn").textContent = d ? (d.polygon ? `region of ${d.polygon.length} vertices` : `line (${d.start}) → (${d.end}) px`)
    : (C.region ? `region: ${C.region.polygon.length} vertices (click the first vertex or double-click to close)`
                : (mode() === "region" ? "click the region's vertices" : "no line drawn"));
}

function closeRegion() {
  const r = C.region;
  if (!r) return;
  const pts = [];
  for (const p of r.polygon) {  // a double click leaves repeated vertices: drop them
    const q = pts[pts.length - 1];
    if (!q || Math.hypot(p[0] - q[0], p[1] - q[1]) > 3) pts.push(p);
  }
  if (pts.length >= 3) { C.drawn = {polygon: pts}; C.region = null; }
  updateDrawn();
}

function regionClick(p) {
  const r = C.region || (C.region = {polygon: []});
  const first = r.polygon[0];
  if (first && r.polygon.length >= 3 && Math.hypot(p[0] - first[0], p[1] - first[1]) < 8) { closeRegion(); return; }
  r.polygon.push(p);
  updateDrawn();
}

function setupDrawing() {
  const canvas = $("scene");
  canvas.addEventListener("mousedown", (ev) => {
    const p = imagePoint(ev);
    ev.preventDefault();
    if (mode() === "region") { C.drawn = null; regionClick(p); return; }
    C.dragging = {start: p, end: p};
  });
  canvas.addEventListener("dblclick", (ev) => { if (mode() === "region") { ev.preventDefault(); closeRegion(); } });
  for (const radio of document.querySelectorAll("input[name=mode]")) {
    radio.addEventListener("change", () => {
      C.drawn = null; C.region = null; C.dragging = null;
      $("spacing").disabled = mode() !== "region";
      updateDrawn();
    });
  }
  canvas.addEventListener("mousemove", (ev) => { if (C.dragging) C.dragging.end = imagePoint(ev); });
  window.addEventListener("mouseup", (ev) => {
    if (!C.dragging) return;
    C.dragging.end = imagePoint(ev);
    C.drawn = C.dragging; C.dragging = null;
    updateDrawn();
  });
}

// ------------------------------------------------------------------ reports

function loadReports() {
  fetch("/api/reports", {credentials: "same-origin"}).then((r) => r.json()).then((rows) => {
    const ul = $("reports");
    ul.innerHTML = "";
    if (!rows.length) { ul.innerHTML = "<li class=muted>none yet</li>"; return; }
    for (const r of rows) {
      const li = document.createElement("li"), a = document.createElement("a");
      a.href = "/reports/" + r.path; a.target = "_blank"; a.textContent = r.title;
      li.appendChild(a);
      li.appendChild(document.createTextNode(" " + new Date(r.mtime * 1000).toLocaleString()));
      ul.appendChild(li);
    }
  }).catch(() => {});
}

// ------------------------------------------------------------------ start

function init() {
  $("estop").addEventListener("click", estop);
  // the space bar is the e-stop wherever the focus is (it must never "click" a focused button)
  window.addEventListener("keydown", (ev) => {
    if (ev.code === "Space" || ev.key === " ") { ev.preventDefault(); if (!ev.repeat) estop(); }
  }, true);
  window.addEventListener("keyup", (ev) => { if (ev.code === "Space" || ev.key === " ") ev.preventDefault(); }, true);
  $("start").addEventListener("click", startScan);
  $("abort").addEventListener("click", abortScan);
  $("clear").addEventListener("click", () => { C.drawn = null; C.region = null; updateDrawn(); });
  $("release").addEventListener("click", askRelease);
  $("release-check").addEventListener("change", (ev) => { $("release-confirm").disabled = !ev.target.checked; });
  $("release-confirm").addEventListener("click", confirmRelease);
  $("release-cancel").addEventListener("click", () => $("release-dialog").close());
  setupDrawing();
  connectControl();
  connectVideo("scene", $("scene"));
  connectVideo("wrist", $("wrist"));
  loadReports();
  setInterval(loadReports, 15000);
  setInterval(watchStalls, 250);
}

init();
