// The dashboard page: one WebSocket to the server that served it. Text messages are the state (JSON), binary
// messages camera images (a 4-byte big-endian length, JSON metadata, the JPEG). Everything is drawn here; the
// page loads nothing from anywhere else.
"use strict";

// MediaPipe's hand skeleton: which of the 21 landmarks are joined
const BONES = [[0, 1], [1, 2], [2, 3], [3, 4], [0, 5], [5, 6], [6, 7], [7, 8], [5, 9], [9, 10], [10, 11], [11, 12],
  [9, 13], [13, 14], [14, 15], [15, 16], [13, 17], [0, 17], [17, 18], [18, 19], [19, 20]];
const AXIS_COLOURS = ["#ff5a4e", "#3ddc84", "#4c9aff"]; // the palm's X, Y, Z
const STALE_MS = 3000; // no state for this long: the dashboard or the link is gone
const LAND_CONFIRM_MS = 6000;
const GAUGES = [["vx", "forward", 3, "m/s"], ["vy", "right", 3, "m/s"], ["vz", "down", 2, "m/s"],
  ["yaw_rate", "yaw rate", 1.5, "rad/s"]];

const $ = (id) => document.getElementById(id);
let ws = null;
let state = null;
let lastStateAt = 0;
let image = null; // the latest camera image, an ImageBitmap
let imageMeta = null;
let trajectory = [];
let track = null; // the race track's gates, sent with the first state only
let drawPending = false;
let cameraDirty = true, trajectoryDirty = true; // a canvas is redrawn only when what it shows changed
let drawnHand = null, drawnPosition = null;
const listKeys = new Map(); // what each list shows now: rebuilt only when that changes
let reply = null; // the server's immediate answer to the last button press

function text(id, value) {
  const el = $(id);
  const t = value === null || value === undefined || value === "" ? "—" : String(value);
  if (el.textContent !== t) el.textContent = t;
  return el;
}

// Unchanged text and classes are left alone: writing them again would cost the page a layout for nothing.
function setText(el, t) {
  if (el.textContent !== t) el.textContent = t;
}

function setClass(el, c) {
  if (el.className !== c) el.className = c;
}

function fmt(v, digits, unit) {
  if (v === null || v === undefined) return "—";
  return v.toFixed(digits) + (unit ? " " + unit : "");
}

function connect() {
  const scheme = location.protocol === "https:" ? "wss:" : "ws:";
  ws = new WebSocket(`${scheme}//${location.host}/ws`);
  ws.binaryType = "arraybuffer";
  setConn("connecting");
  ws.onopen = () => setConn("live");
  ws.onclose = () => { setConn("closed"); setTimeout(connect, 1000); };
  ws.onmessage = (ev) => {
    if (typeof ev.data === "string") {
      const msg = JSON.parse(ev.data);
      if (msg.type === "state") onState(msg);
      else if (msg.type === "reply") { reply = msg; renderConsole(); }
    } else {
      onImage(ev.data);
    }
  };
}

function setConn(what) {
  const el = $("conn");
  el.className = "conn " + what;
  el.textContent = what;
}

function send(obj) {
  if (ws && ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify(obj));
}

async function onImage(buf) {
  const view = new DataView(buf);
  const n = view.getUint32(0);
  const meta = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 4, n)));
  try {
    const bitmap = await createImageBitmap(new Blob([new Uint8Array(buf, 4 + n)], { type: "image/jpeg" }));
    if (image) image.close();
    image = bitmap;
    imageMeta = meta;
    cameraDirty = true;
    scheduleDraw();
  } finally {
    send({ type: "ack", id: meta.id }); // the next image may come
  }
}

function onState(s) {
  state = s;
  lastStateAt = performance.now();
  if ("track" in s) { track = s.track; trajectoryDirty = true; }
  if (s.trajectory.reset) { trajectory = []; trajectoryDirty = true; }
  for (const p of s.trajectory.points) trajectory.push(p);
  if (s.trajectory.points.length) trajectoryDirty = true;
  const position = s.vehicle && s.vehicle.position_ned ? s.vehicle.position_ned.join(",") : null;
  if (position !== drawnPosition) { drawnPosition = position; trajectoryDirty = true; }
  const hand = s.hand ? `${s.hand.seq},${s.hand.detected}` : null;
  if (hand !== drawnHand) { drawnHand = hand; cameraDirty = true; }
  render();
  scheduleDraw();
}

function scheduleDraw() {
  if (drawPending || !(cameraDirty || trajectoryDirty)) return;
  drawPending = true;
  requestAnimationFrame(() => {
    drawPending = false;
    if (cameraDirty) { cameraDirty = false; drawCamera(); }
    if (trajectoryDirty) { trajectoryDirty = false; drawTrajectory(); }
  });
}

// A list's items, rebuilt only when they changed: most states change none of them.
function setList(id, items, make) {
  const key = JSON.stringify(items);
  if (listKeys.get(id) === key) return;
  listKeys.set(id, key);
  $(id).replaceChildren(...items.map(make));
}

// ---------------------------------------------------------------------------------------------------------

function render() {
  const s = state;
  text("vehicle-id", s.vehicle_id);
  text("rates", Object.entries(s.rates).map(([k, v]) => `${k} ${v} Hz`).join(" · "));
  renderHand(s.hand);
  renderGesture(s.gesture);
  renderArbiter(s.arbiter);
  renderVehicle(s.vehicle);
  renderServices(s.services);
  renderConsole();
  const f = s.frame;
  text("image-info", f ? `${f.source} ${f.width}×${f.height} ${f.format}` +
    (s.image ? `, shown ${s.image.width}×${s.image.height} (${Math.round(s.image.bytes / 1024)} kB)` : "") : "no camera frames");
}

function renderHand(h) {
  if (!h) { text("hand-detected", "no hand messages"); return; }
  text("hand-detected", h.detected ? `${h.handedness}, score ${fmt(h.score, 2)}` : "not in view");
  text("hand-distance", h.distance_m !== null ? `${fmt(h.distance_m, 2, "m")} (${h.depth_source})` : null);
  text("hand-pose", h.pose ? `roll ${h.pose.roll}° pitch ${h.pose.pitch}° yaw ${h.pose.yaw}°` : (h.pose_reason || null));
}

function renderGesture(g) {
  const label = $("gesture-label");
  if (!g) { text("gesture-label", null); return; }
  text("gesture-label", g.hand_detected ? g.label : "no hand");
  label.dataset.seq = g.seq;
  label.dataset.label = g.label;
  $("gesture-bar").style.width = `${Math.round(100 * g.confidence)}%`;
  text("gesture-confidence", fmt(g.confidence, 2));
  text("gesture-hand", g.handedness);
  setList("gesture-probs", g.probabilities.slice(0, 4).map(([k, v]) => `${k} ${fmt(v, 2)}`), (t) => {
    const li = document.createElement("li");
    li.textContent = t;
    return li;
  });
}

function renderArbiter(a) {
  const el = $("arbiter-state");
  if (!a) { text("arbiter-state", "silent"); return; }
  text("arbiter-state", a.state || "—");
  el.dataset.seq = a.seq ?? "";
  text("arbiter-note", a.note);
  text("arbiter-speed", a.speed);
  text("arbiter-pending", a.action && a.action !== "none" ? `${a.action} #${a.command_id}` : (a.pending_action || null));
  text("arbiter-last-action", a.last_action ? `${a.last_action}${a.last_action_why ? " (" + a.last_action_why + ")" : ""}` : null);
  text("arbiter-refusal", a.last_refusal ? `${a.last_refusal.action}: ${a.last_refusal.message}` : null);
  renderGrammar(a.grammar);
  renderDemand(a.demand);
  setList("arbiter-notes", a.notes.map((n) => `${clock(n.at)} ${n.state}: ${n.note || "—"}`), (t) => {
    const li = document.createElement("li");
    li.textContent = t;
    return li;
  });
}

function renderGrammar(g) {
  const seq = $("arbiter-grammar");
  if (!g) {
    text("arbiter-grammar", "not reported by the arbiter");
    text("arbiter-next", null);
    text("arbiter-cooldown", null);
    text("arbiter-holding", null);
    return;
  }
  const started = g.sequence && g.sequence.length > 0;
  text("arbiter-grammar", started
    ? `${g.sequence.join(" → ")} → …${g.window_s !== null && g.window_s !== undefined ? " (" + fmt(g.window_s, 1, "s") + " left)" : ""}`
    : "none started");
  seq.dataset.sequence = (g.sequence || []).join(" ");
  const next = Object.entries(g.next || {});
  const nextEl = text("arbiter-next", next.length ? next.map(([k, v]) => `${k}: ${v}`).join(" · ")
    : (g.rules && g.rules.length ? "start: " + g.rules.map(([q, v]) => `${q} = ${v}`).join(" · ") : "nothing in this state"));
  nextEl.dataset.next = JSON.stringify(Object.fromEntries(next));
  const cool = text("arbiter-cooldown", g.cooldown_s > 0 ? `${fmt(g.cooldown_s, 1, "s")}: gestures ignored` : "none");
  setClass(cool, g.cooldown_s > 0 ? "warn" : "");
  const h = g.holding;
  text("arbiter-holding", h ? (h.counted ? `${h.label} counted` : `${h.label} ${fmt(h.held_s, 1)} of ${fmt(h.hold_s, 1, "s")}`) : null);
}

function renderDemand(d) {
  const box = $("demand");
  if (box.childElementCount === 0) {
    for (const [key, label] of GAUGES) {
      const name = document.createElement("span");
      name.textContent = label;
      const gauge = document.createElement("div");
      gauge.className = "gauge";
      const bar = document.createElement("div");
      bar.id = `gauge-${key}`;
      gauge.appendChild(bar);
      const value = document.createElement("span");
      value.id = `gauge-${key}-value`;
      box.append(name, gauge, value);
    }
  }
  for (const [key, , full, unit] of GAUGES) {
    const v = d ? d[key] : null;
    const frac = v === null || v === undefined ? 0 : Math.max(-1, Math.min(1, v / full));
    const bar = $(`gauge-${key}`);
    bar.style.left = `${50 + Math.min(0, frac) * 50}%`;
    bar.style.width = `${Math.abs(frac) * 50}%`;
    text(`gauge-${key}-value`, fmt(v, 2, unit));
  }
}

function renderVehicle(v) {
  if (!v) { text("vehicle-link", "no telemetry"); return; }
  setClass(text("vehicle-link", v.link), v.link === "connected" ? "ok" : "bad");
  text("vehicle-mode", v.mode);
  text("vehicle-armed", `${v.armed ? "armed" : "disarmed"}, ${v.airborne ? "flying" : "on the ground"}`);
  const alt = text("altitude", v.altitude_m !== null ? fmt(v.altitude_m, 2, "m") : "no position");
  alt.dataset.seq = v.seq;
  alt.dataset.value = v.altitude_m ?? "";
  text("vehicle-speed", `${fmt(v.speed_ms, 2, "m/s")} (ground ${fmt(v.ground_speed_ms, 2)}, climb ${fmt(v.climb_ms, 2)})`);
  text("vehicle-battery", v.battery_v !== null ? `${fmt(v.battery_v, 2, "V")}${v.battery_pct !== null ? ", " + v.battery_pct + " %" : ""}` : null);
  text("vehicle-heartbeat", v.heartbeat_age_s !== null ? fmt(v.heartbeat_age_s, 2, "s ago") : "never");
  text("vehicle-following", v.following);
  text("vehicle-interruption", v.interruption);
  text("vehicle-status-text", v.status_text);
  setList("outcomes", v.outcomes.map((o) => [o.ok, `${clock(o.at)} ${o.source} ${o.action} #${o.command_id}: ${o.message}`]),
    ([ok, t]) => {
      const li = document.createElement("li");
      li.className = ok ? "ok" : "bad";
      li.textContent = t;
      return li;
    });
}

function renderServices(list) {
  const box = $("services");
  const seen = new Set();
  for (const s of list) {
    seen.add(s.name);
    let card = $(`svc-${s.name}`);
    if (!card) {
      card = document.createElement("div");
      card.id = `svc-${s.name}`;
      for (const part of ["name", "health", "counts", "rates", "err"]) {
        const el = document.createElement("div");
        el.className = part;
        card.appendChild(el);
      }
      card.querySelector(".name").textContent = s.name;
      box.appendChild(card);
    }
    setClass(card, `svc h-${s.health}`);
    if (card.dataset.health !== s.health) card.dataset.health = s.health;
    const health = s.health === "gone" ? `GONE${s.since_s !== null ? " " + fmt(s.since_s, 1, "s") + " ago" : ""}`
      : s.health === "absent" ? "not running" : `${s.state || "alive"}${s.uptime_s ? ", up " + fmt(s.uptime_s, 0, "s") : ""}`;
    setText(card.querySelector(".health"), health + (s.summary ? ` · ${s.summary}` : ""));
    setText(card.querySelector(".counts"), s.received !== undefined
      ? `in ${s.received} · out ${s.published} · rejected ${s.rejected} · errors ${s.errors}` : "");
    setText(card.querySelector(".rates"), s.rx_hz !== undefined && s.rx_hz !== null
      ? `${fmt(s.rx_hz, 1)} in/s · ${fmt(s.tx_hz, 1)} out/s` : "");
    setText(card.querySelector(".err"), s.last_error || "");
  }
  for (const card of [...box.children]) if (!seen.has(card.id.slice(4))) card.remove();
}

function renderConsole() {
  if (!state) return;
  const c = state.console;
  const el = $("console-answer");
  const set = (what, t, cls, commandId) => {
    if (el.dataset.state !== what) el.dataset.state = what;
    if (commandId !== undefined && el.dataset.commandId !== String(commandId)) el.dataset.commandId = commandId;
    setText(el, t);
    setClass(el, cls ? `answer ${cls}` : "answer");
  };
  if (c.pending) {
    set("waiting", `${c.pending.action.toUpperCase()} #${c.pending.command_id}: waiting for flightlink ` +
      `(${fmt(c.pending.waiting_s, 1, "s")})`, "", c.pending.command_id);
  } else if (reply && !reply.ok) {
    set("refused", reply.message, "bad");
  } else if (c.answers.length) {
    const a = c.answers[0];
    if (el.dataset.ok !== String(a.ok)) el.dataset.ok = a.ok;
    set("answered", `${a.action.toUpperCase()} #${a.command_id}: ${a.ok ? "ok" : "REFUSED"}: ${a.message}`,
      a.ok ? "ok" : "bad", a.command_id);
  }
  $("hover-btn").disabled = $("land-btn").disabled = !!c.pending;
  setList("console-answers", c.answers.slice(1).map((a) => [a.ok, `${clock(a.at)} ${a.action} #${a.command_id}: ${a.message}`]),
    ([ok, t]) => {
      const li = document.createElement("li");
      li.className = ok ? "ok" : "bad";
      li.textContent = t;
      return li;
    });
}

function clock(t) {
  return t ? new Date(t * 1000).toLocaleTimeString([], { hour12: false }) : "";
}

// ---------------------------------------------------------------------------------------------------------
// Canvases

function drawCamera() {
  const cv = $("camera");
  const ctx = cv.getContext("2d");
  const h = state ? state.hand : null;
  const w0 = image ? image.width : (h && h.width) || 640;
  const h0 = image ? image.height : (h && h.height) || 480;
  const tall = Math.round(640 * h0 / w0);
  if (cv.width !== 640) cv.width = 640;
  if (cv.height !== tall) cv.height = tall;
  ctx.fillStyle = "#0b0d10";
  ctx.fillRect(0, 0, cv.width, cv.height);
  if (image) {
    ctx.drawImage(image, 0, 0, cv.width, cv.height);
    cv.dataset.imageId = imageMeta.id;
  } else {
    ctx.fillStyle = "#8a93a3";
    ctx.font = "16px sans-serif";
    ctx.fillText("no camera image", 16, 28);
  }
  if (!h || !h.detected || !h.landmarks || !h.width) return;
  const sx = cv.width / h.width, sy = cv.height / h.height;
  const p = (q) => [q[0] * sx, q[1] * sy];
  ctx.lineWidth = 2;
  ctx.strokeStyle = "#f5f5f5";
  for (const [a, b] of BONES) {
    const [x1, y1] = p(h.landmarks[a]), [x2, y2] = p(h.landmarks[b]);
    ctx.beginPath(); ctx.moveTo(x1, y1); ctx.lineTo(x2, y2); ctx.stroke();
  }
  ctx.fillStyle = "#ffb020";
  for (const q of h.landmarks) {
    const [x, y] = p(q);
    ctx.beginPath(); ctx.arc(x, y, 3.5, 0, 2 * Math.PI); ctx.fill();
  }
  if (h.palm) {
    const [cx, cy] = p(h.palm.centre);
    ctx.lineWidth = 3;
    h.palm.axes.forEach((end, i) => {
      const [x, y] = p(end);
      ctx.strokeStyle = AXIS_COLOURS[i];
      ctx.beginPath(); ctx.moveTo(cx, cy); ctx.lineTo(x, y); ctx.stroke();
    });
    if (h.distance_m !== null) {
      ctx.fillStyle = "#ffffff";
      ctx.font = "bold 18px sans-serif";
      ctx.fillText(`${h.distance_m.toFixed(2)} m`, cx + 12, cy - 12);
    }
  }
}

function drawTrajectory() {
  const cv = $("trajectory");
  const ctx = cv.getContext("2d");
  ctx.fillStyle = "#0b0d10";
  ctx.fillRect(0, 0, cv.width, cv.height);
  const v = state ? state.vehicle : null;
  const here = v && v.position_ned ? [v.position_ned[0], v.position_ned[1]] : null;
  const gates = track ? track.gates : [];
  let pts = here ? trajectory.concat([here]) : trajectory;
  for (const g of gates) pts = pts.concat(g.ends);
  let minN = -2, maxN = 2, minE = -2, maxE = 2;
  for (const [n, e] of pts) {
    minN = Math.min(minN, n); maxN = Math.max(maxN, n); minE = Math.min(minE, e); maxE = Math.max(maxE, e);
  }
  const span = Math.max(maxN - minN, maxE - minE) * 1.15;
  const scale = cv.width / span;
  const cn = (minN + maxN) / 2, ce = (minE + maxE) / 2;
  const xy = (n, e) => [cv.width / 2 + (e - ce) * scale, cv.height / 2 - (n - cn) * scale];
  // a 1 m grid when it is readable, else 10 m
  const step = span > 40 ? 10 : 1;
  ctx.strokeStyle = "#1f242c";
  ctx.lineWidth = 1;
  for (let k = Math.ceil((ce - span / 2) / step) * step; k <= ce + span / 2; k += step) {
    const [x] = xy(0, k); ctx.beginPath(); ctx.moveTo(x, 0); ctx.lineTo(x, cv.height); ctx.stroke();
  }
  for (let k = Math.ceil((cn - span / 2) / step) * step; k <= cn + span / 2; k += step) {
    const [, y] = xy(k, 0); ctx.beginPath(); ctx.moveTo(0, y); ctx.lineTo(cv.width, y); ctx.stroke();
  }
  const [hx, hy] = xy(0, 0);
  ctx.fillStyle = "#8a93a3";
  ctx.fillRect(hx - 4, hy - 4, 8, 8); // home
  drawGates(ctx, gates, xy, scale);
  if (trajectory.length > 1) {
    ctx.strokeStyle = "#4c9aff";
    ctx.lineWidth = 2;
    ctx.beginPath();
    trajectory.forEach(([n, e], i) => { const [x, y] = xy(n, e); if (i) ctx.lineTo(x, y); else ctx.moveTo(x, y); });
    ctx.stroke();
  }
  if (here) {
    const [x, y] = xy(here[0], here[1]);
    ctx.fillStyle = "#ffb020";
    ctx.beginPath(); ctx.arc(x, y, 6, 0, 2 * Math.PI); ctx.fill();
  }
  cv.dataset.points = trajectory.length;
  cv.dataset.gates = gates.length;
  text("trajectory-info", (track ? `track ${track.name}, ${gates.length} gates · ` : "no track · ") +
    `${trajectory.length} points, grid ${step} m` + (here ? `, at N ${here[0].toFixed(1)} E ${here[1].toFixed(1)} m` : ""));
}

// Each gate: its opening as a bar across the direction of flight, a tick showing that direction, its number.
function drawGates(ctx, gates, xy, scale) {
  ctx.lineCap = "round";
  for (const g of gates) {
    const [x1, y1] = xy(g.ends[0][0], g.ends[0][1]), [x2, y2] = xy(g.ends[1][0], g.ends[1][1]);
    ctx.strokeStyle = "#e0a526";
    ctx.lineWidth = 4;
    ctx.beginPath(); ctx.moveTo(x1, y1); ctx.lineTo(x2, y2); ctx.stroke();
    const [cx, cy] = xy(g.centre[0], g.centre[1]);
    const yaw = g.yaw_deg * Math.PI / 180, len = Math.max(8, 0.6 * scale);
    ctx.lineWidth = 2;
    ctx.beginPath(); ctx.moveTo(cx, cy); ctx.lineTo(cx + Math.sin(yaw) * len, cy - Math.cos(yaw) * len); ctx.stroke();
    // the number just beyond the opening's left end, clear of the path flown through it
    const dx = x1 - x2, dy = y1 - y2, d = Math.hypot(dx, dy) || 1;
    ctx.fillStyle = "#ffffff";
    ctx.font = "bold 13px sans-serif";
    ctx.textAlign = "center";
    ctx.textBaseline = "middle";
    ctx.fillText(String(g.number), x1 + dx / d * 11, y1 + dy / d * 11);
  }
  ctx.textAlign = "start";
  ctx.textBaseline = "alphabetic";
  ctx.lineCap = "butt";
}

// ---------------------------------------------------------------------------------------------------------
// Buttons

let landTimer = null;
$("hover-btn").addEventListener("click", () => { reply = null; send({ type: "command", action: "hover" }); });
$("land-btn").addEventListener("click", () => {
  $("land-confirm").hidden = false;
  clearTimeout(landTimer);
  landTimer = setTimeout(() => { $("land-confirm").hidden = true; }, LAND_CONFIRM_MS);
});
$("land-no").addEventListener("click", () => { $("land-confirm").hidden = true; });
$("land-yes").addEventListener("click", () => {
  $("land-confirm").hidden = true;
  reply = null;
  send({ type: "command", action: "land", confirmed: true });
});

setInterval(() => {
  if (ws && ws.readyState === WebSocket.OPEN && lastStateAt && performance.now() - lastStateAt > STALE_MS) setConn("stale");
  else if (ws && ws.readyState === WebSocket.OPEN && lastStateAt) setConn("live");
}, 1000);

connect();
