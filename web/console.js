// The operator console: forwards raw W3C "standard" gamepad snapshots (or the same snapshot built
// from the keyboard) to /ws/operator and shows the state the server sends back.
//
// The console gives input no meaning of its own: riso_control/input_mapping.py on the server is the
// one mapping, shared with the local gamepad driver. The console's job is to send snapshots only
// while it is safe to (tab visible, an input device present, socket open) and to say why not.
//
// Input runs on its own clock, never on the drawing one. With the embedded 3D view rendered in
// software, requestAnimationFrame fell to 0.6-2.6 frames/s, and a console that polled the pad per
// frame lost taps and most of a held trigger. So:
//  - a timer polls the pad every POLL_MS (the Gamepad API exists only on the main thread, not in
//    workers, so a Worker cannot poll it; a visible page's timers are not throttled, and a
//    hidden page sends nothing by design, so no MessageChannel/scheduler tricks are needed);
//  - every rising edge seen by a poll (pad) or a keydown (keyboard) is latched in `presses`, a
//    per-button count since the socket opened, sent with every frame: the server counts presses
//    from it, so a tap shorter than a send period, or two frames read in one server tick, still
//    make one step each;
//  - frames go out every SEND_PERIOD_MS on a drift-free schedule, whatever the page draws;
//  - the send rate and the input-to-state latency the operator really gets are measured and
//    shown, with a warning when either degrades.

const N_AXES = 4;
const N_BUTTONS = 17;
const BUTTON_NAMES = ["A", "B", "X", "Y", "LB", "RB", "LT", "RT", "Back", "Start",
  "LS", "RS", "↑", "↓", "←", "→", "Home"];
const AXIS_NAMES = ["LX", "LY", "RX", "RY"];
const PING_PERIOD_MS = 1000;
// Ours: 60 Hz is the contract's nominal rate (CONTRACTS.md §4); polling at 4 ms (the browser's
// minimum timer step) catches a pad button held for a single poll.
const SEND_HZ = 60;
const SEND_PERIOD_MS = 1000 / SEND_HZ;
const POLL_MS = 4;
// Ours: warn below 90 % of the nominal rate, above 150 ms p95 input-to-state latency (the server
// itself needs ≤ 12 ms; the rest is the network and the 50 Hz state stream), or after a 250 ms
// gap between frames (the server's input timeout: the arm stops).
const RATE_WARN_FRACTION = 0.9;
const LATENCY_WARN_MS = 150;
const GAP_WARN_MS = 250;
const STATS_WINDOW_MS = 2000;
const BACKOFF_MIN_MS = 500;
const BACKOFF_MAX_MS = 8000;
// The server's close code when the run's console link was re-issued (server/api/routes/operator_ws.py).
const CLOSE_LINK_REPLACED = 4410;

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
  scene: null,           // the station's table and bin (the socket's `scene` message)
  // "gamepad" while a pad is connected, "keyboard" when none was ever seen, "lost" after a pad
  // went away: then nothing is sent until the pad returns or the operator chooses the keyboard.
  source: "keyboard",
  padIndex: null,
  keys: new Set(),
  lastStatus: "",
  // Set when the link can never work (no token, run finished, link replaced): no more retries.
  final: null,
  // Presses per button since the socket opened (see the header), and the last polled levels.
  presses: new Array(N_BUTTONS).fill(0),
  padDown: new Array(N_BUTTONS).fill(false),
  snapshot: null,
  pad: null,
  nextSendMs: 0,
  sentAt: new Map(),      // seq → performance.now() when sent, for the input-to-state latency
  sendTimes: [],          // performance.now() of recent sends, for the real send rate
  latencies: [],          // [receivedAt, ms] of recent input-to-state latencies
  lastAckSeq: -1,
  role: null,             // "controller" | "viewer", as the server last said; null until told
};

// ------------------------------------------------------------------------------------------------
// Socket

function socketUrl() {
  const scheme = location.protocol === "https:" ? "wss:" : "ws:";
  return `${scheme}//${location.host}/ws/operator?token=${encodeURIComponent(token)}`;
}

function connect() {
  if (!token) {
    setFinal("no operator token",
      "This page needs the run's console link from the dashboard (…/console?token=…). Ask the experimenter for it.");
    return;
  }
  if (state.final) return;
  setConn("warn", state.everConnected ? "reconnecting…" : "connecting…");
  const ws = new WebSocket(socketUrl());
  let opened = false;
  state.socket = ws;
  ws.addEventListener("open", () => {
    opened = true;
    // Press counts are per socket: the server compares them only within one connection.
    state.presses.fill(0);
    state.sentAt.clear();
    state.lastAckSeq = -1;
    state.sendingSince = null;
    state.sendTimes = [];
    state.connected = true;
    state.everConnected = true;
    state.backoffMs = BACKOFF_MIN_MS;
    state.lastStatus = "";
    setConn("ok", "connected");
    sendStatus(true);
    ping();
  });
  ws.addEventListener("message", (event) => onMessage(event.data));
  ws.addEventListener("close", (event) => {
    state.connected = false;
    state.socket = null;
    state.rttMs = null;
    state.role = null;  // told again by the next connection
    if (state.final) return;
    if (event.code === CLOSE_LINK_REPLACED) {
      // The experimenter issued a newer link for this run: this one will never work again.
      setFinal(...LINK_FINAL.replaced);
      return;
    }
    if (opened) {
      setConn("bad", "connection lost");
      scheduleReconnect();
      return;
    }
    // The server refuses a bad token before the handshake, which the browser cannot tell from a
    // server that is down: ask the server what the link is, and stop for good if it is over.
    checkLink();
  });
}

const LINK_FINAL = {
  finished: ["run finished", "This run has finished: the console has nothing more to drive. Close this page, or ask the experimenter for the next run's link."],
  aborted: ["run aborted", "This run was aborted. Ask the experimenter for a new link."],
  replaced: ["link replaced", "This console link was replaced: the experimenter issued a newer link for this run, and this one no longer drives the arm. Ask the experimenter for the current link."],
  invalid: ["link not valid", "This console link is not valid (a newer link may have been issued for the run). Ask the experimenter for the current link."],
};

async function checkLink() {
  let status = null;
  try {
    const res = await fetch("/console/link-status", {
      method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify({ token }),
    });
    if (res.ok) status = (await res.json()).status;
  } catch { status = null; }
  if (status in LINK_FINAL) {
    setFinal(...LINK_FINAL[status]);
    return;
  }
  // The server is unreachable, or the run is still open (a passing refusal): retry.
  setConn("bad", status ? "refused, retrying…" : "server unreachable, retrying…");
  scheduleReconnect();
}

function setFinal(pill, text) {
  state.final = { text, bad: true };
  clearTimeout(state.reconnectTimer);
  setConn("bad", pill);
  showBanner(text, true);
  document.body.dataset.final = "true";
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
  if (msg.type === "scene") {
    setScene(msg);
  } else if (msg.type === "state") {
    state.latest = msg;
    // A storage fault (disk full, database gone) is the operator's to see at once.
    const alerts = msg.alerts || [];
    if (alerts.length) showBanner(`Storage: ${alerts.join(" ")}`, true);
    else if (state.alertShown) showBanner("");
    state.alertShown = alerts.length > 0;
    if (msg.run_status === "finished" && token && state.everConnected) {
      // Nothing more to drive: say so once and stop, rather than reconnect to a closed run.
      setFinal(...LINK_FINAL.finished);
      if (state.socket) state.socket.close();
    }
    noteAck(msg.seq);
  } else if (msg.type === "control") {
    // One console controls a run; another tab of it only watches until it takes over.
    if (msg.role === "controller" && state.role !== "controller") {
      // The state's seq was another tab's while this one watched: measure afresh from here.
      state.sentAt.clear();
      state.lastAckSeq = -1;
      state.latencies = [];
      state.sendingSince = null;
      state.sendTimes = [];
    }
    state.role = msg.role;
    if (msg.role === "controller") setConn("ok", "connected");
    else setConn("warn", "viewer · click to take over");
  } else if (msg.type === "pong") {
    state.rttMs = performance.now() - msg.t_ms;
    $("rtt").textContent = `${state.rttMs.toFixed(0)} ms`;
  } else if (msg.type === "error") {
    console.warn("server refused a frame:", msg.detail);
  }
}

function takeOver() {
  if (state.role === "viewer") send({ type: "takeover" });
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
    // A key's press is latched at once (not at the next send), auto-repeat is not a press.
    if (code in KEY_BUTTONS && !event.repeat && !state.keys.has(code)) state.presses[KEY_BUTTONS[code]] += 1;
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
  if (state.final) return state.final;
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

// Top-down map in the base frame: x forward is drawn up, y left is drawn left. The table and the
// bin are the station's (the socket's first message, `scene`: riso_control/scene.py via the
// server), never a copy kept here; the map spans them and the arm's base with a 5 cm margin.
// One map unit is one centimetre, so the table keeps its true proportions.
const MAP_MARGIN_M = 0.05;
let MAP = null;
function setScene(scene) {
  const areas = [scene.table, scene.bin];
  MAP = {
    xMin: Math.min(0, ...areas.map((a) => a.x_min_m)),
    xMax: Math.max(...areas.map((a) => a.x_max_m)) + MAP_MARGIN_M,
    yMin: Math.min(...areas.map((a) => a.y_min_m)) - MAP_MARGIN_M,
    yMax: Math.max(0, ...areas.map((a) => a.y_max_m)) + MAP_MARGIN_M,
  };
  state.scene = scene;
  const width = (MAP.yMax - MAP.yMin) * 100;
  const height = (MAP.xMax - MAP.xMin) * 100;
  $("map").setAttribute("viewBox", `0 0 ${width.toFixed(2)} ${height.toFixed(2)}`);
  // The table and bin at once, before any state (a ready run, or another run on the robot).
  renderMap(state.latest);
}
function mapXY(x, y) {
  return [(MAP.yMax - y) * 100, (MAP.xMax - x) * 100];
}
function rect(area, cls) {
  const [ax, ay] = mapXY(area.x_max_m, area.y_max_m);
  const [bx, by] = mapXY(area.x_min_m, area.y_min_m);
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
  if (!mapShown || !state.scene) return;
  const scene = state.scene;
  const parts = [
    "<style>.table{fill:#1d2733;stroke:#3a4a5e;stroke-width:.4}.bin{fill:#2a2030;stroke:#a27bd6;stroke-width:.4}",
    ".obj{fill:#5b9bff}.obj.soft{fill:#ffb86b}.ee{fill:none;stroke:#5fd68a;stroke-width:.8}",
    ".base{fill:#3a4a5e}text{font:2.2px sans-serif;fill:#c8d2df}</style>",
    rect(scene.table, "table"),
    rect(scene.bin, "bin"),
  ];
  const [rx, ry] = mapXY(0, 0);
  parts.push(`<circle class="base" cx="${rx}" cy="${ry}" r="5"/>`);
  const items = [];
  for (const o of msg?.objects ?? []) {
    if (o.status !== "table" || !o.centre_m) continue;
    const [cx, cy] = mapXY(o.centre_m[0], o.centre_m[1]);
    items.push({ cx, cy, name: o.name });
    parts.push(`<circle class="obj ${o.grasp === "soft" ? "soft" : ""}" cx="${cx}" cy="${cy}" r="1.5"><title>${escapeXml(o.name)} (${escapeXml(o.grasp)})</title></circle>`);
  }
  parts.push(...placeLabels(items));
  if (msg?.ee) {
    const [ex, ey] = mapXY(msg.ee[0], msg.ee[1]);
    parts.push(`<circle class="ee" cx="${ex}" cy="${ey}" r="2.6"/><circle fill="#5fd68a" cx="${ex}" cy="${ey}" r=".7"/>`);
  }
  // Labels inside the bin's and the table's far corners.
  const [bx, by] = mapXY(scene.bin.x_min_m + 0.02, scene.bin.y_max_m - 0.02);
  parts.push(`<text x="${bx}" y="${by - 1.5}">bin</text>`);
  const [tx, ty] = mapXY(scene.table.x_max_m, scene.table.y_max_m);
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
// The input clock: poll every POLL_MS, send every SEND_PERIOD_MS, independent of drawing.

function poll() {
  const pad = findPad();
  updateSource(pad);
  state.pad = pad;
  let snapshot = null;
  if (state.source === "gamepad") {
    snapshot = padSnapshot(pad);
    for (let i = 0; i < N_BUTTONS; i++) {
      const down = snapshot.buttons[i] >= 0.5;
      if (down && !state.padDown[i]) state.presses[i] += 1;
      state.padDown[i] = down;
    }
  } else {
    state.padDown.fill(false);
    if (state.source === "keyboard") snapshot = keyboardSnapshot();
  }
  state.snapshot = snapshot;

  const now = performance.now();
  if (now >= state.nextSendMs) {
    // A drift-free schedule: the next slot follows the last one, so slots a late timer missed
    // are caught up by the next polls (one frame each, never a burst); only a stall longer than
    // the server's input timeout restarts the schedule from now.
    const behind = now - state.nextSendMs > GAP_WARN_MS;
    state.nextSendMs = behind ? now + SEND_PERIOD_MS : state.nextSendMs + SEND_PERIOD_MS;
    sendInput(snapshot, now);
  }
}

function sendInput(snapshot, now) {
  sendStatus();
  if (pauseReason() !== null || !snapshot) {
    // A pause is not a slow console: the rate is measured again from when sending resumes.
    state.sendingSince = null;
    state.sendTimes = [];
    return;
  }
  state.seq += 1;
  const frame = { type: "gamepad", seq: state.seq, t_ms: now, ...snapshot, presses: state.presses.slice() };
  if (!send(frame)) return;
  if (state.sendingSince == null) state.sendingSince = now;
  state.sentAt.set(state.seq, now);
  state.sendTimes.push(now);
  // Only recent sends matter for the latency; older unanswered ones are forgotten.
  if (state.sentAt.size > 4 * SEND_HZ) state.sentAt.delete(state.sentAt.keys().next().value);
}

// The server's state names the last input seq its loop applied: the time since that frame was
// sent is the operator's real input-to-state latency (socket, loop tick and state stream).
function noteAck(seq) {
  if (!Number.isInteger(seq) || seq <= state.lastAckSeq) return;
  state.lastAckSeq = seq;
  const sent = state.sentAt.get(seq);
  if (sent === undefined) return;
  const now = performance.now();
  state.latencies.push([now, now - sent]);
  for (const old of state.sentAt.keys()) {
    if (old > seq) break;
    state.sentAt.delete(old);
  }
}

function inputStats(now) {
  const since = now - STATS_WINDOW_MS;
  while (state.sendTimes.length && state.sendTimes[0] < since) state.sendTimes.shift();
  while (state.latencies.length && state.latencies[0][0] < since) state.latencies.shift();
  const times = state.sendTimes;
  let maxGap = 0;
  for (let i = 1; i < times.length; i++) maxGap = Math.max(maxGap, times[i] - times[i - 1]);
  if (times.length) maxGap = Math.max(maxGap, now - times[times.length - 1]);
  const sorted = state.latencies.map((l) => l[1]).sort((a, b) => a - b);
  const p95 = sorted.length ? sorted[Math.min(sorted.length - 1, Math.floor(0.95 * sorted.length))] : null;
  // Measured over the time frames have been going out, so a fresh connection is no "slow" one.
  const window = Math.min(STATS_WINDOW_MS, now - (state.sendingSince ?? now));
  const rateHz = window > 500 ? (times.length / window) * 1000 : null;
  return { rateHz, p95, maxGap, sending: times.length > 0 };
}

function renderInputStats() {
  const now = performance.now();
  // A watching tab still sends (the server spends the presses it counts, so that they do not
  // fire when it takes over), but nothing it sends drives the arm: no rate or latency to show.
  const watching = state.role === "viewer";
  const s = watching ? { rateHz: null, p95: null, maxGap: 0, sending: false } : inputStats(now);
  const rate = $("send-rate");
  const lat = $("latency");
  rate.textContent = watching ? "watching" : s.rateHz == null ? "—" : `${s.rateHz.toFixed(0)}/${SEND_HZ} Hz`;
  lat.textContent = s.p95 == null ? "—" : `${s.p95.toFixed(0)} ms`;
  rate.dataset.hz = s.rateHz == null ? "" : String(s.rateHz);
  lat.dataset.ms = s.p95 == null ? "" : String(s.p95);
  const problems = [];
  if (s.sending && s.rateHz != null && s.rateHz < RATE_WARN_FRACTION * SEND_HZ) problems.push(`input sent at ${s.rateHz.toFixed(0)} of ${SEND_HZ} frames/s`);
  if (s.sending && s.maxGap > GAP_WARN_MS) problems.push(`a ${s.maxGap.toFixed(0)} ms gap in the input`);
  if (s.p95 != null && s.p95 > LATENCY_WARN_MS) problems.push(`input-to-state latency ${s.p95.toFixed(0)} ms`);
  const warn = $("input-warn");
  warn.textContent = problems.length ? `Input degraded: ${problems.join(", ")} — the arm may respond late.` : "";
  warn.classList.toggle("hidden", problems.length === 0);
  $("input-stats").classList.toggle("bad", problems.length > 0);
}

// Drawing: only what the operator sees, at whatever rate the browser manages.
function draw() {
  const reason = pauseReason();
  if (reason) showBanner(reason.text, reason.bad);
  else if (state.latest && state.latest.estop) showBanner("E-stop latched — the arm holds still until the experimenter resets it.", true);
  else showBanner(null);

  // Only what changed is redrawn, and the figures five times a second: drawing shares the main
  // thread with the input clock.
  if (state.latest && state.latest !== state.drawn) {
    renderState(state.latest);
    state.drawn = state.latest;
  }
  const now = performance.now();
  if (now - (state.statsDrawnMs ?? 0) > 200) {
    renderInputStats();
    state.statsDrawnMs = now;
  }
  const inputKey = JSON.stringify([state.source, state.snapshot, state.pad && state.pad.id]);
  if (inputKey !== state.inputDrawn) {
    renderInput(state.snapshot, state.pad);
    state.inputDrawn = inputKey;
  }
  requestAnimationFrame(draw);
}

function showViewer(url) {
  const frameEl = $("viewer");
  frameEl.src = url;
  frameEl.classList.remove("hidden");
  $("map").classList.add("hidden");
  mapShown = false;
  $("view-note").textContent = "";
}

function showMapOnly(note) {
  $("viewer").classList.add("hidden");
  $("map").classList.remove("hidden");
  mapShown = true;
  $("view-note").textContent = note;
}

// The 3D view is served by this server behind the run's operator token: the page asks for a
// session (the token goes in a header, never into the frame's address) and frames it from the
// view's own origin (this host, another port: server/viewer/origin.py). A frame of the page's
// own origin would render in this page's process, and a software-rendered view there starved
// the input clock to 1-2 polls a second; another origin renders in another process, because
// this page is served with `Origin-Agent-Cluster: ?1`.
async function setupViewer() {
  const raw = params.get("viewer");
  if (raw) {
    try {
      const parsed = new URL(raw, location.href);
      // Only web pages may be framed: a javascript: or data: URL from a link is refused.
      if (parsed.protocol === "http:" || parsed.protocol === "https:") { showViewer(parsed.href); return; }
    } catch { /* fall through to the server's own view */ }
  }
  if (!window.RISO_VIEWER_PATH || !token) {
    showMapOnly("3D view not available: showing the top-down map.");
    return;
  }
  let session;
  try {
    const resp = await fetch(`${window.RISO_VIEWER_PATH}session`, {
      method: "POST", headers: { Authorization: `Bearer ${token}` }, credentials: "same-origin",
    });
    if (!resp.ok) throw new Error(`HTTP ${resp.status}`);
    session = await resp.json();
  } catch (err) {
    showMapOnly(`3D view unavailable (${err.message}): showing the top-down map.`);
    return;
  }
  if (!session.view_url) {
    // Never on this page's own origin (see above): the map keeps the input clock whole.
    showMapOnly("3D view not served on its own port: showing the top-down map.");
    return;
  }
  showViewer(session.view_url);
  const toggle = $("view-top");
  toggle.classList.remove("hidden");
  toggle.addEventListener("click", async () => {
    const top = toggle.getAttribute("aria-pressed") !== "true";
    const resp = await fetch(`${session.url}camera`, {
      method: "POST", headers: { "Content-Type": "application/json" },
      body: JSON.stringify({ top_down: top }), credentials: "same-origin",
    });
    if (resp.ok) toggle.setAttribute("aria-pressed", String(top));
  });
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
  $("conn").addEventListener("click", takeOver);
  setInterval(ping, PING_PERIOD_MS);
  state.nextSendMs = performance.now();
  setInterval(poll, POLL_MS);
  connect();
  requestAnimationFrame(draw);
}

main();
