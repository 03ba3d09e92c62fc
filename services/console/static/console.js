// BRIS operator console: renders the server's view model; pictures arrive as binary
// websocket messages. The page never shows anything as live on its own: the server says
// each stream's status, and if the server itself goes quiet the whole page is marked
// "connection lost".
"use strict";

const PANELS = ["fob", "mouthpiece"];
const SILENCE_MS = 1500; // no view for this long: the display is frozen, say so
const $ = (id) => document.getElementById(id);

let view = null;
let session = { mode: "live", operator: null, login_enabled: false, estop_open: true };
let lastViewAt = 0;
let socket = null;
let reconnectMs = 250;
const shown = { fob: null, mouthpiece: null };      // object URL on screen per panel
const badFrame = { fob: false, mouthpiece: false }; // the last picture did not decode
let sliderHeld = false;

function setText(id, text) {
  const el = $(id);
  if (el.textContent !== text) el.textContent = text;
}

function setAttr(el, name, value) {
  if (el.getAttribute(name) !== value) el.setAttribute(name, value);
}

// --- connection ---------------------------------------------------------------------------

function connect() {
  const scheme = location.protocol === "https:" ? "wss" : "ws";
  socket = new WebSocket(`${scheme}://${location.host}/ws`);
  socket.binaryType = "arraybuffer";
  socket.onopen = () => { reconnectMs = 250; };
  socket.onmessage = (event) => {
    if (typeof event.data === "string") {
      view = JSON.parse(event.data);
      if (!view.mode) return; // the server has not rendered yet
      lastViewAt = performance.now();
      render(view);
    } else {
      showPicture(event.data);
    }
  };
  socket.onclose = () => {
    socket = null;
    setTimeout(connect, reconnectMs);
    reconnectMs = Math.min(reconnectMs * 2, 4000);
  };
}

function watchdog() {
  const silent = performance.now() - lastViewAt > SILENCE_MS;
  document.body.classList.toggle("disconnected", silent);
  $("connection-lost").hidden = !silent || lastViewAt === 0;
  const conn = $("connection");
  if (silent) {
    conn.className = "badge bad";
    setText("connection", lastViewAt === 0 ? "connecting…" : "NO DATA FROM CONSOLE SERVER");
  } else {
    conn.className = "badge ok";
    setText("connection", "connected");
  }
}

function showPicture(buffer) {
  const header = new DataView(buffer, 0, 5);
  const panel = PANELS[header.getUint8(0)];
  if (!panel || !view) return;
  const ref = view[panel].image;
  const mime = ref ? ref.mime : "image/jpeg";
  const url = URL.createObjectURL(new Blob([buffer.slice(5)], { type: mime }));
  const img = $(`${panel}-img`);
  const previous = shown[panel];
  img.onload = () => { badFrame[panel] = false; };
  img.onerror = () => { badFrame[panel] = true; }; // a valid message, an undecodable picture
  shown[panel] = url;
  img.src = url;
  // The element keeps showing the decoded previous picture until the new one is ready;
  // its blob (loaded or still pending, then no longer wanted) can go at once.
  if (previous) URL.revokeObjectURL(previous);
}

// --- rendering ----------------------------------------------------------------------------

function streamMark(stream) {
  if (stream.status === "missing") return "NO SIGNAL";
  if (stream.status === "stale") return `STALE · ${stream.age_text}`;
  return "";
}

function renderCamera(panel, cam) {
  const el = $(`${panel}-panel`);
  setAttr(el, "data-status", cam.stream.status);
  const bad = cam.stream.bad_data || badFrame[panel];
  setAttr(el, "data-bad", String(bad));
  let mark = streamMark(cam.stream);
  if (bad) {
    const why = badFrame[panel] ? "UNDECODABLE FRAME" : `BAD DATA · ${cam.stream.rejected} rejected`;
    mark = mark ? `${mark} · ${why}` : why;
  }
  setText(`${panel}-stale`, mark);
  setText(`${panel}-age`, cam.stream.status === "missing" ? "" : `age ${cam.stream.age_text}`);
}

function renderArrow(v) {
  // Only over a live raw frame: the server leaves it out on an overlay (perception drew
  // its own) and whenever the frame or the assessment is not live.
  const svg = $("fob-arrow");
  const arrow = v.fob.arrow;
  const ref = v.fob.image;
  if (ref) setAttr(svg, "viewBox", `0 0 ${ref.width_px} ${ref.height_px}`);
  if (!arrow) {
    svg.classList.add("hidden");
    return;
  }
  svg.classList.remove("hidden");
  // Strokes in proportion to the frame, so a 256 px and a 1280 px camera look alike.
  const unit = ref ? Math.max(ref.width_px, ref.height_px) / 160 : 4;
  const line = $("fob-arrow-line");
  line.setAttribute("stroke-width", (1.2 * unit).toFixed(2));
  $("fob-centre").setAttribute("r", (2.5 * unit).toFixed(2));
  $("fob-centre").setAttribute("stroke-width", (0.6 * unit).toFixed(2));
  const [x1, y1] = arrow.from_px;
  const [x2, y2] = arrow.to_px;
  line.setAttribute("x1", x1); line.setAttribute("y1", y1);
  line.setAttribute("x2", x2); line.setAttribute("y2", y2);
  const c = $("fob-centre");
  c.setAttribute("cx", x1); c.setAttribute("cy", y1);
}

function renderGuidance(g) {
  const panel = $("guidance-panel");
  setAttr(panel, "data-status", g.stream.status);
  const banner = $("zone-banner");
  setAttr(banner, "data-zone", g.zone);
  setAttr(banner, "data-status", g.stream.status);
  const mark = streamMark(g.stream);
  setText("zone-banner", mark ? `${g.zone_label} · GUIDANCE ${mark}` : g.zone_label);
  setText("distance", g.distance_text);
  const cue = $("cue");
  setAttr(cue, "data-cue", g.stream.status === "live" ? g.cue : "none");
  setText("cue", g.stream.status === "live" ? g.cue_label : `${g.cue_label} (${mark})`);
  const bits = [];
  if (g.confidence !== null) bits.push(`confidence ${(g.confidence * 100).toFixed(0)} %`);
  if (g.carina_detected) bits.push("carina in view");
  if (g.backend) bits.push(g.backend);
  if (g.stream.bad_data) bits.push(`BAD DATA: ${g.stream.rejected} rejected`);
  setText("guidance-detail", bits.join(" · "));
  setText("guidance-age", g.stream.status === "missing" ? "no assessment" : `age ${g.stream.age_text}`);
}

function renderPhase(p, canAct) {
  setAttr($("phase-panel"), "data-status", p.stream.status);
  const mark = streamMark(p.stream);
  setText("phase-label", mark ? `${p.label} (${mark})` : p.label);
  setText("phase-reason", p.reason);
  setText("phase-age", p.stream.status === "missing" ? "" : `age ${p.stream.age_text}`);
  const box = $("phase-next");
  const live = p.stream.status === "live";
  const key = JSON.stringify([p.allowed_next, canAct && live]);
  if (box.dataset.key === key) return;
  box.dataset.key = key;
  box.replaceChildren();
  if (!p.allowed_next.length) {
    box.textContent = "—";
    return;
  }
  for (const choice of p.allowed_next) {
    if (canAct && live) {
      const b = document.createElement("button");
      b.type = "button";
      b.textContent = `Confirm: ${choice.label}`;
      b.dataset.phase = choice.phase;
      if (choice.phase === "aborted") b.className = "danger";
      b.addEventListener("click", () => confirmPhase(choice.phase, choice.label));
      box.appendChild(b);
    } else {
      const s = document.createElement("span");
      s.className = "option";
      s.textContent = choice.label;
      s.dataset.phase = choice.phase;
      box.appendChild(s);
    }
  }
}

function renderSafety(s, e, v) {
  const badge = $("safety-level");
  setAttr(badge, "data-status", s.stream.status);
  if (s.stream.status !== "live") {
    badge.className = "badge warn";
    setText("safety-level", `safety: ${s.level || "unknown"} (${streamMark(s.stream)})`);
  } else {
    badge.className = `badge ${s.level === "armed" ? "ok" : "bad"}`;
    setText("safety-level", `safety: ${s.level}`);
  }
  const notes = [];
  if (s.missing_services.length) notes.push(`missing: ${s.missing_services.join(", ")}`);
  if (s.stale_streams.length) notes.push(`stale: ${s.stale_streams.join(", ")}`);
  notes.push(...s.reasons);
  setText("safety-detail", notes.join(" · "));

  const state = $("estop-state");
  setAttr(state, "data-state", e.state);
  setText("estop-state", e.text);
  setText("estop-last", e.last_seen ? `last on the bus: ${e.last_seen}` : "");
  const live = v.mode === "live" && v.actions_enabled;
  const button = $("estop-button");
  button.disabled = !live || (!session.estop_open && !session.operator);
  if (!live) button.title = "replay: no actuators";
  $("estop-reset").hidden = !(live && session.operator && (e.state === "latched" || e.state === "unconfirmed"));
}

function scalePlot(svg, points, tip) {
  const line = svg.querySelector("polyline");
  const dot = svg.querySelector("circle");
  if (!points.length) {
    line.setAttribute("points", "");
    dot.setAttribute("cx", -10);
    return;
  }
  const W = 200, H = 120, pad = 8;
  let [u0, u1, v0, v1] = [Infinity, -Infinity, Infinity, -Infinity];
  for (const [u, w] of points) {
    u0 = Math.min(u0, u); u1 = Math.max(u1, u); v0 = Math.min(v0, w); v1 = Math.max(v1, w);
  }
  // Equal scale on both axes, so a bend looks like the bend it is.
  const span = Math.max(u1 - u0, (v1 - v0) * (W / H), 1e-3);
  const k = (W - 2 * pad) / span;
  const uc = (u0 + u1) / 2, vc = (v0 + v1) / 2;
  const xy = ([u, w]) => [W / 2 + (u - uc) * k, H / 2 - (w - vc) * k];
  line.setAttribute("points", points.map((p) => xy(p).map((n) => n.toFixed(1)).join(",")).join(" "));
  const [tx, ty] = xy(points[points.length - 1]);
  dot.setAttribute("cx", tx.toFixed(1)); dot.setAttribute("cy", ty.toFixed(1));
}

function renderBackbone(b) {
  setAttr($("backbone-panel"), "data-status", b.stream.status);
  scalePlot($("backbone-side"), b.side_mm);
  scalePlot($("backbone-top"), b.top_mm);
  const mark = streamMark(b.stream);
  const tip = b.tip_mm ? `tip [${b.tip_mm.map((n) => n.toFixed(1)).join(", ")}] mm` : "";
  setText("backbone-tip", mark ? `${tip} ${mark}` : tip);
  setText("backbone-age", b.stream.status === "missing" ? "" : `age ${b.stream.age_text}`);
}

function rows(tbody, items, cells, cls) {
  const key = JSON.stringify(items);
  if (tbody.dataset.key === key) return;
  tbody.dataset.key = key;
  tbody.replaceChildren();
  for (const item of items) {
    const tr = document.createElement("tr");
    tr.className = cls(item);
    for (const text of cells(item)) {
      const td = document.createElement("td");
      td.textContent = text;
      tr.appendChild(td);
    }
    tbody.appendChild(tr);
  }
}

function renderTables(v) {
  rows($("faults").tBodies[0], v.faults,
    (f) => [f.severity, f.component, f.code, f.message, f.active ? f.age_text : `cleared · ${f.age_text}`],
    (f) => (f.active ? `sev-${f.severity}` : "cleared"));
  rows($("services").tBodies[0], v.services,
    (s) => [s.name, s.alive === null ? "?" : s.alive ? "yes" : "GONE", s.state || "—",
      s.loop_rate_hz === null ? "—" : `${s.loop_rate_hz} Hz`, String(s.dropped),
      String(s.rejected), s.age_text],
    (s) => (s.alive === false ? "svc-gone" : `svc-${s.status}`));
}

function renderTimeline(t) {
  const bar = $("timeline");
  bar.hidden = !t;
  if (!t) return;
  setText("replay-time", `${t.t_text} / ${t.duration_s.toFixed(1)} s`);
  setText("replay-play", t.playing ? "❚❚" : "▶");
  setText("replay-file", t.file);
  if (!sliderHeld && t.duration_s > 0) {
    $("replay-slider").value = String(Math.round((t.t_s / t.duration_s) * 1000));
  }
}

function render(v) {
  const badge = $("mode-badge");
  badge.className = `badge ${v.mode === "live" ? "ok" : "warn"}`;
  setText("mode-badge", v.mode === "live" ? "LIVE" : "REPLAY");
  renderCamera("fob", v.fob);
  setText("fob-source", v.fob.source === "overlay" ? "overlay" : v.fob.source === "raw" ? "raw" : "none");
  renderArrow(v);
  renderGuidance(v.guidance);
  renderCamera("mouthpiece", v.mouthpiece);
  renderPhase(v.phase, Boolean(session.operator) && v.actions_enabled);
  renderSafety(v.safety, v.estop, v);
  renderBackbone(v.backbone);
  renderTables(v);
  renderTimeline(v.timeline);
}

// --- actions ------------------------------------------------------------------------------

async function post(path, body) {
  const response = await fetch(path, {
    method: "POST",
    headers: { "Content-Type": "application/json" },
    body: JSON.stringify(body || {}),
    credentials: "same-origin",
  });
  let data = {};
  try { data = await response.json(); } catch (e) { /* not JSON */ }
  if (!response.ok) throw new Error(data.error || `HTTP ${response.status}`);
  return data;
}

async function pressEstop() {
  setText("estop-message", "sending…");
  try {
    await post("/api/estop");
    setText("estop-message", "e-stop sent");
  } catch (err) {
    setText("estop-message", `E-STOP NOT SENT (${err.message}): USE THE PHYSICAL E-STOP`);
  }
}

async function resetEstop() {
  if (!confirm("Reset the e-stop? The actuators may move again on new commands.")) return;
  try {
    await post("/api/estop/reset");
    setText("estop-message", "reset requested");
  } catch (err) {
    setText("estop-message", `reset refused: ${err.message}`);
  }
}

async function confirmPhase(phase, label) {
  if (phase === "aborted" && !confirm("Abort the procedure?")) return;
  try {
    await post("/api/phase", { target: phase });
    setText("phase-message", `requested: ${label}`);
  } catch (err) {
    setText("phase-message", `refused: ${err.message}`);
  }
}

async function refreshSession() {
  try {
    const response = await fetch("/api/session", { credentials: "same-origin" });
    session = await response.json();
  } catch (e) {
    return;
  }
  $("login-form").hidden = Boolean(session.operator) || !session.login_enabled;
  $("logout").hidden = !session.operator;
  setText("operator-name", session.operator ? `operator: ${session.operator}` :
    session.mode === "live" ? "viewer (read-only)" : "");
  $("phase-next").dataset.key = ""; // redraw the buttons for the new rights
  if (view) render(view);
}

async function login(event) {
  event.preventDefault();
  try {
    await post("/api/login", {
      operator: $("login-operator").value,
      password: $("login-password").value,
    });
    $("login-password").value = "";
    setText("session-message", "");
  } catch (err) {
    setText("session-message", err.message);
  }
  refreshSession();
}

async function logout() {
  try { await post("/api/logout"); } catch (e) { /* the cookie is gone either way */ }
  refreshSession();
}

function replay(body) {
  post("/api/replay", body).catch((err) => setText("replay-file", err.message));
}

function start() {
  $("estop-button").addEventListener("click", pressEstop);
  $("estop-reset").addEventListener("click", resetEstop);
  $("login-form").addEventListener("submit", login);
  $("logout").addEventListener("click", logout);
  $("replay-play").addEventListener("click", () => {
    replay({ action: view && view.timeline && view.timeline.playing ? "pause" : "play" });
  });
  const slider = $("replay-slider");
  slider.addEventListener("pointerdown", () => { sliderHeld = true; });
  slider.addEventListener("pointerup", () => { sliderHeld = false; });
  slider.addEventListener("input", () => {
    if (view && view.timeline) {
      replay({ action: "seek", t_s: (Number(slider.value) / 1000) * view.timeline.duration_s });
    }
  });
  $("replay-rate").addEventListener("change", (e) => replay({ action: "rate", rate: Number(e.target.value) }));
  refreshSession();
  connect();
  setInterval(watchdog, 250);
}

start();
