// The operator console: forwards raw W3C "standard" gamepad snapshots (or the same snapshot built
// from the keyboard) to /ws/operator and shows the state the server sends back.
//
// The console gives input no meaning of its own: riso_control/input_mapping.py on the server is the
// one mapping, shared with the local gamepad driver. The console's job is to send snapshots only
// while it is safe to (tab visible, an input device present, socket open) and to say why not.

const N_AXES = 4;
const N_BUTTONS = 17;
const BUTTON_NAMES = ["A", "B", "X", "Y", "LB", "RB", "LT", "RT", "Back", "Start",
  "LS", "RS", "↑", "↓", "←", "→", "Home"];
const AXIS_NAMES = ["LX", "LY", "RX", "RY"];
const PING_PERIOD_MS = 1000;
const BACKOFF_MIN_MS = 500;
const BACKOFF_MAX_MS = 8000;

// Keyboard → standard-layout snapshot. `event.code` names physical keys, so the layout is the same
// on AZERTY and QWERTZ keyboards.
const KEY_AXES = {
  KeyA: [0, -1], KeyD: [0, +1],   // left stick x
  KeyW: [1, -1], KeyS: [1, +1],   // left stick y (−1 is forward in the standard layout)
  KeyR: [3, -1], KeyF: [3, +1],   // right stick y (−1 is up)
};
const KEY_BUTTONS = {
  Space: 0,   // A: close the fingers
  KeyX: 1,    // B: open the fingers
  KeyQ: 4,    // LB: pad pressure down
  KeyE: 5,    // RB: pad pressure up
  KeyZ: 6,    // LT: grip force down
  KeyC: 7,    // RT: grip force up
  Escape: 9,  // Start: e-stop
};

const $ = (id) => document.getElementById(id);

const params = new URLSearchParams(location.search);
const token = params.get("token");

const state = {
  socket: null,
  connected: false,
  everConnected: false,
  backoffMs: BACKOFF_MIN_MS,
  reconnectTimer: null,
  seq: 0,
  rttMs: null,
  latest: null,          // the newest state message; rendered once per animation frame
  // "gamepad" while a pad is connected, "keyboard" when none was ever seen, "lost" after a pad
  // went away: then nothing is sent until the pad returns or the operator chooses the keyboard.
  source: "keyboard",
  padIndex: null,
  keys: new Set(),
  lastStatus: "",
};

// ------------------------------------------------------------------------------------------------
// Socket

function socketUrl() {
  const scheme = location.protocol === "https:" ? "wss:" : "ws:";
  return `${scheme}//${location.host}/ws/operator?token=${encodeURIComponent(token)}`;
}

function connect() {
  if (!token) {
    setConn("bad", "no operator token");
    showBanner("This console needs the run's link from the dashboard (…/console?token=…).", true);
    return;
  }
  setConn("warn", state.everConnected ? "reconnecting…" : "connecting…");
  const ws = new WebSocket(socketUrl());
  let opened = false;
  state.socket = ws;
  ws.addEventListener("open", () => {
    opened = true;
    state.connected = true;
    state.everConnected = true;
    state.backoffMs = BACKOFF_MIN_MS;
    state.lastStatus = "";
    setConn("ok", "connected");
    sendStatus(true);
    ping();
  });
  ws.addEventListener("message", (event) => onMessage(event.data));
  ws.addEventListener("close", () => {
    state.connected = false;
    state.socket = null;
    state.rttMs = null;
    // The server refuses a token before the handshake completes, so a socket that never opened
    // most likely carries a wrong token or belongs to a run that has ended.
    const reason = opened ? "connection lost" : "refused (token invalid or run ended?)";
    setConn("bad", reason);
    scheduleReconnect();
  });
}

function scheduleReconnect() {
  clearTimeout(state.reconnectTimer);
  const delay = state.backoffMs;
  state.backoffMs = Math.min(BACKOFF_MAX_MS, state.backoffMs * 2);
  state.reconnectTimer = setTimeout(connect, delay);
}

function send(obj) {
  const ws = state.socket;
  if (ws && ws.readyState === WebSocket.OPEN) {
    ws.send(JSON.stringify(obj));
    return true;
  }
  return false;
}

function onMessage(text) {
  let msg;
  try { msg = JSON.parse(text); } catch { return; }
  if (msg.type === "state") {
    state.latest = msg;
  } else if (msg.type === "pong") {
    state.rttMs = performance.now() - msg.t_ms;
  } else if (msg.type === "error") {
    console.warn("server refused a frame:", msg.detail);
  }
}

function ping() {
  send({ type: "ping", t_ms: performance.now() });
}

// The server keeps the last status it heard; any `false` there stops the arm. Only changes are
// sent (plus once after every connect), so a steady console sends nothing extra.
function sendStatus(force = false) {
  const status = { type: "status", visible: !document.hidden, gamepad_connected: inputPresent() };
  const key = JSON.stringify(status);
  if (!force && key === state.lastStatus) return;
  if (send(status)) state.lastStatus = key;
}

// ------------------------------------------------------------------------------------------------
// Input

// The keyboard counts as an input device present: the server's "gamepad_connected" means "the
// operator has something to drive with", and a lost pad must stop the arm until they choose.
function inputPresent() {
  return state.source !== "lost";
}

function findPad() {
  const pads = navigator.getGamepads ? navigator.getGamepads() : [];
  for (const pad of pads) {
    if (pad && pad.connected !== false) return pad;
  }
  return null;
}

function clamp(v, lo, hi) {
  const x = Number(v);
  if (!Number.isFinite(x)) return 0;
  return Math.min(hi, Math.max(lo, x));
}

function padSnapshot(pad) {
  const axes = [];
  for (let i = 0; i < N_AXES; i++) axes.push(clamp(pad.axes[i] ?? 0, -1, 1));
  const buttons = [];
  for (let i = 0; i < N_BUTTONS; i++) {
    const b = pad.buttons[i];
    const value = b == null ? 0 : (typeof b === "number" ? b : (b.pressed && !b.value ? 1 : b.value));
    buttons.push(clamp(value, 0, 1));
  }
  return { axes, buttons };
}

function keyboardSnapshot() {
  const axes = new Array(N_AXES).fill(0);
  const buttons = new Array(N_BUTTONS).fill(0);
  for (const code of state.keys) {
    if (code in KEY_AXES) {
      const [axis, dir] = KEY_AXES[code];
      axes[axis] = clamp(axes[axis] + dir, -1, 1);
    } else if (code in KEY_BUTTONS) {
      buttons[KEY_BUTTONS[code]] = 1;
    }
  }
  return { axes, buttons };
}

function onKey(event, down) {
  const code = event.code;
  if (!(code in KEY_AXES) && !(code in KEY_BUTTONS) && code !== "Enter") return;
  // Keys belong to the robot here; Space must not also "click" the focused button.
  event.preventDefault();
  if (down && code === "Enter" && state.source === "lost") {
    state.source = "keyboard";
    sendStatus();
    return;
  }
  if (down) {
    state.keys.add(code);
    // Escape raises the e-stop even when the console is not sending snapshots.
    if (code === "Escape") raiseEstop();
  } else {
    state.keys.delete(code);
  }
}

function updateSource(pad) {
  if (pad) {
    state.source = "gamepad";
    state.padIndex = pad.index;
  } else if (state.source === "gamepad") {
    state.source = "lost";
    state.padIndex = null;
    state.keys.clear();
  }
}

// Why the console is not sending right now, or null when it is.
function pauseReason() {
  if (!state.connected) return { text: "Not connected to the robot — input is not sent. Reconnecting…", bad: true };
  if (document.hidden) return { text: "Console hidden — input paused.", bad: false };
  if (state.source === "lost") {
    return { text: "Gamepad disconnected — the arm is stopped. Reconnect it, or press Enter to drive with the keyboard.", bad: true };
  }
  return null;
}

function raiseEstop() {
  const ok = send({ type: "estop" });
  if (!ok) showBanner("Not connected: the e-stop could not be sent. Use the hardware e-stop!", true);
}

// ------------------------------------------------------------------------------------------------
// Rendering

function setConn(kind, text) {
  const el = $("conn");
  el.className = `pill ${kind}`;
  el.textContent = text;
}

function showBanner(text, bad) {
  const el = $("banner");
  if (!text) {
    el.classList.add("hidden");
    return;
  }
  el.textContent = text;
  el.classList.toggle("bad", Boolean(bad));
  el.classList.remove("hidden");
}

function fmt(v, digits) {
  return Number.isFinite(v) ? v.toFixed(digits) : "—";
}

function renderState(msg) {
  $("force").textContent = fmt(msg.force_n, 1);
  $("pressure").textContent = fmt(msg.pressure_psi, 1);
  $("setpoint").textContent = fmt(msg.pressure_setpoint_psi, 1);
  $("width").textContent = fmt(msg.gripper_width_m * 1000, 0);
  const [x, y, z] = msg.ee;
  $("ee-x").textContent = fmt(x, 3);
  $("ee-y").textContent = fmt(y, 3);
  $("ee-z").textContent = fmt(z, 3);
  $("ee-x").dataset.value = String(x);
  const [vx, vy, vz] = msg.velocity;
  $("speed").textContent = `${fmt(Math.hypot(vx, vy, vz), 2)} m/s`;
  $("mode").textContent = msg.mode === "shared" ? "Shared" : "Human";
  $("alpha").textContent = fmt(msg.alpha, 2);

  const status = $("run-status");
  const labels = { running: "run in progress", ready: "waiting for the experimenter to start",
    finished: "run finished", idle: "no run loaded" };
  status.textContent = labels[msg.run_status] ?? msg.run_status;
  status.className = `pill ${msg.run_status === "running" ? "ok" : "warn"}`;
  $("estop").classList.toggle("latched", msg.estop);
  $("estop").textContent = msg.estop ? "E-STOP LATCHED" : "E-STOP";
  document.body.dataset.estop = String(msg.estop);

  renderTop(msg.top ?? []);
  renderMap(msg);
}

function renderTop(top) {
  const list = $("top");
  list.replaceChildren();
  if (!top.length) {
    const li = document.createElement("li");
    li.className = "muted";
    li.textContent = "no belief yet";
    list.append(li);
    return;
  }
  for (const h of top.slice(0, 3)) {
    const li = document.createElement("li");
    const name = document.createElement("span");
    name.textContent = `${h.object} · ${h.grasp}`;
    const p = document.createElement("span");
    p.className = "p";
    p.textContent = `${Math.round(h.p * 100)} %`;
    const bar = document.createElement("div");
    bar.className = "bar";
    const fill = document.createElement("span");
    fill.style.width = `${clamp(h.p, 0, 1) * 100}%`;
    bar.append(fill);
    li.append(name, p, bar);
    list.append(li);
  }
}

// Top-down map in the base frame: x forward is drawn up, y left is drawn left. Table and bin are
// the simulator's scene geometry (riso_control/sim/world.py SceneGeometry).
const MAP = { xMin: 0.0, xMax: 0.85, yMin: -0.65, yMax: 0.45 };
// One map unit is one centimetre, so the table keeps its true proportions.
function mapXY(x, y) {
  return [(MAP.yMax - y) * 100, (MAP.xMax - x) * 100];
}
function rect(x0, x1, y0, y1, cls) {
  const [ax, ay] = mapXY(x1, y1);
  const [bx, by] = mapXY(x0, y0);
  return `<rect class="${cls}" x="${ax}" y="${ay}" width="${bx - ax}" height="${by - ay}" rx="1"/>`;
}
let mapShown = true;
// Labels go right of, left of, above or below their object, wherever they overlap no other label;
// a label with no free place is left out (its name stays in the circle's tooltip).
function placeLabels(items) {
  const placed = [];
  const out = [];
  const charW = 1.15;
  const h = 2.6;
  for (const it of items) {
    const w = it.name.length * charW;
    const options = [
      [it.cx + 2.2, it.cy - h / 2], [it.cx - 2.2 - w, it.cy - h / 2],
      [it.cx - w / 2, it.cy - 2.2 - h], [it.cx - w / 2, it.cy + 2.2],
    ];
    for (const [x, y] of options) {
      const box = { x, y, w, h };
      const clash = placed.some((p) => x < p.x + p.w && p.x < x + w && y < p.y + p.h && p.y < y + h)
        || items.some((o) => o !== it && Math.abs(o.cx - (x + w / 2)) < w / 2 + 1.6 && Math.abs(o.cy - (y + h / 2)) < h / 2 + 1.6);
      if (!clash) {
        placed.push(box);
        out.push(`<text x="${x.toFixed(2)}" y="${(y + h * 0.8).toFixed(2)}">${escapeXml(it.name)}</text>`);
        break;
      }
    }
  }
  return out;
}
function renderMap(msg) {
  if (!mapShown) return;
  const parts = [
    "<style>.table{fill:#1d2733;stroke:#3a4a5e;stroke-width:.4}.bin{fill:#2a2030;stroke:#a27bd6;stroke-width:.4}",
    ".obj{fill:#5b9bff}.obj.soft{fill:#ffb86b}.ee{fill:none;stroke:#5fd68a;stroke-width:.8}",
    ".base{fill:#3a4a5e}text{font:2.2px sans-serif;fill:#c8d2df}</style>",
    rect(0.2, 0.8, -0.4, 0.4, "table"),
    rect(0.3, 0.54, -0.6, -0.42, "bin"),
  ];
  const [rx, ry] = mapXY(0, 0);
  parts.push(`<circle class="base" cx="${rx}" cy="${ry}" r="5"/>`);
  const items = [];
  for (const o of msg.objects ?? []) {
    if (o.status !== "table" || !o.centre_m) continue;
    const [cx, cy] = mapXY(o.centre_m[0], o.centre_m[1]);
    items.push({ cx, cy, name: o.name });
    parts.push(`<circle class="obj ${o.grasp === "soft" ? "soft" : ""}" cx="${cx}" cy="${cy}" r="1.5"><title>${escapeXml(o.name)} (${escapeXml(o.grasp)})</title></circle>`);
  }
  parts.push(...placeLabels(items));
  const [ex, ey] = mapXY(msg.ee[0], msg.ee[1]);
  parts.push(`<circle class="ee" cx="${ex}" cy="${ey}" r="2.6"/><circle fill="#5fd68a" cx="${ex}" cy="${ey}" r=".7"/>`);
  const [bx, by] = mapXY(0.32, -0.44);
  parts.push(`<text x="${bx}" y="${by - 1.5}">bin</text>`);
  const [tx, ty] = mapXY(0.8, 0.4);
  parts.push(`<text x="${tx + 1}" y="${ty - 1}">table (forward ↑)</text>`);
  $("map").innerHTML = parts.join("");
}

function escapeXml(s) {
  return String(s).replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" })[c]);
}

function buildPadWidgets() {
  const axes = $("pad-axes");
  for (const name of AXIS_NAMES) {
    const div = document.createElement("div");
    div.className = "axis";
    div.innerHTML = `${name}<div class="track"><span></span></div>`;
    axes.append(div);
  }
  const buttons = $("pad-buttons");
  for (const name of BUTTON_NAMES) {
    const span = document.createElement("span");
    span.textContent = name;
    buttons.append(span);
  }
}

function renderInput(snapshot, pad) {
  const src = $("input-source");
  if (state.source === "gamepad") {
    src.className = "pill ok";
    src.textContent = "input: gamepad";
    const warn = pad && pad.mapping !== "standard" ? " (not the standard layout: controls may differ)" : "";
    $("pad-name").textContent = (pad ? pad.id : "gamepad") + warn;
  } else if (state.source === "keyboard") {
    src.className = "pill ok";
    src.textContent = "input: keyboard";
    $("pad-name").textContent = "No gamepad: the keyboard drives (keys below).";
  } else {
    src.className = "pill bad";
    src.textContent = "input: gamepad lost";
    $("pad-name").textContent = "Gamepad disconnected.";
  }
  const tracks = $("pad-axes").querySelectorAll(".track span");
  tracks.forEach((dot, i) => { dot.style.left = `${50 + 50 * (snapshot ? snapshot.axes[i] : 0)}%`; });
  const buttons = $("pad-buttons").children;
  for (let i = 0; i < buttons.length; i++) {
    buttons[i].classList.toggle("on", Boolean(snapshot && snapshot.buttons[i] >= 0.5));
  }
}

// ------------------------------------------------------------------------------------------------
// The frame loop: poll the pad, send one snapshot, render the newest state.

function frame() {
  const pad = findPad();
  updateSource(pad);
  const snapshot = state.source === "gamepad" ? padSnapshot(pad)
    : state.source === "keyboard" ? keyboardSnapshot() : null;

  const reason = pauseReason();
  if (reason === null && snapshot) {
    state.seq += 1;
    send({ type: "gamepad", seq: state.seq, t_ms: performance.now(), ...snapshot });
  }
  sendStatus();

  if (reason) showBanner(reason.text, reason.bad);
  else if (state.latest && state.latest.estop) showBanner("E-stop latched — the arm holds still until the experimenter resets it.", true);
  else showBanner(null);

  if (state.latest) renderState(state.latest);
  $("latency").textContent = state.rttMs == null ? "—" : `${state.rttMs.toFixed(0)} ms`;
  renderInput(snapshot, pad);
  requestAnimationFrame(frame);
}

function setupViewer() {
  const raw = params.get("viewer") || window.RISO_VIEWER_URL;
  let url = null;
  if (raw) {
    try {
      const parsed = new URL(raw, location.href);
      // Only web pages may be framed: a javascript: or data: URL from a link is refused.
      if (parsed.protocol === "http:" || parsed.protocol === "https:") url = parsed.href;
    } catch { url = null; }
  }
  if (url) {
    const frameEl = $("viewer");
    frameEl.src = url;
    frameEl.classList.remove("hidden");
    $("map").classList.add("hidden");
    mapShown = false;
    $("view-note").textContent = "";
  } else {
    $("view-note").textContent = "3D view not configured (add ?viewer=<viser URL>): showing the top-down map.";
  }
}

function main() {
  buildPadWidgets();
  setupViewer();
  if (findPad()) state.source = "gamepad";
  document.addEventListener("keydown", (e) => onKey(e, true));
  document.addEventListener("keyup", (e) => onKey(e, false));
  // A key released while the window had no focus never sends keyup: forget every held key.
  window.addEventListener("blur", () => state.keys.clear());
  document.addEventListener("visibilitychange", () => {
    if (document.hidden) state.keys.clear();
    sendStatus();
  });
  window.addEventListener("gamepaddisconnected", (e) => {
    if (state.padIndex === e.gamepad.index) updateSource(null);
    sendStatus();
  });
  $("estop").addEventListener("click", raiseEstop);
  setInterval(ping, PING_PERIOD_MS);
  connect();
  requestAnimationFrame(frame);
}

main();
