// sylva farm dashboard: jobs, one job's live view, workers, submitting a scene.
// Talks only to this coordinator's /api (JSON, a session cookie); no libraries.
"use strict";

const $ = (sel) => document.querySelector(sel);
const views = ["jobs-view", "job-view", "workers-view", "submit-view"];
let session = null;
let poller = null;
let live = null; // the open job view: {id, es, layer, frame, tiles, ...}

// ---- helpers -------------------------------------------------------------------------------

async function api(path, options = {}) {
  const init = { credentials: "same-origin", ...options };
  if (options.json !== undefined) {
    init.method = options.method || "POST";
    init.headers = { "Content-Type": "application/json" };
    init.body = JSON.stringify(options.json);
  }
  const res = await fetch(path, init);
  if (res.status === 401 && path !== "/api/login") {
    showLogin("Your session ended; log in again.");
    throw new Error("not logged in");
  }
  return res;
}

async function apiJson(path, options) {
  const res = await api(path, options);
  let body = null;
  try { body = await res.json(); } catch (_) { body = null; }
  if (!res.ok) {
    const message = body && body.error ? body.error : `${res.status} ${res.statusText}`;
    const err = new Error(message);
    err.body = body;
    err.status = res.status;
    throw err;
  }
  return body;
}

function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") e.className = v;
    else if (k === "text") e.textContent = v;
    else if (k.startsWith("data-")) e.setAttribute(k, v);
    else e[k] = v;
  }
  for (const c of children) e.append(c);
  return e;
}

function seconds(s) {
  if (s === null || s === undefined || s < 0 || !isFinite(s)) return "—";
  if (s < 60) return `${s.toFixed(0)} s`;
  if (s < 3600) return `${Math.floor(s / 60)} min ${Math.round(s % 60)} s`;
  return `${Math.floor(s / 3600)} h ${Math.round((s % 3600) / 60)} min`;
}

function bytes(n) {
  if (!n) return "—";
  const units = ["B", "KiB", "MiB", "GiB", "TiB"];
  let i = 0;
  while (n >= 1024 && i < units.length - 1) { n /= 1024; i++; }
  return `${n.toFixed(i ? 1 : 0)} ${units[i]}`;
}

function bar(done, total) {
  const frac = total ? Math.min(1, done / total) : 0;
  const outer = el("span", { class: "bar" });
  const inner = el("span");
  inner.style.width = `${(frac * 100).toFixed(1)}%`;
  outer.append(inner);
  return outer;
}

function stateCell(state) {
  return el("td", { class: `state state-${state}`, text: state });
}

// ---- login ---------------------------------------------------------------------------------

function showLogin(message) {
  session = null;
  stopPolling();
  closeLive();
  $("#app").hidden = true;
  $("#nav").hidden = true;
  $("#logout").hidden = true;
  $("#who").textContent = "";
  $("#login").hidden = false;
  $("#login-error").textContent = message || "";
  document.title = "Log in · sylva farm";
  $("#token").focus();
}

function showApp(who) {
  session = who;
  $("#login").hidden = true;
  $("#app").hidden = false;
  $("#nav").hidden = false;
  $("#logout").hidden = who.open;
  $("#who").textContent = who.open ? "open farm (no tokens)" : `${who.name} (${who.role})`;
  route();
}

async function start() {
  const res = await fetch("/api/session", { credentials: "same-origin" });
  if (res.ok) showApp(await res.json());
  else showLogin("");
}

$("#login-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  $("#login-error").textContent = "";
  try {
    const who = await apiJson("/api/login", { json: { token: $("#token").value } });
    $("#token").value = "";
    showApp(who);
  } catch (e) {
    $("#login-error").textContent = e.message;
  }
});

$("#logout").addEventListener("click", async () => {
  await fetch("/api/logout", { method: "POST", credentials: "same-origin" });
  location.hash = "#/jobs";
  showLogin("Logged out.");
});

// ---- routing -------------------------------------------------------------------------------

function show(view) {
  for (const v of views) $(`#${v}`).hidden = v !== view;
  for (const a of document.querySelectorAll("nav a")) a.classList.remove("current");
}

function stopPolling() {
  if (poller) clearInterval(poller);
  poller = null;
}

function poll(fn, ms) {
  stopPolling();
  fn();
  poller = setInterval(fn, ms);
}

function route() {
  if (!session) return;
  const hash = location.hash || "#/jobs";
  const [, page, id] = hash.split("/");
  if (page !== "job") closeLive();
  if (page === "job" && id) {
    stopPolling();
    show("job-view");
    openJob(decodeURIComponent(id));
  } else if (page === "workers") {
    show("workers-view");
    $("#nav-workers").classList.add("current");
    document.title = "Workers · sylva farm";
    poll(loadWorkers, 2000);
  } else if (page === "submit") {
    stopPolling();
    show("submit-view");
    $("#nav-submit").classList.add("current");
    document.title = "Submit · sylva farm";
  } else {
    show("jobs-view");
    $("#nav-jobs").classList.add("current");
    document.title = "Jobs · sylva farm";
    poll(loadJobs, 2000);
  }
}
window.addEventListener("hashchange", route);

// ---- jobs ----------------------------------------------------------------------------------

function confirmDialog(text) {
  return new Promise((resolve) => {
    const d = $("#confirm");
    $("#confirm-text").textContent = text;
    const done = (answer) => {
      $("#confirm-yes").onclick = null;
      $("#confirm-no").onclick = null;
      d.close();
      resolve(answer);
    };
    $("#confirm-yes").onclick = () => done(true);
    $("#confirm-no").onclick = () => done(false);
    d.showModal();
  });
}

async function cancelJob(job) {
  const ok = await confirmDialog(`Cancel “${job.name || job.id}”? Its finished tiles are discarded.`);
  if (!ok) return;
  try {
    await apiJson(`/api/jobs/${encodeURIComponent(job.id)}/cancel`, { json: {} });
  } catch (e) {
    alert(`Could not cancel: ${e.message}`);
  }
  if (live && live.id === job.id) refreshJob();
  else loadJobs();
}

const openErrorLists = new Set(); // jobs whose failed-attempt list is unfolded

function errorsCell(job) {
  const td = el("td", { class: "wrap" });
  if (job.error) td.append(el("div", { class: "error", text: job.error }));
  if (job.errors && job.errors.length) {
    const d = el("details");
    d.open = openErrorLists.has(job.id);
    d.addEventListener("toggle", () => {
      if (d.open) openErrorLists.add(job.id);
      else openErrorLists.delete(job.id);
    });
    d.append(el("summary", { text: `${job.failed_attempts} failed attempt(s)` }));
    const ul = el("ul");
    for (const f of job.errors) {
      ul.append(el("li", { text: `${f.task} on ${f.worker} (${f.kind}): ${f.message}` }));
    }
    d.append(ul);
    td.append(d);
  } else if (!job.error) {
    td.textContent = job.failed_attempts ? `${job.failed_attempts}` : "—";
  }
  return td;
}

async function loadJobs() {
  let jobs;
  try { jobs = await apiJson("/api/jobs"); } catch (_) { return; }
  const body = $("#jobs-table tbody");
  body.replaceChildren();
  for (const j of jobs) {
    const tr = el("tr", { "data-job": j.id });
    const link = el("a", { class: "job-link", href: `#/job/${encodeURIComponent(j.id)}`, text: j.name || j.id });
    const name = el("td", {}, link);
    const tiles = el("td", {}, bar(j.tiles_done, j.tiles_total), `${j.tiles_done}/${j.tiles_total}`);
    const lighting = el("td", { text: j.lighting_total ? `${j.lighting_done}/${j.lighting_total}` : "—" });
    const actions = el("td");
    if (j.may_cancel) {
      const b = el("button", { class: "cancel danger small", text: "Cancel" });
      b.addEventListener("click", () => cancelJob(j));
      actions.append(b);
    }
    tr.append(name, el("td", { text: j.owner || "—" }), stateCell(j.state), tiles, lighting,
      el("td", { text: j.tiles_per_s ? j.tiles_per_s.toFixed(1) : "—" }),
      el("td", { text: j.state === "running" ? seconds(j.eta_s) : "—" }),
      errorsCell(j), actions);
    body.append(tr);
  }
  $("#jobs-empty").hidden = jobs.length > 0;
}

// ---- one job: the live view ----------------------------------------------------------------

function closeLive() {
  opening++;
  if (live && live.es) live.es.close();
  if (live && live.timer) clearInterval(live.timer);
  live = null;
}

function setFacts(j) {
  $("#job-title").textContent = j.name || j.id;
  document.title = `${j.name || j.id} · ${j.state} · sylva farm`;
  const state = $("#job-state");
  state.textContent = j.state;
  state.className = `state state-${j.state}`;
  $("#job-tiles").textContent = j.passes_per_tile > 1
    ? `${j.tiles_done}/${j.tiles_total} (passes ${j.passes_done}/${j.passes_total})`
    : `${j.tiles_done}/${j.tiles_total}`;
  $("#job-lighting").textContent = j.lighting_total ? `${j.lighting_done}/${j.lighting_total}` : "—";
  $("#job-rate").textContent = j.tiles_per_s ? j.tiles_per_s.toFixed(1) : "—";
  $("#job-eta").textContent = j.state === "running" ? seconds(j.eta_s) : "—";
  $("#job-elapsed").textContent = seconds(j.elapsed_s);
  const p = $("#job-progress");
  p.max = Math.max(1, j.tiles_total);
  p.value = j.tiles_done;
  const done = j.state === "done";
  const frame = live ? live.frame : 0;
  for (const [id, ext] of [["#download-png", "png"], ["#download-exr", "exr"]]) {
    const a = $(id);
    a.hidden = !done;
    a.href = `/api/jobs/${encodeURIComponent(j.id)}/image.${ext}?frame=${frame}`;
  }
  const cancel = $("#job-cancel");
  cancel.hidden = !j.may_cancel;
  cancel.onclick = () => cancelJob(j);
  if (j.error) $("#job-note").textContent = j.error;
}

function showErrors(j) {
  const box = $("#job-errors");
  box.replaceChildren();
  if (!j.errors || !j.errors.length) return;
  box.append(el("h2", { text: "Failed attempts" }));
  const ul = el("ul", { class: "errors" });
  for (const f of j.errors) ul.append(el("li", { text: `${f.task} on ${f.worker} (${f.kind}): ${f.message}` }));
  box.append(ul);
}

// The largest frame drawn on a canvas; larger jobs show their progress and downloads only.
const MAX_CANVAS_PIXELS = 4096 * 4096;

let opening = 0; // which openJob call is current: a later one (or leaving the view) wins

async function openJob(id) {
  closeLive();
  const mine = ++opening;
  let j;
  try { j = await apiJson(`/api/jobs/${encodeURIComponent(id)}?tiles=true&frame=0`); } catch (e) {
    if (mine !== opening) return;
    $("#job-title").textContent = "Job";
    $("#job-note").textContent = e.message;
    return;
  }
  if (mine !== opening || !location.hash.startsWith("#/job/")) return;
  live = { id, job: j, layer: $("#layer").value, frame: 0, tiles: new Map(), es: null, timer: null };
  $("#job-note").textContent = "";
  $("#job-errors").replaceChildren();
  const frames = $("#frame");
  frames.replaceChildren();
  for (let f = 0; f < j.frames_total; f++) frames.append(el("option", { value: `${f}`, text: `${f + 1}` }));
  $("#frame-label").hidden = j.frames_total <= 1;
  setFacts(j);
  showErrors(j);
  for (const t of j.tiles || []) {
    live.tiles.set(`${t[0]}:${t[1]}:${t[2]}`, { frame: t[0], x: t[1], y: t[2], w: t[3], h: t[4], s: t[5] });
  }
  const canvas = $("#job-canvas");
  const heat = $("#heat-canvas");
  const drawable = j.width * j.height <= MAX_CANVAS_PIXELS;
  $("#canvas-box").hidden = !drawable;
  if (!drawable) {
    $("#job-note").textContent = `A ${j.width}×${j.height} frame is too large to draw here; download it when done.`;
  }
  canvas.width = heat.width = drawable ? j.width : 1;
  canvas.height = heat.height = drawable ? j.height : 1;
  live.timer = setInterval(refreshJob, 3000);
  if (drawable) startStream();
}

function clearCanvas() {
  const c = $("#job-canvas");
  c.getContext("2d").clearRect(0, 0, c.width, c.height);
}

async function drawSnapshot() {
  if (!live) return;
  const { id, layer, frame } = live;
  const res = await api(`/api/jobs/${encodeURIComponent(id)}/layer.png?layer=${layer}&frame=${frame}`);
  if (!live || live.id !== id || live.layer !== layer || live.frame !== frame) return;
  if (!res.ok) {
    let msg = `${res.status}`;
    try { msg = (await res.json()).error; } catch (_) { /* not JSON */ }
    if (res.status !== 409 || !live.job || live.job.state !== "running") $("#job-note").textContent = msg;
    return;
  }
  const bitmap = await createImageBitmap(await res.blob());
  const ctx = $("#job-canvas").getContext("2d");
  if (live.job && live.job.state === "done") ctx.clearRect(0, 0, bitmap.width, bitmap.height);
  ctx.drawImage(bitmap, 0, 0);
  $("#job-canvas").dataset.drawn = `${layer}:${frame}:${live.job ? live.job.state : ""}`;
}

function startStream() {
  if (!live) return;
  if (live.es) live.es.close();
  clearCanvas();
  const { id, layer, frame } = live;
  const es = new EventSource(`/api/jobs/${encodeURIComponent(id)}/events?layer=${layer}&frame=${frame}`);
  live.es = es;
  const ctx = $("#job-canvas").getContext("2d");
  es.addEventListener("tile", (ev) => {
    if (!live || live.es !== es) return;
    const t = JSON.parse(ev.data);
    const raw = atob(t.rgba);
    const px = new Uint8ClampedArray(raw.length);
    for (let i = 0; i < raw.length; i++) px[i] = raw.charCodeAt(i);
    ctx.putImageData(new ImageData(px, t.w, t.h), t.x, t.y);
    if (live) {
      // A progressive tile comes once per pass with its time so far: the last one counts.
      live.tiles.set(`${t.frame}:${t.x}:${t.y}`, { frame: t.frame, x: t.x, y: t.y, w: t.w, h: t.h, s: t.s });
      if ($("#heatmap").checked) scheduleHeat();
    }
  });
  es.addEventListener("progress", (ev) => {
    if (!live) return;
    const j = JSON.parse(ev.data);
    Object.assign(live.job, j);
    setFacts(live.job);
  });
  es.addEventListener("resync", async () => {
    await drawSnapshot();
    await loadTileTimes();
    if ($("#heatmap").checked) drawHeat();
  });
  es.addEventListener("finished", async (ev) => {
    es.close();
    if (!live) return;
    Object.assign(live.job, JSON.parse(ev.data));
    setFacts(live.job);
    await refreshJob();
    if (live.job.state === "done") await drawSnapshot();
  });
  es.onerror = async () => {
    // A refused stream (no session, no such layer) closes for good: say why. A dropped one
    // reconnects by itself, and refreshJob keeps the facts current meanwhile.
    if (es.readyState !== EventSource.CLOSED || !live || live.es !== es) return;
    try {
      const res = await api(`/api/jobs/${encodeURIComponent(id)}/events?layer=${layer}&frame=${frame}`);
      if (!res.ok) $("#job-note").textContent = (await res.json()).error;
    } catch (_) { /* shown by api() */ }
  };
  // After (re)subscribing, so that no tile falls between the snapshot and the stream.
  es.addEventListener("open", () => drawSnapshot());
}

async function refreshJob() {
  if (!live) return;
  let j;
  try { j = await apiJson(`/api/jobs/${encodeURIComponent(live.id)}`); } catch (_) { return; }
  j.tiles = undefined;
  if (!live) return;
  const wasRunning = live.job.state === "running" || live.job.state === "finishing";
  live.job = j;
  setFacts(j);
  showErrors(j);
  if (wasRunning && j.state === "done") drawSnapshot();
  if (j.state !== "running" && j.state !== "finishing" && live.timer) {
    clearInterval(live.timer);
    live.timer = null;
  }
}

$("#layer").addEventListener("change", () => {
  if (!live) return;
  live.layer = $("#layer").value;
  startStream();
});
$("#frame").addEventListener("change", async () => {
  if (!live) return;
  live.frame = Number($("#frame").value);
  setFacts(live.job);
  startStream();
  await loadTileTimes();
  drawHeat();
});

// The finished tiles' times of the frame shown (once per frame, and after missed events).
async function loadTileTimes() {
  if (!live) return;
  const { id, frame } = live;
  let j;
  try { j = await apiJson(`/api/jobs/${encodeURIComponent(id)}?tiles=true&frame=${frame}`); } catch (_) { return; }
  if (!live || live.id !== id || live.frame !== frame) return;
  for (const t of j.tiles || []) {
    live.tiles.set(`${t[0]}:${t[1]}:${t[2]}`, { frame: t[0], x: t[1], y: t[2], w: t[3], h: t[4], s: t[5] });
  }
}

let heatPending = false;
function scheduleHeat() {
  if (heatPending) return;
  heatPending = true;
  setTimeout(() => { heatPending = false; drawHeat(); }, 250);
}

// Tile time as colour: dark blue (fastest) through yellow to red (slowest) over the canvas.
function drawHeat() {
  const heat = $("#heat-canvas");
  const on = $("#heatmap").checked && live;
  heat.hidden = !on;
  $("#heat-legend").hidden = !on;
  if (!on) return;
  const ctx = heat.getContext("2d");
  ctx.clearRect(0, 0, heat.width, heat.height);
  const tiles = [...live.tiles.values()].filter((t) => t.frame === live.frame);
  if (!tiles.length) { $("#heat-legend").textContent = "No tile has finished yet."; return; }
  let lo = Infinity, hi = 0;
  for (const t of tiles) { lo = Math.min(lo, t.s); hi = Math.max(hi, t.s); }
  for (const t of tiles) {
    const f = hi > lo ? (t.s - lo) / (hi - lo) : 0;
    const hue = 240 - 240 * f;
    ctx.fillStyle = `hsl(${hue}, 85%, 50%)`;
    ctx.fillRect(t.x, t.y, t.w, t.h);
  }
  $("#heat-legend").textContent =
    `Tile time from dispatch to result: blue ${lo.toFixed(3)} s … red ${hi.toFixed(3)} s (${tiles.length} tiles).`;
}
$("#heatmap").addEventListener("change", drawHeat);

// ---- workers -------------------------------------------------------------------------------

async function loadWorkers() {
  let workers;
  try { workers = await apiJson("/api/workers"); } catch (_) { return; }
  const body = $("#workers-table tbody");
  body.replaceChildren();
  for (const w of workers) {
    const tr = el("tr", { "data-worker": w.id });
    tr.append(
      el("td", { text: w.name || w.id }),
      el("td", { text: w.backend }),
      el("td", { text: w.adapter }),
      el("td", { text: w.cores ? `${w.cores}` : "—" }),
      el("td", { text: bytes(w.memory_bytes) }),
      stateCell(w.state),
      el("td", { class: "wrap", text: w.current_tasks.length ? w.current_tasks.join("; ") : "—" }),
      el("td", { text: `${w.tasks_done}` }),
      el("td", { text: `${w.tasks_failed}` }),
      el("td", { text: `${w.last_heartbeat_s.toFixed(1)} s ago` }),
    );
    body.append(tr);
  }
  $("#workers-empty").hidden = workers.length > 0;
}

// ---- submit --------------------------------------------------------------------------------

function showSceneErrors(errors) {
  const list = $("#submit-errors");
  list.replaceChildren();
  const lines = $("#scene-lines");
  lines.replaceChildren();
  lines.hidden = true;
  if (!errors || !errors.length) return;
  const byLine = new Map();
  for (const e of errors) {
    const where = e.line ? `line ${e.line}: ` : "";
    list.append(el("li", { class: "error-line", "data-line": e.line ? `${e.line}` : "", text: `${where}${e.message}` }));
    if (e.line) byLine.set(e.line, e.message);
  }
  if (!byLine.size) return;
  // The scene with each message beside its line.
  const text = $("#scene-text").value.split("\n");
  const first = Math.max(1, Math.min(...byLine.keys()) - 3);
  const last = Math.min(text.length, Math.max(...byLine.keys()) + 3);
  lines.start = first;
  for (let n = first; n <= last; n++) {
    const li = el("li", { text: text[n - 1] });
    if (byLine.has(n)) {
      li.classList.add("bad");
      li.append(el("span", { class: "beside", text: `← ${byLine.get(n)}` }));
    }
    lines.append(li);
  }
  lines.hidden = false;
}

$("#scene-file").addEventListener("change", async () => {
  const f = $("#scene-file").files[0];
  if (f) $("#scene-text").value = await f.text();
  if (f && !$("#submit-name").value) $("#submit-name").value = f.name.replace(/\.toml$/, "");
});

$("#check-button").addEventListener("click", async () => {
  $("#submit-status").textContent = "Checking…";
  try {
    const r = await apiJson("/api/check", { json: { scene: $("#scene-text").value } });
    $("#submit-status").textContent = r.ok ? `The scene is valid: ${r.summary}` : "The scene has errors:";
    showSceneErrors(r.errors);
  } catch (e) {
    $("#submit-status").textContent = e.message;
  }
});

function base64Of(buffer) {
  const bytes = new Uint8Array(buffer);
  let s = "";
  for (let i = 0; i < bytes.length; i += 0x8000) s += String.fromCharCode(...bytes.subarray(i, i + 0x8000));
  return btoa(s);
}

$("#submit-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  showSceneErrors([]);
  $("#submit-status").textContent = "Submitting…";
  // Each file goes under the path the scene spells for it (a quoted path ending in its name,
  // e.g. "meshes/oak.obj" for oak.obj), else under its own name.
  const quoted = [...$("#scene-text").value.matchAll(/"([^"\n]+)"/g)].map((m) => m[1]);
  const assets = {};
  for (const f of $("#asset-files").files) {
    const path = quoted.find((q) => q === f.name || q.endsWith(`/${f.name}`)) || f.name;
    assets[path] = base64Of(await f.arrayBuffer());
  }
  const request = {
    name: $("#submit-name").value,
    scene: $("#scene-text").value,
    assets,
    progressive: $("#submit-progressive").checked,
  };
  try {
    const r = await apiJson("/api/submit", { json: request });
    $("#submit-status").textContent = `Submitted ${r.job}.`;
    location.hash = `#/job/${encodeURIComponent(r.job)}`;
  } catch (e) {
    $("#submit-status").textContent = e.body && e.body.errors ? "The scene was refused:" : e.message;
    if (e.body && e.body.errors) showSceneErrors(e.body.errors);
  }
});

start();
