// lvmd view: the page. One EventSource on /events (a `state` snapshot, then `frame`s of what
// changed); everything drawn from that model. window.lvmdView exposes it and its counts (tests).
import { OrbitCamera, Geometry, Renderer, addSensor, addEllipsoid, addGrid, attachControls, verdictColour } from "./scene.js";
import { plotS0, plotTrajectory } from "./plots.js";

const $ = (id) => document.getElementById(id);
const STALE_FEED_S = 2.0; // no event for this long: the feed is marked stale
const CLEAR_POINT_S = 2.0; // a point not updated for this long is shown cleared (greyed)
const S0_SPAN_S = 60;

const model = { scene: null, points: {}, trails: {}, devices: [], diag: [], calib: null, feeds: {}, counters: {},
  waiting: "", site: null, server: null, settings: {} };
const view = window.lvmdView = {
  model, counts: { sensors: 0, ellipsoids: 0, points: 0, devices: 0, diag: 0 }, webgl: false, connected: false,
  states: 0, frames: 0, errors: [], selected: null,
  deviceState: (id) => { const r = model.devices.find((d) => d.id === id); return r ? r.state : null; },
  verdict: () => { const p = model.points[view.selected]; return p ? p.verdict : null; },
};
window.addEventListener("error", (e) => view.errors.push(String(e.message)));

const camera = new OrbitCamera();
const renderer = new Renderer($("gl"), $("overlay"));
view.webgl = renderer.webgl;
let dirty = true, fitted = false, lastMessage = 0, serverSkew = 0;
let needsDraw = true, plotsDirty = true, lastPlot = 0; // draw only what changed: a software GL is slow
const pointAt = {}; // target → local time (ms) its newest point was made, as well as we know
const s0Series = {}; // target → [[t_s, s0, verdict]]
const stateSince = {}; // device → [state, local ms]

// -- the feed -----------------------------------------------------------------------------------------
let source = null;
function connect() {
  source = new EventSource("/events");
  source.addEventListener("state", (e) => { applyState(JSON.parse(e.data)); });
  source.addEventListener("frame", (e) => { applyFrame(JSON.parse(e.data)); });
  source.onopen = () => { view.connected = true; };
  source.onerror = () => {
    view.connected = false;
    updateConnection();
    if (source.readyState === EventSource.CLOSED) setTimeout(connect, 2000); // else it retries by itself
  };
}

function seen(serverT) { lastMessage = performance.now(); serverSkew = Date.now() / 1000 - serverT; view.connected = true; }

function applyState(s) {
  seen(s.t);
  view.states += 1;
  Object.assign(model, { scene: s.scene, points: s.points || {}, trails: s.trails || {}, devices: s.devices || [],
    diag: s.diag || [], calib: s.calibration, feeds: s.feeds || {}, counters: s.counters || {}, waiting: s.waiting,
    site: s.site, server: s.server, settings: s.settings || {} });
  if (s.settings && s.settings.k && !view.kSet) { $("k").value = s.settings.k; view.kSet = true; }
  const now = performance.now();
  for (const [t, p] of Object.entries(model.points)) {
    pointAt[t] = now - 1000 * Math.max(0, s.t - p.t_ns / 1e9);
    pushS0(t, p, s.t);
  }
  if (model.scene && !fitted) { camera.fit(model.scene.bounds); fitted = true; }
  refreshAll();
}

function applyFrame(f) {
  seen(f.t);
  view.frames += 1;
  const now = performance.now();
  for (const [t, p] of Object.entries(f.points || {})) {
    model.points[t] = p; pointAt[t] = now; pushS0(t, p, f.t);
  }
  for (const [t, xyz] of Object.entries(f.trail || {})) {
    const tr = (model.trails[t] = model.trails[t] || []);
    tr.push(xyz); if (tr.length > 300) tr.shift();
  }
  if (f.devices) model.devices = f.devices;
  if (f.diag) { // a line the snapshot already had is skipped (numbered by the server)
    const last = model.diag.length ? model.diag[model.diag.length - 1].n : 0;
    model.diag.push(...f.diag.filter((d) => d.n > last));
    if (model.diag.length > 200) model.diag.splice(0, model.diag.length - 200);
  }
  if (f.calibration !== undefined) model.calib = f.calibration;
  model.feeds = f.feeds || model.feeds; model.counters = f.counters || model.counters; model.server = f.server || model.server;
  if (f.waiting !== undefined) model.waiting = f.waiting;
  if (f.scene) { // the site's config came after this page did
    model.scene = f.scene; model.site = f.site;
    if (!fitted) { camera.fit(f.scene.bounds); fitted = true; }
    refreshAll();
  }
  if (Object.keys(f.points || {}).length || f.devices) dirty = true;
  if (Object.keys(f.points || {}).length) plotsDirty = true;
  refreshPanels(f);
}

function pushS0(t, p, serverT) {
  const s = (s0Series[t] = s0Series[t] || []);
  s.push([serverT, p.s0 === undefined ? null : p.s0, p.verdict]);
  while (s.length && serverT - s[0][0] > S0_SPAN_S) s.shift();
}

// -- panels ---------------------------------------------------------------------------------------------
function refreshAll() { $("site-name").textContent = model.site || "…"; refreshPanels({}, true); dirty = true; }

// `full`: redraw every panel from the model (a snapshot, a new scene); else what frame `f` changed
function refreshPanels(f, full = false) {
  refreshSelect();
  refreshTip();
  if (full || f.devices) refreshDevices();
  refreshDiag(full);
  refreshCalib();
}

function refreshSelect() {
  const sel = $("tip-select"), names = Object.keys(model.points).sort();
  const tips = (model.scene && model.scene.tips) || [];
  const order = [...tips.filter((t) => names.includes(t)), ...names.filter((t) => !tips.includes(t))];
  if (sel.options.length !== order.length || [...sel.options].some((o, i) => o.value !== order[i])) {
    const keep = view.selected;
    sel.replaceChildren(...order.map((t) => new Option(t + (tips.includes(t) ? " (tip)" : ""), t)));
    view.selected = order.includes(keep) ? keep : order[0] || null;
    if (view.selected) sel.value = view.selected;
  }
}

const mm = (v) => (v === null || v === undefined ? "—" : v.toFixed(2));

function refreshTip() {
  const p = model.points[view.selected], vd = $("verdict");
  $("plot-target").textContent = view.selected || "—";
  if (!p) { vd.className = "verdict verdict-none"; vd.textContent = "no point"; return; }
  vd.className = `verdict verdict-${p.verdict}`;
  vd.textContent = p.verdict;
  const x = p.x_mm;
  $("bx").textContent = mm(x && x[0]); $("by").textContent = mm(x && x[1]); $("bz").textContent = mm(x && x[2]);
  $("bu").textContent = mm(p.U_mm);
  $("tip-checks").replaceChildren(...p.failed.map((c) => {
    const el = document.createElement("div");
    el.className = c.warning ? "warnonly" : "";
    const stat = typeof c.statistic === "number" ? ` ${c.statistic.toPrecision(3)}` : "";
    const thr = typeof c.threshold === "number" ? ` (threshold ${c.threshold.toPrecision(3)})` : "";
    el.textContent = `${c.warning ? "warning" : "failed"}: ${c.name}${stat}${thr}`;
    return el;
  }));
  refreshDeviation(p);
}

function refreshDeviation(p) {
  const n = ["nx", "ny", "nz"].map((id) => $(id).value), out = $("deviation");
  if (n.some((v) => v === "") || !p || !p.x_mm) { out.textContent = "type a nominal point to see the deviation"; out.className = "deviation muted"; return; }
  const d = p.x_mm.map((v, i) => v - Number(n[i])), r = Math.hypot(...d);
  const within = p.U_mm !== null && r <= p.U_mm;
  out.textContent = `Δ = (${d.map((v) => v.toFixed(2)).join(", ")}) mm   |Δ| = ${r.toFixed(2)} mm ` +
    (p.U_mm === null ? "" : within ? "≤ U" : "> U");
  out.className = `deviation ${within ? "" : "st-lost"}`;
}

function age(s) { return s === null || s === undefined ? "—" : s < 1 ? `${(s * 1000).toFixed(0)} ms` : `${s.toFixed(1)} s`; }
function since(ns) { return ns ? new Date(ns / 1e6).toLocaleTimeString() : "—"; }

function refreshDevices() {
  const body = $("devices").tBodies[0], now = performance.now();
  view.counts.devices = model.devices.length;
  body.replaceChildren(...model.devices.map((d) => {
    const tr = document.createElement("tr");
    tr.dataset.device = d.id; tr.dataset.state = d.state;
    const prev = stateSince[d.id];
    if (!prev || prev[0] !== d.state) stateSince[d.id] = [d.state, now];
    const clk = d.clock ? `${(d.clock.drift_ppm ?? 0).toFixed(1)} ppm ± ${((d.clock.u_s ?? 0) * 1e6).toFixed(0)} µs` : "—";
    const cells = [d.id, null, age(d.data_age_s ?? d.status_age_s),
      d.rate_hz === null || d.rate_hz === undefined ? "—" : `${Number(d.rate_hz).toFixed(1)} Hz`, clk,
      since(d.since_ns), d.driver || "—", d.transport || "—"];
    cells.forEach((c, i) => {
      const td = document.createElement("td");
      if (i === 1) { td.className = `st st-${d.state}`; td.dataset.role = "state"; }
      else td.textContent = c;
      if (i === 7) td.title = c;
      tr.appendChild(td);
    });
    return tr;
  }));
  tickDevices();
}

function tickDevices() { // "connected for 12 s": seconds in that state, as gpsd's webgps shows
  const now = performance.now();
  for (const tr of $("devices").tBodies[0].rows) {
    const s = stateSince[tr.dataset.device];
    const td = tr.querySelector("[data-role=state]");
    if (s && td) td.textContent = `${s[0]} ${((now - s[1]) / 1000).toFixed(0)} s`;
  }
}

let diagShown = 0;
function refreshDiag(full) {
  const ul = $("diag");
  if (full) { ul.replaceChildren(); diagShown = 0; }
  if (diagShown > model.diag.length) diagShown = 0;
  for (const d of model.diag.slice(diagShown)) {
    const li = document.createElement("li");
    li.className = d.level;
    li.textContent = `${new Date(d.t * 1000).toLocaleTimeString()} ${d.scope}: ${d.text}`;
    ul.prepend(li);
  }
  diagShown = model.diag.length;
  while (ul.children.length > 200) ul.lastChild.remove();
  view.counts.diag = ul.children.length;
  const c = model.counters;
  $("diag-count").textContent = c.rejected || c.degraded ? `${c.rejected} rejected, ${c.degraded || 0} degraded point(s) so far` : "";
}

function refreshCalib() {
  const c = model.calib, panel = $("calib-panel");
  panel.hidden = !c;
  if (!c) return;
  const st = c.current ? `station ${c.current.id}: hold still, ${c.current.seconds_left.toFixed(0)} s left. ` : "";
  $("calib-summary").textContent = `${st}${c.stations_done}/${c.stations_total} station(s) captured; ` +
    (c.s0 === null || c.s0 === undefined ? "not solved yet" : `s0 = ${c.s0.toFixed(3)}`) +
    (c.undetermined && c.undetermined.length ? `; still undetermined: ${c.undetermined.join(", ")}` : "; every sensor determined");
  const t = c.threshold || 2;
  $("calib-sensors").tBodies[0].replaceChildren(...Object.entries(c.m_per_dof || {}).map(([s, r]) => {
    const tr = document.createElement("tr"), bar = document.createElement("div");
    bar.className = r >= t ? "bar" : "bar low"; bar.style.width = `${Math.min(100, (100 * r) / t)}px`;
    const a = document.createElement("td"), b = document.createElement("td"), d = document.createElement("td");
    a.textContent = s; b.textContent = r.toFixed(2); d.appendChild(bar); tr.append(a, b, d);
    return tr;
  }));
}

function updateConnection() {
  const el = $("conn"), quiet = (performance.now() - lastMessage) / 1000;
  if (!view.connected) { el.className = "ind ind-bad"; el.textContent = "feed lost: reconnecting…"; }
  else if (quiet > STALE_FEED_S) { el.className = "ind ind-wait"; el.textContent = `feed stale: ${quiet.toFixed(0)} s`; }
  else { el.className = "ind ind-ok"; el.textContent = "live"; }
  const local = lastMessage ? (performance.now() - lastMessage) / 1000 : 0;
  const names = ["status", "obs", "points", "diag", "calibration"];
  const cfg = document.createElement("span"); // fetched once, not a stream: there or not
  cfg.className = `feed ${model.scene ? "" : "none"}`;
  cfg.textContent = model.scene ? "config ✓" : "config none yet";
  $("feeds").replaceChildren(cfg, ...names.filter((n) => n !== "calibration" || model.feeds[n] !== undefined).map((n) => {
    const span = document.createElement("span"), a = model.feeds[n];
    const total = a === undefined ? null : a + local;
    const flows = n === "status" || n === "obs" || n === "points"; // diagnostics come when something happens
    span.className = `feed ${!flows ? "" : total === null ? "none" : total > 3 ? "stale" : ""}`;
    span.textContent = `${n} ${total === null ? "none yet" : age(total)}`;
    return span;
  }));
}

function sceneMessage() {
  if (!view.connected && !model.scene) return "no connection to lvmd view yet…";
  if (!view.connected) return "lost the feed from lvmd view: reconnecting (the scene shows the last data)";
  if (!model.scene) return model.waiting || "waiting for the site's config";
  if (!view.counts.sensors) return "the site has no sensor with a pose to draw";
  if (!Object.keys(model.points).length) {
    return model.feeds.obs === undefined ? "no observations and no points yet: are the devices and `lvmd run` up?"
      : "observations arrive, no points yet: is a fusion node (`lvmd run`) up?";
  }
  return "";
}

// -- the scene ---------------------------------------------------------------------------------------------
function build() {
  const g = new Geometry(), sc = model.scene;
  const k = Number($("k").value) || 2, ex = Number($("exag").value) || 1;
  const devState = Object.fromEntries(model.devices.map((d) => [d.id, d.state]));
  let nS = 0, nE = 0, nP = 0;
  const byState = { connected: 0, stale: 0, lost: 0, unknown: 0 };
  if (sc) {
    addGrid(g, sc.bounds);
    const [lo, hi] = sc.bounds, len = Math.max(0.2, 0.08 * Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]));
    for (const s of sc.sensors) {
      const states = s.devices.map((d) => devState[d] || "unknown");
      const st = ["connected", "stale", "lost"].find((x) => states.includes(x)) || "unknown";
      addSensor(g, s, st, len); nS += 1; byState[st] += 1;
    }
    for (const pr of sc.probes) {
      const a = model.points[pr.targets[0]], v = model.points[pr.tip];
      if (a && a.x && v && v.x) g.line(a.x, v.x, [0.7, 0.7, 0.8]);
    }
  }
  if ($("show-trails").checked) {
    for (const tr of Object.values(model.trails)) g.poly(tr.map((p) => p.slice(0, 3)), [0.35, 0.55, 0.85], false);
  }
  for (const [t, p] of Object.entries(model.points)) {
    if (!p.x) continue;
    const c = verdictColour(p.verdict);
    g.point(p.x, c); g.label(p.x, t, "target"); nP += 1;
    if (p.axes) { addEllipsoid(g, p.x, p.axes, k * ex, c); nE += 1; }
  }
  Object.assign(view.counts, { sensors: nS, ellipsoids: nE, points: nP });
  view.sensorStates = byState;
  $("legend").innerHTML = "";
  const parts = [["#3ecf6e", "connected / accepted"], ["#f0b429", "stale / degraded"], ["#ef4e4e", "lost / rejected"], ["#8593a3", "unknown"]];
  for (const [c, t] of parts) {
    const sw = document.createElement("span"); sw.className = "sw"; sw.style.background = c;
    $("legend").append(sw, t);
  }
  $("legend").append(`   ·   ellipsoids: k = ${k}, drawn ×${ex}   ·   ${renderer.webgl ? "WebGL" : "WebGL is not available here: a 2D projection"}`);
  return g;
}

function draw() {
  if (dirty) { view.geometry = build(); dirty = false; needsDraw = true; }
  if (needsDraw) { renderer.draw(view.geometry, camera); needsDraw = false; view.draws = (view.draws || 0) + 1; }
}

function loop() {
  draw();
  if (plotsDirty || performance.now() - lastPlot > 1000) { drawPlots(); plotsDirty = false; lastPlot = performance.now(); }
  setTimeout(() => requestAnimationFrame(loop), 33);
}
function drawPlots() {
  const t = view.selected;
  plotS0($("plot-s0"), s0Series[t] || [], Date.now() / 1000 - serverSkew, S0_SPAN_S);
  plotTrajectory($("plot-traj"), model.trails[t]);
}

function tick() { // ages and staleness between frames
  updateConnection();
  const msg = sceneMessage();
  $("scene-msg").textContent = msg;
  $("scene-msg").hidden = !msg;
  tickDevices();
  const t = view.selected, big = document.querySelector(".big");
  if (t && pointAt[t] !== undefined) {
    const a = (performance.now() - pointAt[t]) / 1000;
    big.classList.toggle("cleared", a > CLEAR_POINT_S);
    $("tip-age").textContent = a > CLEAR_POINT_S ? `no update for ${a.toFixed(0)} s` : `${age(a)} ago`;
  }
}

document.querySelectorAll("[data-view]").forEach((b) => b.addEventListener("click", () => { camera.preset(b.dataset.view); needsDraw = true; }));
for (const id of ["k", "exag", "show-trails"]) $(id).addEventListener("input", () => { dirty = true; });
for (const id of ["nx", "ny", "nz"]) $(id).addEventListener("input", () => refreshDeviation(model.points[view.selected]));
$("tip-select").addEventListener("change", (e) => { view.selected = e.target.value; refreshTip(); plotsDirty = true; });
attachControls($("overlay"), camera, () => { needsDraw = true; });
window.addEventListener("resize", () => { dirty = true; });

connect();
setInterval(tick, 250);
loop();
