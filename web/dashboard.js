// The experimenter dashboard: studies, the roster, runs (live, coded, simulated) and results.
//
// Everything goes through the REST API of CONTRACTS.md §3 with the admin bearer token, which is
// asked for once and kept in sessionStorage (gone when the browser tab closes).

const TOKEN_KEY = "riso.adminToken";
const RUN_TOKENS_KEY = "riso.operatorTokens";
const STATE_POLL_MS = 500;
const RUN_POLL_MS = 1500;
const METRIC_LABELS = {
  success: "Success rate",
  grasp_time_s: "Grasp time (s)",
  grasp_distance_m: "Grasp distance (m)",
  input_time_s: "Input time (s)",
};
const EXPORTS = ["runs", "trials", "samples"].flatMap((kind) => ["csv", "json", "parquet"].map((fmt) => ({ kind, fmt })));

const $ = (id) => document.getElementById(id);

const ui = {
  token: sessionStorage.getItem(TOKEN_KEY),
  studies: [],
  study: null,
  participants: [],
  runsById: new Map(),
  run: null,
  statePoll: null,
  runPoll: null,
  busy: false,
  editingTrial: null,
  figureUrls: [],
  scene: null,  // the station's table and bin (GET /api/scene), from sign-in on
};

// ------------------------------------------------------------------------------------------------
// REST

class ApiError extends Error {
  constructor(status, detail) {
    super(typeof detail === "string" ? detail : JSON.stringify(detail));
    this.status = status;
  }
}

async function api(method, path, body) {
  const headers = { Authorization: `Bearer ${ui.token}` };
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const res = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  if (res.status === 401) {
    signOut("The admin token was refused; enter it again.");
    throw new ApiError(401, "unauthorised");
  }
  const text = await res.text();
  const data = text ? JSON.parse(text) : null;
  if (!res.ok) throw new ApiError(res.status, data && data.detail !== undefined ? data.detail : res.statusText);
  return data;
}

// Downloads need the bearer header, which a plain link cannot send: fetch, then save the blob.
async function download(path, filename) {
  const res = await fetch(path, { headers: { Authorization: `Bearer ${ui.token}` } });
  if (!res.ok) throw new ApiError(res.status, res.statusText);
  const url = URL.createObjectURL(await res.blob());
  const a = document.createElement("a");
  a.href = url;
  a.download = filename;
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10_000);
}

function say(text, kind = "ok") {
  const el = $("message");
  el.textContent = text;
  el.className = `notice ${kind}`;
  el.classList.toggle("hidden", !text);
}

async function guarded(fn) {
  try {
    await fn();
  } catch (err) {
    if (!(err instanceof ApiError && err.status === 401)) say(err.message || String(err), "error");
  }
}

// ------------------------------------------------------------------------------------------------
// Sign-in

function signOut(reason) {
  sessionStorage.removeItem(TOKEN_KEY);
  ui.token = null;
  stopPolling();
  hideView();
  $("app").classList.add("hidden");
  $("gate").classList.remove("hidden");
  const err = $("gate-error");
  err.textContent = reason || "";
  err.classList.toggle("hidden", !reason);
  $("gate-token").focus();
}

async function signIn(token) {
  ui.token = token;
  const res = await fetch("/api/studies", { headers: { Authorization: `Bearer ${token}` } });
  if (!res.ok) {
    signOut(res.status === 401 ? "That token is not the admin token." : `Server error ${res.status}.`);
    return;
  }
  sessionStorage.setItem(TOKEN_KEY, token);
  $("gate").classList.add("hidden");
  $("app").classList.remove("hidden");
  ui.studies = await res.json();
  ui.scene = await api("GET", "/api/scene");
  renderStudies();
  // A reload (or a restored tab) comes back to the study and run it showed: the address keeps
  // them (#study=ID&run=ID), so the run panel of a live run is never lost to an F5.
  const kept = new URLSearchParams(location.hash.slice(1));
  const keptStudy = ui.studies.find((s) => String(s.id) === kept.get("study"));
  const study = keptStudy ?? ui.studies[ui.studies.length - 1];
  if (study) await selectStudy(study.id);
  const keptRun = Number(kept.get("run"));
  if (keptStudy && Number.isInteger(keptRun) && keptRun > 0) {
    try {
      await openRun(keptRun);
    } catch (e) {
      if (!(e instanceof ApiError && e.status === 404)) throw e;
      say(`Run #${keptRun} in the address does not exist (any more).`, "error");
    }
  }
  pollLoop();
}

function rememberView() {
  const parts = [];
  if (ui.study) parts.push(`study=${ui.study.id}`);
  if (ui.run) parts.push(`run=${ui.run.id}`);
  history.replaceState(null, "", `${location.pathname}${location.search}${parts.length ? `#${parts.join("&")}` : ""}`);
}

// ------------------------------------------------------------------------------------------------
// Studies and roster

function renderStudies() {
  const list = $("study-list");
  list.replaceChildren();
  if (!ui.studies.length) {
    const li = document.createElement("li");
    li.className = "muted";
    li.textContent = "No studies yet.";
    list.append(li);
  }
  for (const s of ui.studies) {
    const li = document.createElement("li");
    const b = document.createElement("button");
    b.type = "button";
    b.setAttribute("aria-current", String(ui.study && ui.study.id === s.id));
    b.innerHTML = `<span></span><span class="muted"></span>`;
    // Two studies may share a name: the id and creation date tell them apart.
    b.children[0].textContent = s.name;
    const created = s.created_at ? parseTime(s.created_at).toISOString().slice(0, 10) : "";
    b.children[1].textContent = `#${s.id}${created ? ` · ${created}` : ""} · ${s.participants} p.`;
    b.title = `${s.name} — study #${s.id}${created ? `, created ${created}` : ""}`;
    b.addEventListener("click", () => guarded(() => selectStudy(s.id)));
    li.append(b);
    list.append(li);
  }
}

async function selectStudy(id) {
  ui.study = await api("GET", `/api/studies/${id}`);
  $("study-title").textContent = `· ${ui.study.name}`;
  $("study-protocol-info").textContent = `${ui.study.protocol} · ${ui.study.objects.length} objects · α ${ui.study.alpha} · β ${ui.study.beta}`;
  $("no-study").classList.add("hidden");
  $("roster-panel").classList.remove("hidden");
  $("results-panel").classList.remove("hidden");
  renderStudies();
  rememberView();
  await refreshRoster();
  await refreshResults();
}

async function refreshRoster() {
  if (!ui.study) return;
  ui.participants = await api("GET", `/api/studies/${ui.study.id}/participants`);
  // A participant only lists run ids; the roster shows each run's condition and status too.
  const ids = ui.participants.flatMap((p) => p.runs);
  const runs = await Promise.all(ids.map((id) => api("GET", `/api/runs/${id}`)));
  for (const r of runs) ui.runsById.set(r.id, r);
  renderRoster();
}

const cap = (s) => (s ? s[0].toUpperCase() + s.slice(1) : "");

function renderRoster() {
  const body = $("roster").tBodies[0];
  body.replaceChildren();
  if (!ui.participants.length) {
    const tr = body.insertRow();
    const td = tr.insertCell();
    td.colSpan = 5;
    td.className = "muted";
    td.textContent = "No participants yet: add one with a pseudonymous code.";
  }
  for (const p of ui.participants) {
    const tr = body.insertRow();
    tr.dataset.code = p.code;
    tr.insertCell().textContent = p.code;
    const order = tr.insertCell();
    order.className = "order";
    order.textContent = p.condition_order.map(cap).join(" → ");
    const runsCell = tr.insertCell();
    const chips = document.createElement("div");
    chips.className = "chips";
    for (const id of p.runs) {
      const r = ui.runsById.get(id);
      const chip = document.createElement("button");
      chip.type = "button";
      chip.className = `chip ${r ? r.status : ""}`;
      chip.textContent = r ? `#${id} ${r.condition} · ${r.status}${r.station ? ` · ${r.station}` : ""}${r.data_complete === false ? " · incomplete" : ""}` : `#${id}`;
      chip.addEventListener("click", () => guarded(() => openRun(id)));
      chips.append(chip);
    }
    if (!p.runs.length) chips.textContent = "—";
    runsCell.append(chips);
    const next = tr.insertCell();
    next.className = "cond";
    next.textContent = p.next_condition ?? "done";
    const act = tr.insertCell();
    // The server refuses a participant's next run while one is still ready or running (409).
    const openRunOf = p.runs.map((id) => ui.runsById.get(id)).find((r) => r && ["ready", "running"].includes(r.status));
    if (p.next_condition && openRunOf) {
      act.className = "muted";
      act.textContent = `run #${openRunOf.id} is ${openRunOf.status}`;
    } else if (p.next_condition) {
      const b = document.createElement("button");
      b.type = "button";
      b.className = "small";
      b.textContent = `Create ${p.next_condition} run`;
      b.addEventListener("click", () => guarded(() => createRun(p)));
      act.append(b);
    }
  }
}

function keepToken(run) {
  // The server shows an operator token only once (or when re-issued); keep it for this session.
  const tokens = JSON.parse(sessionStorage.getItem(RUN_TOKENS_KEY) || "{}");
  tokens[run.id] = run.operator_token;
  sessionStorage.setItem(RUN_TOKENS_KEY, JSON.stringify(tokens));
}

async function createRun(p) {
  const run = await api("POST", `/api/participants/${p.id}/runs`, { condition: p.next_condition });
  keepToken(run);
  say(`Run #${run.id} (${run.condition}) created for ${p.code}.`);
  await refreshRoster();
  await openRun(run.id);
}

// ------------------------------------------------------------------------------------------------
// The run panel

async function openRun(id) {
  ui.run = await api("GET", `/api/runs/${id}`);
  rememberView();
  $("run-panel").classList.remove("hidden");
  renderRun();
  renderSheet();
  startPolling();
  $("run-panel").scrollIntoView({ block: "start", behavior: "instant" });
}

function operatorToken(runId) {
  return JSON.parse(sessionStorage.getItem(RUN_TOKENS_KEY) || "{}")[runId] ?? null;
}

function parseTime(s) {
  if (!s) return null;
  // SQLite hands back naive timestamps; the server writes UTC.
  return new Date(/[zZ]|[+-]\d\d:?\d\d$/.test(s) ? s : `${s}Z`);
}

function clock(seconds) {
  if (seconds == null || !Number.isFinite(seconds)) return "—";
  const m = Math.floor(seconds / 60);
  const s = Math.floor(seconds % 60);
  return `${m}:${String(s).padStart(2, "0")}`;
}

function runElapsed(run) {
  const start = parseTime(run.started_at);
  if (!start) return null;
  const end = parseTime(run.finished_at) ?? new Date();
  return (end - start) / 1000;
}

// Only a live running run is on the robot: a simulated one runs on its own simulator and ends
// by itself.
function onRobot(run) {
  return run.status === "running" && !run.simulated;
}

function renderRun() {
  const run = ui.run;
  if (!run) return;
  $("run-title").textContent = `Run #${run.id}`;
  const status = $("run-status");
  status.textContent = run.status;
  status.className = `pill ${run.status === "finished" ? "ok" : run.status === "running" ? "warn" : run.status === "ready" ? "warn" : "bad"}`;
  $("run-participant").textContent = run.participant;
  // Only the condition is capitalised: the station's name is shown exactly as RISO_STATION set it.
  const condition = document.createElement("span");
  condition.className = "cond";
  condition.textContent = run.condition;
  $("run-condition").replaceChildren(condition, (run.station ? ` · station ${run.station}` : "") +
    (run.data_complete === false ? ` · INCOMPLETE: ticks ${run.gaps.filter((g) => g.kind === "lost").map((g) => `${g.first_tick}–${g.last_tick}`).join(", ")} missing` : ""));
  const token = operatorToken(run.id);
  const open = run.status === "ready" || run.status === "running";
  $("run-token").textContent = token ?? (open ? "not in this browser: press “New console link”" : "— (run closed)");
  const link = $("run-console");
  if (token) {
    link.href = `/console?token=${encodeURIComponent(token)}`;
    link.textContent = "Open console ↗";
  } else {
    link.removeAttribute("href");
    link.textContent = "—";
  }
  $("copy-console").classList.toggle("hidden", !token || !open);
  $("new-link").classList.toggle("hidden", !open);
  $("new-link").disabled = ui.busy;
  $("run-restart").classList.toggle("hidden", !(run.status === "interrupted" || run.status === "aborted"));
  $("run-restart").disabled = ui.busy;
  const ready = run.status === "ready";
  // The server refuses to finish or abort a run while it is simulated (409).
  $("run-start").disabled = ui.busy || !(ready || run.status === "interrupted");
  $("run-finish").disabled = ui.busy || !onRobot(run);
  $("run-abort").disabled = ui.busy || !onRobot(run);
  $("run-simulate").disabled = ui.busy || !ready;

  const current = run.trials.find((t) => t.ended_t_s == null);
  const elapsed = runElapsed(run);
  $("live-trial").textContent = `${Math.min(run.next_object_index + (current ? 1 : 0), run.n_objects)} / ${run.n_objects}`;
  // The object is known only once it is lifted; before that the trial has no object yet.
  $("live-object").textContent = !current ? "—" : current.object
    ? (current.grasp ? `${current.object} (${current.grasp})` : current.object) : "not yet lifted";
  $("live-run-time").textContent = clock(elapsed);
  // A simulated run's trials are timed on the simulator's clock, not the wall clock since the
  // run started: the difference would mean nothing (it went negative).
  $("live-trial-time").textContent = current && elapsed != null && !run.simulated
    ? clock(elapsed - current.started_t_s) : "—";
  renderTrials(run.trials);
}

function outcome(success, reason) {
  const span = document.createElement("span");
  if (success == null) {
    span.className = "muted";
    span.textContent = "pending";
  } else {
    span.className = success ? "outcome-ok" : "outcome-bad";
    span.textContent = success ? "✓ success" : `✗ ${reason || "failure"}`;
  }
  return span;
}

function renderTrials(trials) {
  const body = $("trials").tBodies[0];
  body.replaceChildren();
  if (!trials.length) {
    const td = body.insertRow().insertCell();
    td.colSpan = 8;
    td.className = "muted";
    td.textContent = "No trials yet.";
    return;
  }
  for (const t of trials) {
    const tr = body.insertRow();
    tr.insertCell().textContent = String(t.index + 1);
    tr.insertCell().textContent = t.object;
    const grasp = tr.insertCell();
    const truth = t.grasp || "—";
    grasp.textContent = t.inferred_grasp && t.inferred_grasp !== t.grasp ? `${truth} (inferred ${t.inferred_grasp})` : truth;
    const dur = tr.insertCell();
    dur.className = "num";
    dur.textContent = t.duration_s == null ? "—" : t.duration_s.toFixed(1);
    tr.insertCell().append(outcome(t.auto_success, t.auto_failure_reason));
    const coded = tr.insertCell();
    if (t.coded_success == null) coded.textContent = "—";
    else coded.append(outcome(t.coded_success, t.coded_failure_reason));
    tr.insertCell().textContent = t.note ?? "";
    const act = tr.insertCell();
    if (t.ended_t_s != null) {
      const confirm = document.createElement("button");
      confirm.type = "button";
      confirm.className = "small";
      confirm.textContent = "Confirm";
      confirm.disabled = t.auto_success == null;
      confirm.addEventListener("click", () => guarded(() => codeTrial(t.id, {
        success: t.auto_success, failure_reason: t.auto_failure_reason ?? undefined,
      })));
      const override = document.createElement("button");
      override.type = "button";
      override.className = "small";
      override.textContent = "Override…";
      override.addEventListener("click", () => openOverride(t));
      act.className = "actions-cell";
      act.append(confirm, override);
    }
  }
}

async function codeTrial(trialId, body) {
  // Fields left out are left unchanged by the server, so only the ones given are sent.
  const clean = Object.fromEntries(Object.entries(body).filter(([, v]) => v !== undefined));
  await api("PATCH", `/api/trials/${trialId}`, clean);
  await refreshRun();
  say("Trial coded.");
}

function openOverride(t) {
  ui.editingTrial = t;
  $("override-title").textContent = `Code trial ${t.index + 1}: ${t.object}`;
  $("override-success").value = String(t.success ?? t.auto_success ?? true);
  $("override-reason").value = t.failure_reason ?? "";
  $("override-note").value = t.note ?? "";
  $("override-dialog").showModal();
}

async function refreshRun() {
  if (!ui.run) return;
  ui.run = await api("GET", `/api/runs/${ui.run.id}`);
  renderRun();
}

function showNotLoaded() {
  for (const id of ["live-force", "live-pressure", "live-mode"]) $(id).textContent = "—";
  $("live-robot").textContent = "not loaded";
}

async function refreshState() {
  if (!ui.run) return;
  try {
    // Asking for the state of a run not on the robot would be refused (409) twice a second,
    // each refusal an error in the browser's console.
    if (!onRobot(ui.run)) {
      showNotLoaded();
      return;
    }
    const s = await api("GET", `/api/runs/${ui.run.id}/state`);
    $("live-force").textContent = `${s.force_n.toFixed(1)} N`;
    $("live-pressure").textContent = `${s.pressure_psi.toFixed(1)} / ${s.pressure_setpoint_psi.toFixed(1)} psi`;
    $("live-mode").textContent = `${cap(s.mode)} · α ${s.alpha.toFixed(2)}`;
    $("live-robot").textContent = s.estop ? "E-STOP" : s.input_fresh ? "driven" : "holding";
  } catch (err) {
    // 409: the run is not the one loaded on the robot (it just ended, or another run is).
    if (err instanceof ApiError && err.status === 409) {
      showNotLoaded();
    } else {
      throw err;
    }
  } finally {
    // The run clock ticks between run polls.
    $("live-run-time").textContent = clock(runElapsed(ui.run));
  }
}

function startPolling() {
  stopPolling();
  ui.statePoll = setInterval(() => guarded(refreshState), STATE_POLL_MS);
  ui.runPoll = setInterval(() => {
    if (ui.run && ["running", "ready"].includes(ui.run.status) && !ui.busy) guarded(refreshRun);
  }, RUN_POLL_MS);
  guarded(refreshState);
}

function stopPolling() {
  clearInterval(ui.statePoll);
  clearInterval(ui.runPoll);
}

async function pollLoop() {
  try {
    const l = await api("GET", "/api/loop");
    const el = $("loop-status");
    const alerts = l.alerts || [];
    el.textContent = (l.estop ? "robot: E-STOP" : `robot: ${l.run_id ? `run #${l.run_id} ${l.run_status}` : "idle"}`) +
      (l.station ? ` · ${l.station}` : "") + (alerts.length ? ` · STORAGE: ${alerts.join("; ")}` : "");
    el.className = `pill ${l.estop || alerts.length ? "bad" : l.run_status === "running" ? "ok" : "warn"}`;
  } catch {
    // The loop status is a convenience; the next poll tries again.
  }
  if (ui.token) setTimeout(pollLoop, 1000);
}

async function lifecycle(action, verb) {
  ui.busy = true;
  renderRun();
  try {
    ui.run = await api("POST", `/api/runs/${ui.run.id}/${action}`);
    say(`Run #${ui.run.id} ${verb}.`);
  } finally {
    ui.busy = false;
    renderRun();
  }
  await refreshRoster();
  if (action !== "start") await refreshResults();
}

async function simulate() {
  ui.busy = true;
  renderRun();
  const progress = $("sim-progress");
  progress.classList.remove("hidden");
  const t0 = performance.now();
  const tick = () => { $("sim-text").textContent = `Simulating run… ${((performance.now() - t0) / 1000).toFixed(0)} s (usually 10–30 s)`; };
  tick();
  const timer = setInterval(tick, 500);
  try {
    ui.run = await api("POST", `/api/runs/${ui.run.id}/simulate`);
    say(`Run #${ui.run.id} simulated: ${Math.round((ui.run.metrics.success ?? 0) * 100)} % success.`);
  } finally {
    clearInterval(timer);
    progress.classList.add("hidden");
    ui.busy = false;
    renderRun();
  }
  await refreshRoster();
  await refreshResults();
}

// ------------------------------------------------------------------------------------------------
// Setup sheet: where each object goes, as a top-down map and a table of coordinates.

// The table and the bin are the station's (GET /api/scene: riso_control/scene.py), fetched once
// at sign-in, so that the sheet is drawn from what the runs use, never from a copy here.
function area(a) {
  return { xMin: a.x_min_m, xMax: a.x_max_m, yMin: a.y_min_m, yMax: a.y_max_m };
}

function sheetSvg(layout, grasps, scene) {
  const TABLE = area(scene.table);
  const BIN = area(scene.bin);
  // Drawn as the experimenter sees it standing behind the robot: x (forward) up, y (left) left.
  // The drawing keeps a margin for the axis labels, so nothing is clipped or drawn over: x is
  // labelled on the left edge, y along the bottom, every 10 cm, and the grid runs both ways so
  // that either coordinate can be measured off the sheet with a ruler.
  const pad = 0.04;
  // The drawing spans the robot base (x = 0), the table and the bin, wherever the bin stands.
  const x0 = Math.min(-0.1, TABLE.xMin, BIN.xMin), x1 = Math.max(TABLE.xMax, BIN.xMax) + pad;
  const y0 = Math.min(TABLE.yMin, BIN.yMin) - pad, y1 = Math.max(TABLE.yMax, BIN.yMax) + pad;
  const ML = 58, MB = 44, MT = 14, MR = 14;          // margins for the labels [px]
  const W = 520, H = Math.round(W * (x1 - x0) / (y1 - y0));
  const px = (x, y) => [ML + ((y1 - y) / (y1 - y0)) * W, MT + ((x1 - x) / (x1 - x0)) * H];
  const box = (b, cls) => {
    const [ax, ay] = px(b.xMax, b.yMax);
    const [bx, by] = px(b.xMin, b.yMin);
    return `<rect class="${cls}" x="${ax}" y="${ay}" width="${bx - ax}" height="${by - ay}"/>`;
  };
  const out = [
    `<svg viewBox="0 0 ${ML + W + MR} ${MT + H + MB}" role="img" aria-label="Top-down map of the table with numbered object positions, a 10 cm grid labelled in x and y" xmlns="http://www.w3.org/2000/svg">`,
    "<style>.t{fill:#f3efe6;stroke:#7b6f5a;stroke-width:2}.b{fill:#efe7fb;stroke:#7a56b8;stroke-width:2}",
    ".o{fill:#1f5fbf}.o.soft{fill:#c25e00}.n{font:bold 11px sans-serif;fill:#fff;text-anchor:middle;dominant-baseline:central}",
    ".l{font:12px sans-serif;fill:#333}.ax{font:bold 12px sans-serif;fill:#333}.g{stroke:#bbb;stroke-width:1}.g0{stroke:#777;stroke-width:1.5}</style>",
    box(TABLE, "t"), box(BIN, "b"),
  ];
  const [left] = px(0, y1);
  const [right] = px(0, y0);
  const [, top] = px(x1, 0);
  const [, bottom] = px(x0, 0);
  const steps = (lo, hi) => {
    const out = [];
    for (let k = Math.ceil(lo * 10 - 1e-9); k <= Math.floor(hi * 10 + 1e-9); k++) out.push(k / 10);
    return out;
  };
  // x: horizontal lines, labelled in the left margin.
  for (const x of steps(x0, x1)) {
    const [, y] = px(x, 0);
    out.push(`<line class="${x === 0 ? "g0" : "g"}" x1="${left}" y1="${y}" x2="${right}" y2="${y}"/>`);
    out.push(`<text class="l" x="${ML - 6}" y="${y + 4}" text-anchor="end">${x.toFixed(1)}</text>`);
  }
  // y: vertical lines, labelled below the drawing.
  for (const y of steps(y0, y1)) {
    const [x] = px(0, y);
    out.push(`<line class="${y === 0 ? "g0" : "g"}" x1="${x}" y1="${top}" x2="${x}" y2="${bottom}"/>`);
    out.push(`<text class="l" x="${x}" y="${bottom + 15}" text-anchor="middle">${y.toFixed(1)}</text>`);
  }
  out.push(`<text class="ax" x="0" y="0" text-anchor="middle" transform="translate(14 ${MT + H / 2}) rotate(-90)">x (m), forward →</text>`);
  out.push(`<text class="ax" x="${ML + W / 2}" y="${bottom + 34}" text-anchor="middle">← y (m), to the robot's left</text>`);
  const [bx, by] = px(0, 0);
  out.push(`<circle cx="${bx}" cy="${by}" r="14" fill="#9aa5b4"/><text class="l" x="${bx + 18}" y="${by + 4}">robot base (0, 0)</text>`);
  const [cx, cy] = px((BIN.xMin + BIN.xMax) / 2, (BIN.yMin + BIN.yMax) / 2);
  out.push(`<text class="ax" x="${cx}" y="${cy + 4}" text-anchor="middle">bin</text>`);
  layout.forEach((p, i) => {
    const [ox, oy] = px(p.x_m, p.y_m);
    out.push(`<circle class="o ${grasps[p.name] === "soft" ? "soft" : ""}" cx="${ox}" cy="${oy}" r="10"/><text class="n" x="${ox}" y="${oy}">${i + 1}</text>`);
  });
  out.push("</svg>");
  return out.join("");
}

function renderSheet() {
  const run = ui.run;
  const grasps = Object.fromEntries((ui.study?.objects ?? []).map((o) => [o.name, o.grasp]));
  const rows = run.layout.map((p, i) => {
    const yaw = (p.yaw_rad * 180) / Math.PI;
    return `<tr><td class="num">${i + 1}</td><td>${esc(p.name)}</td><td>${esc(grasps[p.name] ?? "")}</td>`
      + `<td class="num">${(p.x_m * 100).toFixed(1)}</td><td class="num">${(p.y_m * 100).toFixed(1)}</td><td class="num">${yaw.toFixed(0)}°</td></tr>`;
  }).join("");
  const html = `<div class="sheet">${sheetSvg(run.layout, grasps, ui.scene)}
    <div><p class="muted">Run #${run.id} · ${esc(run.participant)} · ${esc(run.condition)} · seed ${run.seed}.
    Base frame: x forward from the robot base, y to its left, in cm.</p>
    <table><thead><tr><th class="num">#</th><th>Object</th><th>Grasp</th><th class="num">x (cm)</th><th class="num">y (cm)</th><th class="num">yaw</th></tr></thead>
    <tbody>${rows}</tbody></table></div></div>`;
  $("sheet").innerHTML = html;
}

function esc(s) {
  return String(s).replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" })[c]);
}

function printSheet() {
  const root = $("print-root");
  root.innerHTML = `<h1>Setup sheet · ${esc(ui.study?.name ?? "")}</h1>${$("sheet").innerHTML}`;
  document.body.classList.add("print-sheet");
  window.print();
  document.body.classList.remove("print-sheet");
}

// ------------------------------------------------------------------------------------------------
// Results

function num(v, digits = 3) {
  return v == null || !Number.isFinite(v) ? "—" : Number(v).toFixed(digits);
}

function pValue(p) {
  if (p == null) return "—";
  return p < 0.001 ? "< 0.001" : p.toFixed(3);
}

async function refreshResults() {
  if (!ui.study) return;
  const r = await api("GET", `/api/studies/${ui.study.id}/results`);
  const conds = r.conditions;
  const partial = r.partial ?? [];
  const code = r.provenance?.code?.git_commit ?? r.provenance?.code?.package_version;
  $("results-info").textContent = `${r.participants} participant(s) with both conditions finished`
    + (partial.length ? ` · ${partial.length} partial (left out of the paired tests)` : "")
    + (code ? ` · code ${String(code).slice(0, 10)}` : "");
  const pbox = $("results-partial");
  pbox.replaceChildren();
  pbox.classList.toggle("hidden", partial.length === 0);
  if (partial.length) {
    const h = document.createElement("strong");
    h.textContent = "Partial participants, not in the paired tests: ";
    pbox.append(h);
    const ul = document.createElement("ul");
    for (const p of partial) {
      const li = document.createElement("li");
      li.dataset.participant = p.participant;
      li.textContent = `${p.participant} (partial) — ${p.reason}`;
      ul.append(li);
    }
    pbox.append(ul);
  }

  const po = $("per-object");
  po.tHead.innerHTML = `<tr><th>Object</th><th>Grasp</th>${conds.map((c) => `<th class="num cond">${esc(c)}</th>`).join("")}</tr>`;
  po.tBodies[0].innerHTML = r.objects.map((o) => `<tr><td>${esc(o.name)}</td><td>${esc(o.grasp)}</td>${conds.map((c) => {
    const v = r.per_object_success?.[c]?.[o.name];
    return `<td class="num">${v == null ? "—" : `${Math.round(v * 100)} %`}</td>`;
  }).join("")}</tr>`).join("");

  // The sign convention: t, d_z and the interval are of the difference the analysis names.
  const anyMetric = Object.values(r.metrics)[0] ?? {};
  const diff = (anyMetric.diff ?? `${conds[0]} - ${conds[1]}`).replace(" - ", " − ");
  $("sign-note").textContent = `t, dz and the 95 % CI are of ${diff} (paired, per participant): a positive value means ${diff.split(" − ")[0]} is higher. Normality: Shapiro–Wilk p of the differences; Wilcoxon signed-rank p as the test that does not assume it; n for 80 % power at the observed dz.`;
  const mt = $("metrics");
  mt.tHead.innerHTML = `<tr><th>Metric</th>${conds.map((c) => `<th class="num cond">${esc(c)}</th>`).join("")}<th class="num" title="${esc(diff)}">t <span class="sign">(${esc(diff)})</span></th><th class="num">df</th><th class="num">p</th><th class="num">d<sub>z</sub> <span class="sign">(${esc(diff)})</span></th><th class="num">95 % CI</th><th class="num" title="Shapiro–Wilk p of the paired differences">Shapiro p</th><th class="num" title="Wilcoxon signed-rank test">Wilcoxon p</th><th class="num" title="participants for 80 % power at the observed dz">n for 80 %</th></tr>`;
  mt.tBodies[0].innerHTML = Object.entries(r.metrics).map(([name, m]) => {
    const cells = conds.map((c) => {
      const s = m[c] ?? {};
      return `<td class="num">${num(s.mean)} ± ${num(s.se)}</td>`;
    }).join("");
    const ci = Array.isArray(m.ci95) ? `[${num(m.ci95[0], 2)}, ${num(m.ci95[1], 2)}]` : "—";
    const power = m.n_for_80_power == null ? "—" : String(m.n_for_80_power);
    return `<tr data-metric="${esc(name)}"><td>${esc(METRIC_LABELS[name] ?? name)}</td>${cells}<td class="num">${num(m.t, 2)}</td><td class="num">${m.df ?? "—"}</td><td class="num">${pValue(m.p)}</td><td class="num">${num(m.dz, 2)}</td><td class="num">${ci}</td><td class="num" data-stat="shapiro">${pValue(m.shapiro_p)}</td><td class="num" data-stat="wilcoxon">${pValue(m.wilcoxon?.p)}</td><td class="num" data-stat="power">${power}</td></tr>`;
  }).join("");

  await loadFigures();
}

async function loadFigures() {
  // SVGs are shown through <img> from a blob, so nothing in them can run script on this page.
  for (const url of ui.figureUrls) URL.revokeObjectURL(url);
  ui.figureUrls = [];
  for (const [kind, id] of [["metrics", "fig-metrics"], ["per_object", "fig-per-object"]]) {
    const res = await fetch(`/api/studies/${ui.study.id}/figures/${kind}.svg`, { headers: { Authorization: `Bearer ${ui.token}` } });
    if (!res.ok) continue;
    const url = URL.createObjectURL(await res.blob());
    ui.figureUrls.push(url);
    $(id).src = url;
  }
}

function renderDownloads() {
  const box = $("downloads");
  for (const { kind, fmt } of EXPORTS) {
    const b = document.createElement("button");
    b.type = "button";
    b.textContent = `${cap(kind)} · ${fmt.toUpperCase()}`;
    b.addEventListener("click", () => guarded(async () => {
      b.disabled = true;
      try {
        await download(`/api/studies/${ui.study.id}/export/${kind}.${fmt}`, `study${ui.study.id}_${kind}.${fmt}`);
      } finally {
        b.disabled = false;
      }
    }));
    box.append(b);
  }
}

// ------------------------------------------------------------------------------------------------
// The 3D view: the admin's own session (POST /viewer/session with the admin token), so viser
// gives this browser the Replay panel; operators' sessions never get it. The frame comes from
// the view's own origin (server/viewer/origin.py): this page is served with
// `Origin-Agent-Cluster: ?1`, so the view renders in another process and a software-rendered
// view cannot stall the dashboard's polling and buttons (the e-stop among them).

async function showView() {
  const toggle = $("view-toggle");
  toggle.disabled = true;
  try {
    const res = await fetch("/viewer/session", {
      method: "POST", headers: { Authorization: `Bearer ${ui.token}` }, credentials: "same-origin",
    });
    if (!res.ok) {
      const detail = (await res.json().catch(() => ({}))).detail;
      throw new ApiError(res.status, res.status === 503 ? "the 3D view is not running on this server" : detail || res.statusText);
    }
    const session = await res.json();
    if (!session.view_url) throw new ApiError(503, "the 3D view is not served on its own port");
    $("dash-viewer").src = session.view_url;
    // A tab of its own (its own process anyway) on this origin's session page.
    $("view-tab").href = session.url;
    $("view-tab").classList.remove("hidden");
    $("dash-view").classList.remove("hidden");
    $("view-status").textContent = "live · Replay in the view's panel";
    toggle.textContent = "Hide 3D view";
    toggle.setAttribute("aria-expanded", "true");
  } catch (err) {
    $("view-status").textContent = `3D view unavailable: ${err.message}`;
  } finally {
    toggle.disabled = false;
  }
}

function hideView() {
  // Unloading the frame stops its rendering and closes its socket.
  $("dash-viewer").removeAttribute("src");
  $("dash-view").classList.add("hidden");
  $("view-tab").classList.add("hidden");
  $("view-status").textContent = "live arm and belief; Replay for finished runs";
  $("view-toggle").textContent = "Show 3D view";
  $("view-toggle").setAttribute("aria-expanded", "false");
}

// ------------------------------------------------------------------------------------------------
// Wiring

function main() {
  renderDownloads();
  $("gate-form").addEventListener("submit", (e) => {
    e.preventDefault();
    guarded(() => signIn($("gate-token").value.trim()));
  });
  $("sign-out").addEventListener("click", () => signOut(""));
  $("view-toggle").addEventListener("click", () => {
    if ($("view-toggle").getAttribute("aria-expanded") === "true") hideView();
    else guarded(showView);
  });
  $("study-form").addEventListener("submit", (e) => {
    e.preventDefault();
    guarded(async () => {
      const s = await api("POST", "/api/studies", { name: $("study-name").value.trim(), protocol: $("study-protocol").value });
      $("study-name").value = "";
      ui.studies = await api("GET", "/api/studies");
      await selectStudy(s.id);
      say(`Study “${s.name}” created.`);
    });
  });
  $("participant-form").addEventListener("submit", (e) => {
    e.preventDefault();
    guarded(async () => {
      const p = await api("POST", `/api/studies/${ui.study.id}/participants`, { code: $("participant-code").value.trim() });
      $("participant-code").value = "";
      await refreshRoster();
      ui.studies = await api("GET", "/api/studies");
      renderStudies();
      say(`${p.code} added: ${p.condition_order.join(" → ")}.`);
    });
  });
  $("run-start").addEventListener("click", () => guarded(() => lifecycle("start", "started")));
  $("run-finish").addEventListener("click", () => guarded(() => lifecycle("finish", "finished")));
  $("run-abort").addEventListener("click", () => guarded(() => {
    if (!confirm("Abort this run? It is kept, marked aborted.")) return Promise.resolve();
    return lifecycle("abort", "aborted");
  }));
  const estop = () => guarded(async () => { await api("POST", "/api/estop", { source: "dashboard" }); say("E-stop latched.", "error"); });
  $("run-estop").addEventListener("click", estop);
  $("estop-all").addEventListener("click", estop);
  $("run-reset").addEventListener("click", () => guarded(async () => { await api("POST", "/api/estop/reset"); say("E-stop reset."); }));
  $("run-simulate").addEventListener("click", () => guarded(simulate));
  $("new-link").addEventListener("click", () => guarded(async () => {
    if (operatorToken(ui.run.id) && !confirm("Issue a new console link? The current link stops working.")) return;
    const run = await api("POST", `/api/runs/${ui.run.id}/operator-token`);
    keepToken(run);
    ui.run = run;
    renderRun();
    say(`New console link for run #${run.id}: the old link no longer works.`);
  }));
  $("run-restart").addEventListener("click", () => guarded(async () => {
    if (!confirm("Restart: a fresh run of the same condition replaces this one (kept on record).")) return;
    const run = await api("POST", `/api/runs/${ui.run.id}/restart`);
    keepToken(run);
    say(`Run #${run.id} replaces run #${ui.run.id}.`);
    await refreshRoster();
    await openRun(run.id);
  }));
  $("print-sheet").addEventListener("click", printSheet);
  $("copy-console").addEventListener("click", () => guarded(async () => {
    await navigator.clipboard.writeText($("run-console").href);
    say("Console link copied.");
  }));
  $("results-refresh").addEventListener("click", () => guarded(refreshResults));
  $("override-form").addEventListener("submit", (e) => {
    const t = ui.editingTrial;
    if (e.submitter?.value !== "save" || !t) return;
    const reason = $("override-reason").value.trim();
    const note = $("override-note").value.trim();
    guarded(() => codeTrial(t.id, {
      success: $("override-success").value === "true",
      failure_reason: reason || undefined,
      note: note || undefined,
    }));
  });

  if (ui.token) guarded(() => signIn(ui.token));
  else signOut("");
}

main();
