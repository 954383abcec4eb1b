// lidar-rainfall inspector page: threshold editor (with the training targets), "Suggest a tree"
// (model selection job and its leaderboard), model comparison, uncertainty-filter explorer, and
// the embedded viser 3D view. Plain JS over the JSON API (/docs); plotly.js is served by the
// app from the installed plotly package.
"use strict";

const ui = {};            // DOM elements by id
const page = {
  config: null, session: null, models: [], depth: 2, thresholds: [],
  compare: new Set(), filterModel: null, points: new Map(), scatterFor: null,
  targets: null,            // {train_mmh, val_mmh, set_points_mmh} of the editor's dataset
  view: null,               // where the 3D view is: GET /api/view's primary {recording, t_s, colouring}
  url: new URLSearchParams(location.search),   // the state the page was opened with
};
const BOUND_REL = 0.05, BOUND_FLOOR_MMH = 2.5;   // Fig. 1 error bounds: +-max(5 %, 2.5 mm/h)

// ---------------------------------------------------------------------------------- helpers
async function api(path, options = {}) {
  const opts = { headers: { "Content-Type": "application/json" }, ...options };
  let resp = await fetch(path, opts);
  let body = await resp.json().catch(() => ({}));
  // A feature build runs in the background: the server answers 202 {building: true}; ask again.
  // The model is being prepared at start-up: 503 {starting: true}; ask again.
  while ((resp.status === 202 && body.building) || (resp.status === 503 && body.starting)) {
    toast(body.detail || "building…");
    await new Promise((r) => setTimeout(r, 1000 * (body.retry_after_s || 2)));
    resp = await fetch(path, opts);
    body = await resp.json().catch(() => ({}));
  }
  if (!resp.ok) {
    const err = new Error(body.detail || `${resp.status} ${resp.statusText}`);
    err.status = resp.status;
    throw err;
  }
  return body;
}

// A model's warnings in a few words (the whole text is the label's title): the core's all-zero-features
// warning starts with its name (pipeline.ALL_ZERO_FEATURES); the other is the support warning.
function warningLabel(w) {
  return w.startsWith("all-zero features") ? "all-zero features" : "targets outside the support";
}

function toast(message) {
  ui.toast.textContent = message;
  ui.toast.hidden = false;
  clearTimeout(toast.timer);
  toast.timer = setTimeout(() => { ui.toast.hidden = true; }, 6000);
}

const fmt = (v, digits = 2) => (v === null || v === undefined || Number.isNaN(v)) ? "–" : Number(v).toFixed(digits);
const needed = depth => 2 ** depth - 1;
// The editor keeps thresholds ascending; the API takes the tree's level order. The arrangement is the
// core's (rainfall_core.model.tree.level_order_positions), served by /api/config, not restated here.
const levelOrder = (sorted, depth) => page.config.threshold_level_order[String(depth)].map(i => sorted[i]);
function debounce(fn, ms) { let t; return (...a) => { clearTimeout(t); t = setTimeout(() => fn(...a), ms); }; }
// Colours of the compared models (cards, retention curves, predictions over time).
const MODEL_COLOURS = ["#1565c0", "#c62828", "#2e7d32", "#ef6c00", "#6a1b9a", "#00838f", "#5d4037", "#ad1457"];
const modelColour = id => MODEL_COLOURS[Math.max(0, page.models.findIndex(m => m.id === id)) % MODEL_COLOURS.length];
// Kept by the filter: error probability below the cutoff (rainfall_core.evaluation.kept_by_cutoff).
const kept = (err, cutoff) => err < cutoff;

// ------------------------------------------------------------------- inputs checked at once
// The rule of a setting as /api/config serves it (rainfall_core.settings): "> 0 and <= 100 m".
function ruleText(p) {
  const parts = [];
  if (p.minimum !== null) parts.push(`${p.minimum_open ? ">" : ">="} ${p.minimum}`);
  if (p.maximum !== null) parts.push(`${p.maximum_open ? "<" : "<="} ${p.maximum}`);
  return parts.join(" and ") + (p.unit ? ` ${p.unit}` : "");
}
function ruleError(p, value, label) {
  if (!Number.isFinite(value)) return `${label}: give a number`;
  const low = p.minimum !== null && (p.minimum_open ? value <= p.minimum : value < p.minimum);
  const high = p.maximum !== null && (p.maximum_open ? value >= p.maximum : value > p.maximum);
  return low || high ? `${label} must be ${ruleText(p)}, got ${value}` : null;
}
// Every dataset input of the editor against its rule; marks the bad ones, says why under them and
// keeps Retrain, Suggest and the sweep from sending what the server would refuse. True if all are fine.
function checkInputs() {
  if (!page.config) return true;
  const P = page.config.settings.params, errors = [];
  const check = (el, message) => { el.classList.toggle("invalid", Boolean(message)); if (message) errors.push(message); };
  if (page.session) {
    const crop = Number(ui.crop.value), duration = Number(ui.duration.value);
    check(ui.crop, ruleError(P.crop_size_m, crop, "crop box"));
    let d = ruleError(P.duration_s, duration, "sampling");
    const frames = duration * page.session.frame_rate_hz;
    if (!d && Math.abs(frames - Math.round(frames)) > 1e-6)
      d = `sampling: ${duration} s is not a whole number of frames at ${page.session.frame_rate_hz} Hz`;
    check(ui.duration, d);
    for (const [id, key, label] of [["intensity-min", "intensity_min", "intensity min"], ["intensity-max", "intensity_max", "intensity max"]]) {
      const text = ui[id].value.trim();
      check(ui[id], text === "" ? null : ruleError(P[key], Number(text), label));
    }
    let boxes = null;
    try { parseBoxes(ui["exclude-boxes"].value); } catch (e) { boxes = e.message; }
    check(ui["exclude-boxes"], boxes);
  }
  ui["input-note"].textContent = errors.join("; ");
  const ok = errors.length === 0;
  ui.retrain.disabled = !ok || page.thresholds.length !== needed(page.depth);
  ui["tune-start"].disabled = !ok;
  return ok;
}
// The crop sweep's sizes against its bounds (/api/config crop_sweep) and the crop box's rule.
function sweepSizes() {
  const b = page.config.crop_sweep, rule = page.config.settings.params.crop_size_m, text = ui["sweep-sizes"].value;
  const sizes = text.split(/[ ,;]+/).filter(Boolean).map(Number);
  let error = null;
  if (!sizes.length) error = "sizes: give crop-box sides in m, e.g. 6, 8, 10";
  else if (sizes.length > b.max_sizes) error = `sizes: at most ${b.max_sizes} sizes, got ${sizes.length}`;
  else {
    const bad = sizes.filter(v => ruleError(rule, v, "size") !== null);
    if (bad.length) error = `sizes must be ${ruleText(rule)}, got ${bad.join(", ")}`;
  }
  ui["sweep-sizes"].classList.toggle("invalid", Boolean(error));
  ui["sweep-note"].textContent = error || "";
  ui["sweep-start"].disabled = Boolean(error);
  return error ? null : sizes;
}

// ------------------------------------------------------------------------ threshold editor
function setThresholds(values) {
  page.thresholds = [...new Set(values.map(Number).filter(v => Number.isFinite(v) && v > 0))].sort((a, b) => a - b);
  renderThresholds();
}

function barScale() {
  const maxTarget = page.targets && page.targets.train_mmh.length ? page.targets.train_mmh.at(-1) : 0;
  const top = Math.max(80, 1.25 * (page.thresholds.at(-1) || 0), 1.05 * maxTarget);
  return { top, x: v => 10 + (580 * v) / top, v: x => ((x - 10) * top) / 580 };
}

function renderThresholds() {
  const s = barScale(), svg = ui["threshold-bar"];
  const ns = "http://www.w3.org/2000/svg";
  svg.replaceChildren();
  const el = (tag, attrs, text) => {
    const e = document.createElementNS(ns, tag);
    for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
    if (text !== undefined) e.textContent = text;
    svg.appendChild(e);
    return e;
  };
  drawTargets(el, s);
  el("line", { x1: 10, x2: 590, y1: 40, y2: 40, stroke: "#888" });
  const step = s.top > 200 ? 50 : s.top > 100 ? 20 : 10;
  for (let v = 0; v <= s.top; v += step) {
    el("line", { x1: s.x(v), x2: s.x(v), y1: 37, y2: 43, stroke: "#888" });
    el("text", { x: s.x(v), y: 56, "font-size": 9, "text-anchor": "middle", fill: "#666" }, v);
  }
  page.thresholds.forEach((h, i) => {
    const g = el("g", { class: "marker", "data-index": i });
    const line = document.createElementNS(ns, "line");
    Object.entries({ x1: s.x(h), x2: s.x(h), y1: 12, y2: 40, stroke: "#1565c0", "stroke-width": 2 })
      .forEach(([k, v]) => line.setAttribute(k, v));
    const dot = document.createElementNS(ns, "circle");
    Object.entries({ cx: s.x(h), cy: 12, r: 6, fill: "#1565c0" }).forEach(([k, v]) => dot.setAttribute(k, v));
    const label = document.createElementNS(ns, "text");
    Object.entries({ x: s.x(h) + 8, y: 16, "font-size": 10, fill: "#1565c0" }).forEach(([k, v]) => label.setAttribute(k, v));
    label.textContent = `${h}`;
    g.append(line, dot, label);
    g.addEventListener("pointerdown", ev => startDrag(ev, i));
  });

  ui["threshold-list"].replaceChildren(...page.thresholds.map((h, i) => {
    const li = document.createElement("li");
    const input = document.createElement("input");
    Object.assign(input, { type: "number", min: "0.1", step: "0.5", value: h, className: "threshold-value" });
    input.dataset.index = i;
    input.addEventListener("change", () => {
      const next = [...page.thresholds];
      next[i] = Number(input.value);
      setThresholds(next);
    });
    const rm = document.createElement("button");
    Object.assign(rm, { type: "button", textContent: "×", title: "remove", className: "remove-threshold" });
    rm.addEventListener("click", () => setThresholds(page.thresholds.filter((_, j) => j !== i)));
    li.append(input, " mm/h", rm);
    return li;
  }));
  const n = needed(page.depth), have = page.thresholds.length;
  ui["threshold-note"].textContent = have === n ? "" :
    `depth ${page.depth} needs ${n} threshold${n === 1 ? "" : "s"}, ${have} given: ${have > n ? "remove" : "add"} ${Math.abs(n - have)}`;
  ui["targets-note"].textContent = targetsNote();
  ui.retrain.disabled = have !== n;
  checkInputs();
}

// Training targets behind the axis: a histogram (grey) and the segments' set points (orange), so
// thresholds can be put between the clusters of windows and no expert is left without data.
function drawTargets(el, s) {
  const t = page.targets;
  if (!t || !t.train_mmh.length) return;
  const bins = 96, width = s.top / bins, counts = new Array(bins).fill(0);
  for (const y of t.train_mmh) counts[Math.min(bins - 1, Math.floor(y / width))] += 1;
  const most = Math.max(...counts);
  counts.forEach((c, b) => {
    if (!c) return;
    const h = 26 * c / most;
    el("rect", { x: s.x(b * width), y: 40 - h, width: Math.max(1, s.x(width) - s.x(0) - 0.5), height: h,
                 fill: "#c5ccd4", class: "target-bin" });
  });
  for (const v of t.set_points_mmh) el("line", { x1: s.x(v), x2: s.x(v), y1: 40, y2: 47, stroke: "#ef6c00", "stroke-width": 2, class: "set-point" });
}

function targetsNote() {
  const t = page.targets;
  if (!t || !t.train_mmh.length) return "";
  const edges = [0, ...page.thresholds, Infinity];
  const per = edges.slice(0, -1).map((lo, i) => t.train_mmh.filter(y => y >= lo && y < edges[i + 1]).length);
  const empty = per.filter(c => c === 0).length;
  return `grey: training targets, orange: the ${t.set_points_mmh.length} segments' set points; ` +
    `training windows per expert range: ${per.join(" · ")}` +
    (empty ? ` (${empty} expert${empty > 1 ? "s" : ""} without data: untrained)` : "");
}

async function loadTargets() {
  if (!checkInputs()) return;  // a bad crop box or sampling: said at the input; the histogram stays
  const q = new URLSearchParams();
  if (page.session) {
    q.set("session_id", page.session.id);
    q.set("crop_size_m", ui.crop.value);
    q.set("duration_s", ui.duration.value);
  }
  try {
    page.targets = await api(`/api/targets?${q}`);
  } catch (e) {
    page.targets = null;
    toast(`training targets: ${e.message}`);
  }
  renderThresholds();
}

function startDrag(ev, i) {
  ev.preventDefault();
  ev.stopPropagation();
  const svg = ui["threshold-bar"], s = barScale();
  const toValue = e => {
    const r = svg.getBoundingClientRect();
    return Math.max(0.5, Math.round(s.v(((e.clientX - r.left) / r.width) * 600) * 2) / 2);
  };
  const move = e => { page.thresholds[i] = toValue(e); renderThresholdsDuringDrag(i); };
  const up = e => {
    window.removeEventListener("pointermove", move);
    window.removeEventListener("pointerup", up);
    page.thresholds[i] = toValue(e);
    setThresholds(page.thresholds);
  };
  window.addEventListener("pointermove", move);
  window.addEventListener("pointerup", up);
}

function renderThresholdsDuringDrag(i) {
  const s = barScale(), g = ui["threshold-bar"].querySelector(`g[data-index="${i}"]`);
  if (!g) return;
  const [line, dot, label] = g.children, h = page.thresholds[i];
  line.setAttribute("x1", s.x(h)); line.setAttribute("x2", s.x(h));
  dot.setAttribute("cx", s.x(h)); label.setAttribute("x", s.x(h) + 8); label.textContent = `${h}`;
}

function addThresholdFromBar(ev) {
  if (ev.target.closest(".marker")) return;
  const r = ui["threshold-bar"].getBoundingClientRect(), s = barScale();
  const v = Math.round(s.v(((ev.clientX - r.left) / r.width) * 600) * 2) / 2;
  if (v > 0) setThresholds([...page.thresholds, v]);
}

function loadDefaults() {
  const d = page.config.default_thresholds_mmh[String(page.depth)] || [];
  setThresholds(d);
}

// Poll a job until it is done or failed; onUpdate(job) after each answer.
async function pollJob(path, job, onUpdate) {
  while (job.status === "queued" || job.status === "running") {
    onUpdate(job);
    await new Promise(r => setTimeout(r, 300));
    job = await api(path(job));
  }
  onUpdate(job);
  return job;
}

function datasetBody() {
  return page.session ? { crop_size_m: Number(ui.crop.value), duration_s: Number(ui.duration.value), ...gateBody() } : {};
}

// ------------------------------------------------------------- exclusion boxes, intensity range
// The inputs hold the session's gate (its [features]); a request carries only what was changed, so
// an unchanged gate keeps the session's dataset (and its cached features).
function boxesText(boxes) { return boxes.map(b => b.join(" ")).join("; "); }

function parseBoxes(text) {
  const parts = text.split(";").map(t => t.trim()).filter(Boolean);
  return parts.map((part, i) => {
    const v = part.split(/[\s,]+/).filter(Boolean).map(Number);
    if (v.length !== 6 || v.some(x => !Number.isFinite(x)))
      throw new Error(`exclusion box ${i + 1}: give 6 numbers x_min y_min z_min x_max y_max z_max (m), got "${part}"`);
    return v;
  });
}

function showGate(g) {
  ui["exclude-boxes"].value = boxesText(g ? g.exclude_boxes : []);
  const r = g && g.intensity_range;
  ui["intensity-min"].value = r && Number.isFinite(r[0]) ? r[0] : "";
  ui["intensity-max"].value = r && Number.isFinite(r[1]) ? r[1] : "";
}

function gateBody() {  // throws Error naming the bad input
  const g = page.session && page.session.point_gate;
  if (!g) return {};
  const body = {};
  const boxes = parseBoxes(ui["exclude-boxes"].value);
  if (JSON.stringify(boxes) !== JSON.stringify(g.exclude_boxes)) body.exclude_boxes = boxes;
  const num = (el) => el.value.trim() === "" ? null : Number(el.value);
  const lo = num(ui["intensity-min"]), hi = num(ui["intensity-max"]);
  const cur = g.intensity_range || [null, null];
  if (lo !== cur[0] || hi !== cur[1]) {
    const p = page.config.settings.params;  // empty: the whole range of the sensor
    body.intensity_min = lo === null ? p.intensity_min.minimum : lo;
    body.intensity_max = hi === null ? p.intensity_max.maximum : hi;
  }
  return body;
}

// ------------------------------------------------------------------------ suggest a tree
async function suggestTree() {
  let body;
  try { body = { ...datasetBody(), metric: ui["tune-metric"].value }; } catch (e) { toast(e.message); return; }
  const budget = Number(ui["tune-budget"].value);
  if (budget > 0) body.budget_s = budget;
  ui["tune-start"].disabled = true;
  ui["tune-job"].hidden = false;
  ui["tune-status"].textContent = "submitting…";
  ui["tune-progress"].value = 0;
  try {
    let job = await api("/api/tune", { method: "POST", body: JSON.stringify(body) });
    job = await pollJob(j => `/api/tune/${j.id}`, job, j => {
      ui["tune-progress"].value = j.progress;
      ui["tune-status"].textContent = `${j.id}: ${j.stage} (${Math.round(100 * j.progress)} %)`;
    });
    if (job.status === "failed") {
      ui["tune-status"].textContent = `${job.id} failed: ${job.error}`;
      toast(`suggest a tree failed: ${job.error}`);
      return;
    }
    const f = job.folds;
    ui["tune-status"].textContent = `${job.id}: ${job.leaderboard.length} trees scored in ${fmt(job.elapsed_s, 1)} s, ` +
      `${f.n_folds} folds of whole ${f.kind} (${f.n_groups})${job.budget_hit ? ", budget reached" : ""}`;
    renderLeaderboard(job);
  } catch (e) {
    ui["tune-status"].textContent = `error: ${e.message}`;
    toast(e.message);
  } finally {
    ui["tune-start"].disabled = false;
  }
}

function renderLeaderboard(job) {
  const tbody = ui["tune-table"].querySelector("tbody");
  tbody.replaceChildren(...job.leaderboard.slice(0, 12).map(r => {
    const tr = document.createElement("tr");
    tr.dataset.rank = r.rank;
    if (r.rank === 1) tr.className = "best";
    const kept = r.retention_25 === null ? "–" : `${fmt(r.rmse_25_mmh)} (${fmt(100 * r.retention_25, 0)} %)`;
    tr.innerHTML = `<td>${r.rank}</td><td>${r.depth}</td><td>${r.thresholds_mmh.join(", ") || "–"}</td>
      <td>${r.degree}</td><td>${escapeHtml(r.prior_name)}</td><td>${escapeHtml(r.origin)}</td>` +
      (r.error ? `<td colspan="5" class="note">${escapeHtml(r.error)}</td><td></td>` :
       `<td class="num">${fmt(r.rmse_mmh)}</td><td class="num">${fmt(r.mae_mmh)}</td><td class="num">${fmt(r.lpd)}</td>
        <td class="num">${kept}</td><td class="num">${fmt(r.fit_s, 2)}</td>
        <td><button type="button" class="edit-row" title="load depth and thresholds into the editor">edit</button><button type="button" class="train-row primary">train</button></td>`);
    const edit = tr.querySelector(".edit-row");
    if (edit) edit.addEventListener("click", () => {
      page.depth = r.depth; ui.depth.value = String(r.depth); setThresholds(r.thresholds_mmh);
    });
    const train = tr.querySelector(".train-row");
    if (train) train.addEventListener("click", () => trainRow(job.id, r, train));
    return tr;
  }));
  ui["tune-table"].hidden = false;
}

async function trainRow(jobId, row, button) {
  button.disabled = true;
  const before = page.filterModel;
  try {
    let job = await api(`/api/tune/${jobId}/rows/${row.rank}/train`, { method: "POST",
      body: JSON.stringify({ activate: ui["tune-activate"].checked }) });
    job = await pollJob(j => `/api/jobs/${j.id}`, job, j => {
      ui["tune-status"].textContent = `training row ${row.rank}: ${j.stage} (${Math.round(100 * j.progress)} %)`;
    });
    if (job.status === "failed") { toast(`training failed: ${job.error}`); return; }
    ui["tune-status"].textContent = `row ${row.rank} trained: model ${job.model_id}`;
    page.compare = new Set([before, job.model_id].filter(Boolean));
    if (ui["tune-activate"].checked) page.filterModel = job.model_id;
    await loadModels();
  } catch (e) {
    toast(e.message);
  } finally {
    button.disabled = false;
  }
}

async function retrain() {
  const body = { depth: page.depth, thresholds: levelOrder(page.thresholds, page.depth), name: ui["model-name"].value.trim(),
                 activate: ui["activate-new"].checked };
  if (page.session) {
    body.crop_size_m = Number(ui.crop.value);
    body.duration_s = Number(ui.duration.value);
    try { Object.assign(body, gateBody()); } catch (e) { toast(e.message); return; }
  }
  ui.retrain.disabled = true;
  ui.job.hidden = false;
  ui["job-status"].textContent = "submitting…";
  ui["job-progress"].value = 0;
  const before = page.filterModel;
  try {
    let job = await api("/api/models", { method: "POST", body: JSON.stringify(body) });
    while (job.status === "queued" || job.status === "running") {
      ui["job-progress"].value = job.progress;
      ui["job-status"].textContent = `${job.id}: ${job.stage} (${Math.round(100 * job.progress)} %)`;
      await new Promise(r => setTimeout(r, 250));
      job = await api(`/api/jobs/${job.id}`);
    }
    ui["job-progress"].value = job.progress;
    if (job.status === "failed") {
      ui["job-status"].textContent = `${job.id} failed: ${job.error} (the previous model keeps serving)`;
      toast(`training failed: ${job.error}`);
      return;
    }
    ui["job-status"].textContent = `${job.id} done: model ${job.model_id}`;
    page.compare = new Set([before, job.model_id].filter(Boolean));
    await loadModels();
    const trained = page.models.find(m => m.id === job.model_id);
    for (const w of (trained && trained.warnings) || []) toast(`warning: ${w}`);
  } catch (e) {
    ui["job-status"].textContent = `error: ${e.message}`;
    toast(e.message);
  } finally {
    renderThresholds();
  }
}

// -------------------------------------------------------------------------------- models
// What a model's windows depend on, so that the comparison is not blind.
function detailCells(d) {
  if (!d) return `<td class="detail" colspan="5">problem given directly</td>`;
  const g = d.gate;
  const gate = gateText(g);
  const boxes = g.exclude_boxes.map(b => `[${b.join(", ")}]`).join(" ");
  const w = (v) => v === null || v === undefined ? "?" : v;
  return `<td class="detail">${d.crop_size_m} · z ${d.z_min_m}..${d.z_max_m}</td>
    <td class="detail">${d.duration_s} / ${d.step_s}</td><td class="detail">${escapeHtml(d.noise)}</td>
    <td class="detail" title="${escapeHtml(boxes)}">${gate}</td><td class="detail">${w(d.windows_train)} / ${w(d.windows_val)}</td>`;
}

// ------------------------------------------------------------------------------ crop sweep
async function cropSweep() {
  const sizes = sweepSizes();
  if (!sizes) return;
  let gate;
  try { gate = gateBody(); } catch (e) { toast(e.message); return; }
  ui["sweep-start"].disabled = true;
  ui["sweep-job"].hidden = false;
  try {
    let job = await api("/api/crop-sweep", { method: "POST", body: JSON.stringify({ sizes_m: sizes, ...gate }) });
    while (job.status === "queued" || job.status === "running") {
      ui["sweep-progress"].value = job.progress;
      ui["sweep-status"].textContent = `${job.stage} (${job.rows.length} of ${job.sizes_m.length} sizes done)`;
      renderSweep(job);
      await new Promise(r => setTimeout(r, 1000));
      job = await api(`/api/crop-sweep/${job.id}`);
    }
    ui["sweep-progress"].value = job.progress;
    ui["sweep-status"].textContent = job.status === "done" ? `done: ${job.rows.length} sizes` : `failed: ${job.error}`;
    renderSweep(job);
    await loadModels();
  } catch (e) {
    ui["sweep-status"].textContent = `failed: ${e.message}`;
  } finally {
    ui["sweep-start"].disabled = false;
  }
}

function renderSweep(job) {
  if (!job.rows.length) return;
  ui["sweep-table"].hidden = ui["sweep-plot"].hidden = false;
  ui["sweep-table"].querySelector("tbody").replaceChildren(...job.rows.map(r => {
    const tr = document.createElement("tr");
    tr.dataset.size = r.crop_size_m;
    const per = Object.entries(r.points_per_frame_by_rate).map(([k, v]) => `${k} mm/h: ${v}`).join(", ");
    tr.innerHTML = `<td>${r.crop_size_m}</td><td title="${per}">${fmt(r.points_per_frame, 1)}</td>
      <td>${r.windows_train} / ${r.windows_val}</td><td class="rmse-val">${fmt(r.rmse_val_mmh)}</td>
      <td>${fmt(r.rmse_train_mmh)}</td><td>${r.model_id}</td>`;
    return tr;
  }));
  const x = job.rows.map(r => r.crop_size_m);
  Plotly.react(ui["sweep-plot"], [
    { x, y: job.rows.map(r => r.points_per_frame), mode: "lines+markers", name: "rain points / frame", line: { color: "#ef6c00" } },
    { x, y: job.rows.map(r => r.rmse_val_mmh), mode: "lines+markers", name: "val RMSE (mm/h)", yaxis: "y2", line: { color: "#c62828" } },
  ], {
    margin: { l: 50, r: 50, t: 10, b: 40 }, xaxis: { title: { text: "crop box side (m)" } },
    yaxis: { title: { text: "points / frame" }, rangemode: "tozero" },
    yaxis2: { title: { text: "RMSE (mm/h)" }, overlaying: "y", side: "right", rangemode: "tozero", tickmode: "auto",
              nticks: 6 },
    legend: { orientation: "h", y: -0.35 },
  }, { displaylogo: false, responsive: true });
}

function valRmse(m) {
  const v = m.metrics && [m.metrics.val, m.metrics.train].find(b => b && b.n > 0);  // val, else train
  return v ? v.rmse : null;
}

function valTruth(m) {  // the validation RMSE against the true rate, and the target's own error (floor)
  const t = m.truth && m.truth.val && m.truth.val.n > 0 ? m.truth.val.rmse : null;
  const f = m.reference && m.reference.val ? m.reference.val.floor_rmse : null;
  return [t, f];
}

async function loadModels() {
  page.models = await api("/api/models");
  const active = page.models.find(m => m.active);
  ui["active-model"].textContent = active ? `${active.id} ${active.name !== active.id ? "(" + active.name + ")" : ""}` : "none";
  if (page.filterModel && !page.models.some(m => m.id === page.filterModel)) page.filterModel = null;  // e.g. an old link
  if (!page.filterModel && active) page.filterModel = active.id;
  if (page.compare.size === 0 && active) page.compare.add(active.id);
  const tbody = ui["models-table"].querySelector("tbody");
  tbody.replaceChildren(...page.models.map(m => {
    const tr = document.createElement("tr");
    tr.dataset.model = m.id;
    if (m.active) tr.className = "active";
    tr.innerHTML = `<td><input type="checkbox" class="compare-box" ${page.compare.has(m.id) ? "checked" : ""}></td>
      <td>${m.id}</td><td>${escapeHtml(m.name)}${(m.warnings || []).map(w =>
        ` <span class="warning" title="${escapeHtml(w)}">⚠ ${warningLabel(w)}</span>`).join("")}</td><td>${m.depth}</td><td>${m.thresholds_mmh.join(", ")}</td><td>${m.degree}</td>
      ${detailCells(m.details)}
      <td>${fmt(valRmse(m))}</td><td class="rmse-truth">${fmt(valTruth(m)[0])}</td><td>${fmt(valTruth(m)[1])}</td>
      <td>${fmt(m.train_time_s, 2)}</td>
      <td>${m.active ? "●" : `<button type="button" class="activate">activate</button>`}</td>`;
    tr.querySelector(".compare-box").addEventListener("change", e => {
      if (e.target.checked) page.compare.add(m.id); else page.compare.delete(m.id);
      renderCompare();
    });
    const act = tr.querySelector(".activate");
    if (act) act.addEventListener("click", async () => { await api(`/api/models/${m.id}/activate`, { method: "POST" }); await loadModels(); });
    return tr;
  }));
  ui["filter-model"].replaceChildren(...page.models.map(m => new Option(`${m.id} · depth ${m.depth} · [${m.thresholds_mmh.join(", ")}]`, m.id)));
  ui["filter-model"].value = page.filterModel;
  await Promise.all([renderCompare(), refreshFilter(true)]);
}

function escapeHtml(s) {
  return String(s).replace(/[&<>"']/g, c => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" }[c]));
}

// Each refresh is numbered; a response that arrives after a newer request started is dropped,
// so fast slider moves never leave the page showing an older cutoff.
const latest = { compare: 0, filter: 0 };

async function renderCompare() {
  const token = ++latest.compare;
  const cutoff = Number(ui.cutoff.value), split = ui.split.value;
  const ids = page.models.map(m => m.id).filter(id => page.compare.has(id));
  const filters = await Promise.all(ids.map(id => api(`/api/models/${id}/filter?cutoff=${cutoff}&split=${split}`)));
  if (token !== latest.compare) return;
  const cols = ids.map((id, k) => {
    const m = page.models.find(x => x.id === id), f = filters[k], d = m.details;
    const div = document.createElement("div");
    div.className = "model-col";
    div.dataset.model = id;
    div.style.setProperty("--col", modelColour(id));
    // What the model's windows were made from: models trained on different features do not compare.
    const dataset = d ? `<dt>crop box</dt><dd class="crop">${d.crop_size_m} m · z ${d.z_min_m}..${d.z_max_m} m</dd>
      <dt>sampling</dt><dd class="sampling">${d.duration_s} s windows every ${d.step_s} s</dd>
      <dt>noise</dt><dd class="noise">${escapeHtml(d.noise)}</dd>
      <dt>gate</dt><dd class="gate">${gateText(d.gate)}</dd>
      <dt>windows</dt><dd class="windows">${d.windows_train ?? "?"} train / ${d.windows_val ?? "?"} val</dd>`
      : `<dt>dataset</dt><dd>problem given directly</dd>`;
    div.innerHTML = `<h3>${id} · ${escapeHtml(m.name)}</h3><dl>
      <dt>tree</dt><dd>depth ${m.depth} · [${m.thresholds_mmh.join(", ")}] · degree ${m.degree}</dd>${dataset}
      <dt>RMSE (${split})</dt><dd class="rmse-all">${fmt(f.rmse_all_mmh)} mm/h</dd>
      <dt>RMSE below ${cutoff.toFixed(2)}</dt><dd class="rmse-cut">${fmt(f.rmse_mmh)} mm/h</dd>
      <dt>retention</dt><dd class="retention">${fmt(100 * f.retention, 1)} %</dd>
      <dt>train time</dt><dd>${m.train_time_s == null ? "– (loaded from a file)" : `${fmt(m.train_time_s, 2)} s`}</dd></dl>`;
    return div;
  });
  ui.compare.replaceChildren(...cols);
  await drawComparePlots(ids, filters, split, cutoff, token);
}

// A dataset's gate in words: its exclusion boxes and kept intensity range (an open end, null,
// reads as a one-sided bound: "int. ≥ 10", not "int. 10–null").
function gateText(g) {
  const r = g.intensity_range;
  const lo = r && r[0] !== null && r[0] !== undefined, hi = r && r[1] !== null && r[1] !== undefined;
  const range = lo && hi ? `int. ${r[0]}–${r[1]}` : lo ? `int. ≥ ${r[0]}` : hi ? `int. ≤ ${r[1]}` : "";
  const parts = [g.exclude_boxes.length ? `${g.exclude_boxes.length} excl. box${g.exclude_boxes.length > 1 ? "es" : ""}` : "",
                 range].filter(Boolean);
  return parts.join(", ") || "none";
}

// The compared models side by side: RMSE against the share kept (their retention curves, the
// filter's cutoff marked) and their predictions over time (the 3D view's recording).
async function drawComparePlots(ids, filters, split, cutoff, token) {
  ui["compare-plots"].hidden = ids.length === 0;
  if (!ids.length) return;
  const curves = await Promise.all(ids.map(id => api(`/api/models/${id}/filter/curve?split=${split}`)));
  const pts = await Promise.all(ids.map(id => points(id)));
  if (token !== latest.compare) return;
  const traces = [];
  ids.forEach((id, k) => {
    const c = curves[k], colour = modelColour(id);
    traces.push({ x: c.retention.map(r => 100 * r), y: c.rmse_mmh, mode: "lines", name: id, line: { color: colour } });
    if (filters[k].rmse_mmh !== null)
      traces.push({ x: [100 * filters[k].retention], y: [filters[k].rmse_mmh], mode: "markers", showlegend: false,
                    marker: { color: colour, size: 9, line: { color: "#000", width: 1 } }, hoverinfo: "x+y",
                    name: `${id} at ${cutoff.toFixed(2)}` });
  });
  await Plotly.react(ui["compare-retention"], traces, {
    margin: { l: 50, r: 10, t: 30, b: 45 }, title: { text: `RMSE against the share kept (${split})`, font: { size: 13 } },
    xaxis: { title: { text: "kept (%)" }, range: [0, 101], tickmode: "linear", tick0: 0, dtick: 20 },
    yaxis: { title: { text: "RMSE of the kept (mm/h)" }, rangemode: "tozero" }, legend: { orientation: "h", y: -0.25 },
  }, { displaylogo: false, responsive: true });
  const rec = (page.view && page.view.recording) || (pts[0].recording ? pts[0].recording[0] : null);
  const t0 = pts[0].t_s ? recordingStart(rec, pts[0]) : 0;
  const time = [];
  ids.forEach((id, k) => {
    const p = pts[k];
    if (!p.t_s) return;
    const idx = p.t_s.map((_, i) => i).filter(i => !p.recording || p.recording[i] === rec).sort((a, b) => p.t_s[a] - p.t_s[b]);
    if (k === 0) time.push({ x: idx.map(i => p.t_s[i] - t0), y: idx.map(i => p.target_mmh[i]), mode: "markers", name: "target",
                             marker: { size: 3, color: "#9e9e9e" } });
    const sure = idx.filter(i => kept(p.error_prob[i], cutoff));
    time.push({ x: sure.map(i => p.t_s[i] - t0), y: sure.map(i => p.prediction_mmh[i]), mode: "markers", name: id,
                marker: { size: 4, color: modelColour(id) } });
  });
  await Plotly.react(ui["compare-time"], time, {
    margin: { l: 50, r: 10, t: 30, b: 45 }, title: { text: `Predictions over time · ${rec || ""} (below ${cutoff.toFixed(2)})`, font: { size: 13 } },
    xaxis: { title: { text: "time from the recording start (s)" } }, yaxis: { title: { text: "mm/h" }, rangemode: "tozero" },
    legend: { orientation: "h", y: -0.25 },
  }, { displaylogo: false, responsive: true });
}

// --------------------------------------------------------------------- filter explorer
async function points(id) {
  if (!page.points.has(id)) page.points.set(id, await api(`/api/models/${id}/points`));
  return page.points.get(id);
}

async function refreshFilter(rebuild = false) {
  const id = page.filterModel;
  if (!id) return;
  const token = ++latest.filter;
  const cutoff = Number(ui.cutoff.value), split = ui.split.value;
  ui["cutoff-value"].textContent = cutoff.toFixed(2);
  const f = await api(`/api/models/${id}/filter?cutoff=${cutoff}&split=${split}`);
  if (token !== latest.filter) return;
  ui.rmse.textContent = fmt(f.rmse_mmh);
  ui.retention.textContent = fmt(100 * f.retention, 1);
  ui.kept.textContent = `${f.n_kept} / ${f.n}`;
  ui["rmse-all"].textContent = fmt(f.rmse_all_mmh);
  const key = `${id}/${split}`;
  if (rebuild || page.scatterFor !== key) {
    page.scatterFor = key;
    await drawScatter(id, split, cutoff);
    await drawCurve(id, split, cutoff);
  } else {
    restyleScatter(cutoff);
    Plotly.relayout(ui.curve, { "shapes[0].x0": cutoff, "shapes[0].x1": cutoff });
    if (page.trace) await drawTrace(page.trace.id);  // its uncertain windows follow the cutoff
  }
}

async function drawScatter(id, split, cutoff) {
  const p = await points(id);
  const idx = p.split.map((s, i) => i).filter(i => split === "all" || p.split[i] === split);
  page.scatterIdx = idx;
  page.scatterErr = idx.map(i => p.error_prob[i]);
  const x = idx.map(i => p.target_mmh[i]), y = idx.map(i => p.prediction_mmh[i]);
  const top = Math.max(10, ...x, ...y) * 1.05;
  const line = [0, top];
  const dense = Array.from({ length: 60 }, (_, k) => (top * k) / 59);
  const traces = [
    { x: line, y: line, mode: "lines", line: { color: "#444", width: 1 }, name: "y = x", hoverinfo: "skip" },
    { x: dense, y: dense.map(v => v + Math.max(BOUND_REL * v, BOUND_FLOOR_MMH)), mode: "lines",
      line: { color: "#444", width: 1, dash: "dot" }, name: "±max(5 %, 2.5 mm/h)", hoverinfo: "skip" },
    { x: dense, y: dense.map(v => v - Math.max(BOUND_REL * v, BOUND_FLOOR_MMH)), mode: "lines",
      line: { color: "#444", width: 1, dash: "dot" }, showlegend: false, hoverinfo: "skip" },
    { x, y, mode: "markers", type: "scattergl", name: "windows", customdata: idx,
      text: idx.map(i => `${p.split[i]}: target ${p.target_mmh[i].toFixed(1)}, pred ${p.prediction_mmh[i].toFixed(1)}, P(err) ${p.error_prob[i].toFixed(2)}`),
      hoverinfo: "text",
      marker: { size: 7, color: page.scatterErr, cmin: 0, cmax: 1, colorscale: "Viridis",
                colorbar: { title: { text: "error prob." }, thickness: 12 },
                line: { color: idx.map(i => p.split[i] === "val" ? "red" : "rgba(0,0,0,0)"), width: 1.5 },
                opacity: opacities(cutoff) } },
  ];
  await Plotly.react(ui.scatter, traces, {
    margin: { l: 50, r: 10, t: 30, b: 45 }, title: { text: "Prediction vs target (validation outlined red)", font: { size: 13 } },
    xaxis: { title: { text: "target rain rate (mm/h)" }, range: [0, top] },
    yaxis: { title: { text: "predicted rain rate (mm/h)" }, range: [0, top] },
    legend: { x: 0.01, y: 0.99, bgcolor: "rgba(255,255,255,0.7)" },
  }, { displaylogo: false, responsive: true });
  ui.scatter.removeAllListeners && ui.scatter.removeAllListeners("plotly_click");
  ui.scatter.on("plotly_click", ev => {
    const pt = ev.points.find(q => q.customdata !== undefined);
    if (pt) seekWindow(p, pt.customdata);
  });
  page.scatterPoints = p;
  markViewTime();
}

function opacities(cutoff) { return page.scatterErr.map(e => (e < cutoff ? 0.95 : 0.3)); }
function restyleScatter(cutoff) { Plotly.restyle(ui.scatter, { "marker.opacity": [opacities(cutoff)] }, [3]); }

async function drawCurve(id, split, cutoff) {
  const c = await api(`/api/models/${id}/filter/curve?split=${split}`);
  if (c.cutoffs.at(-1) < 1) {  // past the largest error probability nothing changes: draw it to 1
    c.cutoffs.push(1); c.rmse_mmh.push(c.rmse_mmh.at(-1)); c.retention.push(1);
  }
  await Plotly.react(ui.curve, [
    { x: c.cutoffs, y: c.rmse_mmh, mode: "lines", name: "RMSE (mm/h)", line: { color: "#c62828" } },
    { x: c.cutoffs, y: c.retention.map(r => 100 * r), mode: "lines", name: "retention (%)", yaxis: "y2", line: { color: "#1565c0" } },
  ], {
    margin: { l: 50, r: 50, t: 30, b: 45 }, title: { text: "Filter curve", font: { size: 13 } },
    xaxis: { title: { text: "error-probability cutoff" }, range: [0, 1] },
    yaxis: { title: { text: "RMSE (mm/h)" }, rangemode: "tozero" },
    yaxis2: { title: { text: "retention (%)" }, overlaying: "y", side: "right", range: [0, 101],
              tickmode: "linear", tick0: 0, dtick: 20 },
    shapes: [{ type: "line", x0: cutoff, x1: cutoff, y0: 0, y1: 1, yref: "paper", line: { color: "#333", dash: "dash" } }],
    legend: { orientation: "h", y: -0.25 },
  }, { displaylogo: false, responsive: true });
  ui.curve.removeAllListeners && ui.curve.removeAllListeners("plotly_click");
  // A point of the curve: that cutoff, and the view moves to the window the cutoff lets in last.
  ui.curve.on("plotly_click", ev => {
    if (!ev.points.length) return;
    const c = Math.min(1, Math.max(0, Number(ev.points[0].x)));
    ui.cutoff.value = String(c.toFixed(2));
    ui.cutoff.dispatchEvent(new Event("input"));
    const p = page.scatterPoints;
    if (!p) return;
    let best = null;
    for (const i of page.scatterIdx) if (p.error_prob[i] < c && (best === null || p.error_prob[i] > p.error_prob[best])) best = i;
    if (best !== null) seekWindow(p, best);
  });
  await drawTrace(id);
}

// ------------------------------------------------------------------- one time cursor (3D view)
// The trace: target and prediction of every window over time (the view's recording), with a
// cursor at the view's time; a click moves the view to that window.
async function drawTrace(id) {
  const p = await points(id);
  if (!p.t_s) { ui.trace.hidden = true; return; }
  const rec = (page.view && page.view.recording) || (p.recording ? p.recording[0] : null);
  const idx = p.t_s.map((_, i) => i).filter(i => !p.recording || p.recording[i] === rec).sort((a, b) => p.t_s[a] - p.t_s[b]);
  const t0 = recordingStart(rec, p);
  page.trace = { id, rec, t0 };
  const seg = s => idx.filter(i => p.split[i] === s);
  const traces = [];
  for (const [s, name, color] of [["train", "training windows", "#1f77b4"], ["val", "validation windows", "#d62728"]]) {
    const k = seg(s);
    traces.push({ x: k.map(i => p.t_s[i] - t0), y: k.map(i => p.target_mmh[i]), customdata: k, mode: "markers",
                  name: `target (${name})`, marker: { size: 4, color } });
  }
  // Predictions the model stands behind (below the cutoff) as crosses; the uncertain ones hollow and grey.
  const cutoff = Number(ui.cutoff.value);
  const sure = idx.filter(i => kept(p.error_prob[i], cutoff)), unsure = idx.filter(i => !kept(p.error_prob[i], cutoff));
  traces.push({ x: sure.map(i => p.t_s[i] - t0), y: sure.map(i => p.prediction_mmh[i]), customdata: sure, mode: "markers",
                name: "prediction", marker: { size: 3, color: "#333", symbol: "x" } });
  traces.push({ x: unsure.map(i => p.t_s[i] - t0), y: unsure.map(i => p.prediction_mmh[i]), customdata: unsure,
                mode: "markers", name: `uncertain (P(err) ≥ ${cutoff.toFixed(2)})`,
                marker: { size: 5, color: "#9e9e9e", symbol: "circle-open" } });
  await Plotly.react(ui.trace, traces, {
    margin: { l: 50, r: 10, t: 30, b: 40 }, title: { text: `Rain rate over time · ${rec || ""}`, font: { size: 13 } },
    xaxis: { title: { text: "time from the recording start (s)" } }, yaxis: { title: { text: "mm/h" }, rangemode: "tozero" },
    shapes: [viewCursor()], legend: { orientation: "h", y: -0.3 },
  }, { displaylogo: false, responsive: true });
  ui.trace.removeAllListeners && ui.trace.removeAllListeners("plotly_click");
  ui.trace.on("plotly_click", ev => {
    const pt = ev.points.find(q => q.customdata !== undefined);
    if (pt) seekWindow(p, pt.customdata);
  });
}

function recordingStart(rec, p) {
  const r = page.session && page.session.recordings.find(x => x.name === rec);
  if (r && r.start_s !== null && r.start_s !== undefined) return r.start_s;
  return p.t_s.length ? Math.min(...p.t_s) : 0;
}

function viewCursor() {
  const t = page.view && page.view.t_s, tr = page.trace;
  const known = t !== null && t !== undefined && tr;
  const x = known ? t - tr.t0 : 0;  // an unknown time draws nothing (and does not stretch the axis)
  return { type: "line", x0: x, x1: x, y0: 0, y1: 1, yref: "paper", visible: Boolean(known),
           line: { color: "#000", width: 1.5 } };
}

// Move the 3D view to window i of the points p (its recording and time).
async function seekWindow(p, i) {
  if (!page.config.viser_port || !p.t_s) return;
  const body = { t_s: p.t_s[i] };
  if (p.recording) body.recording = p.recording[i];
  try {
    const v = await api("/api/view", { method: "POST", body: JSON.stringify(body) });
    showView(v.primary);
  } catch (e) { toast(`could not move the 3D view: ${e.message}`); }
}

// The view's time on the page: the header of the 3D view card, the trace's cursor, a ring on
// the scatter's window at that time; and in the address.
function showView(v) {
  const changedRec = v && page.view && v.recording !== page.view.recording;
  page.view = v;
  showViewStatus(v);
  if (!v || v.t_s === null) { ui["view-time"].textContent = ""; return; }
  ui["view-time"].textContent = `at ${v.recording} · t = ${v.t_rel_s.toFixed(1)} s${v.presenter ? " (presenter)" : ""}`;
  if (changedRec && page.trace) drawTrace(page.trace.id).catch(() => {});
  else if (page.trace) Plotly.relayout(ui.trace, { shapes: [viewCursor()] });
  markViewTime();
  saveUrl();
}

function markViewTime() {
  const p = page.scatterPoints, v = page.view;
  if (!p || !p.t_s || !v || v.t_s === null || !ui.scatter.data) return;
  let best = null;
  for (const i of page.scatterIdx) {
    if (p.recording && p.recording[i] !== v.recording) continue;
    if (best === null || Math.abs(p.t_s[i] - v.t_s) < Math.abs(p.t_s[best] - v.t_s)) best = i;
  }
  const x = best === null ? [] : [p.target_mmh[best]], y = best === null ? [] : [p.prediction_mmh[best]];
  const at = ui.scatter.data.findIndex(t => t.name === "3D view's window");
  if (at >= 0) {
    // The ring moves: restyle only its trace (deleting and re-adding it redrew the whole WebGL
    // scatter, a 0.2-0.6 s frame every second while the view played on a machine without a GPU).
    const t = ui.scatter.data[at];
    if (t.x.length === x.length && t.x[0] === x[0] && t.y[0] === y[0]) return;
    Plotly.restyle(ui.scatter, { x: [x], y: [y] }, [at]);
    return;
  }
  Plotly.addTraces(ui.scatter, { x, y, mode: "markers", name: "3D view's window", hoverinfo: "skip",
                                 marker: { size: 16, color: "rgba(0,0,0,0)", line: { color: "#000", width: 2.5 } } });
}

async function pollView() {
  if (!page.config.viser_port) return;
  try {
    const v = await api("/api/view");
    const p = v.primary;
    const old = page.view;
    if (!old || !p || p.t_s !== old.t_s || p.recording !== old.recording) showView(p);
    else { page.view = p; showViewStatus(p); }
  } catch (e) { /* no view yet */ }
}

// What the 3D view shows now, above it: the estimate of its window (a number only where the model
// stands behind it, else "uncertain" with the 5-95 % range), why there is none when the active
// model was trained on other features (with what fixes it), and what it is building.
function showViewStatus(v) {
  const e = v && v.estimate, m = v && v.match, b = v && v.building;
  const est = ui["view-estimate"];
  // A model that does not match the view's settings gives no number: "no estimate" as soon as
  // the settings differ, while the view's timeline still builds too (then the estimate is null).
  const mismatch = Boolean(m && !m.ok);
  est.textContent = mismatch || (e && e.mismatch) ? "no estimate" : e ? e.headline : "";
  est.classList.toggle("uncertain", Boolean(!mismatch && e && e.uncertain));
  ui["view-kind"].textContent = e && e.kind_note ? `· ${e.kind_note}` : "";
  ui["view-mismatch"].hidden = !mismatch;
  if (mismatch) {
    ui["view-mismatch-note"].textContent = `${m.note[0].toUpperCase()}${m.note.slice(1)}.`;
    const other = m.matching_models.find(id => id !== m.model_id);
    ui["view-use"].hidden = !other;
    if (other) { ui["view-use"].textContent = `Use model ${other} (trained with these settings)`; ui["view-use"].dataset.model = other; }
    ui["view-train"].hidden = Boolean(page.viewJob);
  }
  if (!page.viewJob) {
    ui["view-building"].hidden = !b;
    if (b) { ui["view-building-bar"].value = b.fraction; ui["view-building-text"].textContent = `building ${b.text}`; }
  }
}

async function useMatchingModel() {
  const id = ui["view-use"].dataset.model;
  if (!id) return;
  await api(`/api/models/${id}/activate`, { method: "POST" }).catch(e => toast(e.message));
  page.filterModel = id;
  await loadModels();
}

// Train the active model's tree on the 3D view's settings (POST /api/models/{id}/retrain); the
// new model becomes active, and the view shows its estimate.
async function trainForView() {
  const v = page.view, m = v && v.match;
  if (!m) return;
  ui["view-train"].hidden = true;
  ui["view-building"].hidden = false;
  try {
    let job = await api(`/api/models/${m.model_id}/retrain`, { method: "POST",
      body: JSON.stringify({ ...v.settings, activate: true }) });
    page.viewJob = job.id;
    job = await pollJob(j => `/api/jobs/${j.id}`, job, j => {
      ui["view-building-bar"].value = j.progress;
      ui["view-building-text"].textContent = `training ${j.id}: ${j.stage} (${Math.round(100 * j.progress)} %)`;
    });
    if (job.status === "failed") { toast(`training failed: ${job.error}`); return; }
    page.filterModel = job.model_id;
    await loadModels();
  } catch (e) {
    toast(e.message);
  } finally {
    page.viewJob = null;
    ui["view-building"].hidden = true;
  }
}

// The page's state in its address (history.replaceState: no new history entries).
function saveUrl() {
  const q = new URLSearchParams();
  if (page.session) q.set("session", page.session.id);
  if (page.filterModel) q.set("model", page.filterModel);
  q.set("split", ui.split.value);
  q.set("cutoff", ui.cutoff.value);
  const v = page.view;
  if (v && v.t_s !== null) {
    q.set("recording", v.recording);
    q.set("t", v.t_rel_s.toFixed(1));
    q.set("colour", v.colouring.field);
    q.set("cmap", v.colouring.colour_map);
    if (v.colouring.accumulate > 1) q.set("accumulate", String(v.colouring.accumulate));
  }
  const next = `${location.pathname}?${q}`;
  if (next !== `${location.pathname}${location.search}`) history.replaceState(null, "", next);
}

// The page's cutoff is the one the 3D view and the live page use too (PUT /api/cutoff).
async function shareCutoff() {
  const c = Number(ui.cutoff.value);
  if (!(c > 0 && c <= 1)) return;
  await api("/api/cutoff", { method: "PUT", body: JSON.stringify({ cutoff: c }) }).catch(e => toast(`cutoff: ${e.message}`));
}

// Put the view where the address says (once it is up): recording, time, colouring.
async function applyUrlToView() {
  const u = page.url;
  if (!page.config.viser_port || !(u.has("t") || u.has("colour") || u.has("recording"))) return;
  for (let k = 0; k < 60; k++) {  // the 3D view's browser client connects after the page
    const v = await api("/api/view").catch(() => null);
    if (v && v.primary && v.primary.t_s !== null) {
      const body = {};
      const rec = u.get("recording") || v.primary.recording;
      if (u.has("recording")) body.recording = rec;
      if (u.has("t")) {
        const r = page.session && page.session.recordings.find(x => x.name === rec);
        const t0 = r && r.start_s !== null ? r.start_s : v.primary.t_s - v.primary.t_rel_s;
        body.t_s = t0 + Number(u.get("t"));
      }
      const colouring = {};
      if (u.has("colour")) colouring.field = u.get("colour");
      if (u.has("cmap")) colouring.colour_map = u.get("cmap");
      if (u.has("accumulate")) colouring.accumulate = Number(u.get("accumulate"));
      if (Object.keys(colouring).length) body.colouring = colouring;
      const moved = await api("/api/view", { method: "POST", body: JSON.stringify(body) })
        .catch(e => { toast(`address: ${e.message}`); return null; });
      if (moved) showView(moved.primary);
      return;
    }
    await new Promise(r => setTimeout(r, 500));
  }
}

// ------------------------------------------------------------------------------- start-up
// `rainfall serve` answers at once and prepares features and the default model in the
// background: show its progress until it is done, then load the models.
async function watchStartup(info) {
  while (info && info.status === "running") {
    ui.startup.hidden = false;
    ui.startup.textContent = `preparing the model: ${info.stage} (${Math.round(100 * info.progress)} %, ${Math.round(info.elapsed_s)} s)`;
    await new Promise((r) => setTimeout(r, 1000));
    info = await api("/api/startup");
  }
  if (info && info.status === "failed") {
    ui.startup.hidden = false;
    ui.startup.textContent = `start-up failed: ${info.error}`;
    ui.startup.classList.add("warning");
    return false;
  }
  ui.startup.hidden = true;
  return true;
}

// Session checks: an empty split (e.g. validation ranges inside the ground-truth trim) is said at once.
async function showChecks(sid) {
  const c = await api(`/api/sessions/${sid}/checks`);
  page.checks = c;
  ui["session-warnings"].replaceChildren(...c.warnings.map(w => {
    const s = document.createElement("span");
    s.className = "warning session-warning";
    s.textContent = `⚠ ${w.replace(/^[^:]*: /, "")}`;
    s.title = w;
    return s;
  }));
  ui["session-name"].title = `windows: ${c.windows.train} training, ${c.windows.val} validation`;
}

// The inputs' bounds come from the core's settings (/api/config), never from this page: an open
// bound (> 0) becomes the input's step, the smallest value it offers.
function applyRules(params) {
  const bound = (input, p) => {
    const step = Number(input.step) || 0;
    if (p.minimum !== null) input.min = p.minimum_open ? p.minimum + step : p.minimum;
    if (p.maximum !== null) input.max = p.maximum_open ? p.maximum - step : p.maximum;
  };
  bound(ui.crop, params.crop_size_m);
  bound(ui.duration, params.duration_s);
  bound(ui.cutoff, params.cutoff);
  bound(ui["intensity-min"], params.intensity_min);
  bound(ui["intensity-max"], params.intensity_max);
  ui.cutoff.value = page.config.cutoff ?? params.cutoff.default;  // the shared cutoff (/api/cutoff)
  const depth = params.depth;
  const depths = Array.from({ length: depth.maximum - depth.minimum + 1 }, (_, i) => depth.minimum + i);
  ui.depth.replaceChildren(...depths.map(d => new Option(String(d), String(d), d === depth.default, d === depth.default)));
}

async function init() {
  for (const el of document.querySelectorAll("[id]")) ui[el.id] = el;
  try {
    page.config = await api("/api/config");
    applyRules(page.config.settings.params);
    const sessions = await api("/api/sessions");
    page.session = sessions[0] || null;
    if (page.session) {
      ui["session-name"].textContent = `session ${page.session.name} · ${page.session.sensor}`;
      ui.crop.value = page.session.feature_defaults.crop_size_m;
      ui.duration.value = page.session.feature_defaults.duration_s;
      showGate(page.session.point_gate);
    } else {
      ui.crop.disabled = ui.duration.disabled = true;
      for (const id of ["exclude-boxes", "intensity-min", "intensity-max"]) ui[id].disabled = true;
    }
    if (page.session) showChecks(page.session.id).catch(e => toast(`session checks: ${e.message}`));
    const u = page.url;
    if (u.has("cutoff")) {
      ui.cutoff.value = u.get("cutoff");
      ui["cutoff-value"].textContent = Number(u.get("cutoff")).toFixed(2);
      shareCutoff();
    }
    if (u.has("split")) ui.split.value = u.get("split");
    if (u.has("model")) page.filterModel = u.get("model");
    if (page.config.viser_port) {
      const url = `${location.protocol}//${location.hostname}:${page.config.viser_port}/`;
      ui.viewer.src = url;
      ui["viewer-link"].href = url;
      setInterval(pollView, 1000);  // where the view is and what it shows, from the start
    } else {
      ui["viewer-card"].hidden = true;
    }
    const starting = page.config.startup && page.config.startup.status === "running";
    const showModels = async () => {
      await loadModels();
      const active = page.models.find(m => m.active);
      if (active) { page.depth = active.depth; ui.depth.value = String(active.depth); setThresholds(active.thresholds_mmh); }
      else loadDefaults();
    };
    if (starting) {
      loadDefaults();
      watchStartup(page.config.startup).then(ok => ok && showModels().then(loadTargets))
        .catch(e => toast(`could not load: ${e.message}`));
    } else {
      await showModels();
      await loadTargets();
    }
  } catch (e) {
    toast(`could not load: ${e.message}`);
  }
  ui.depth.addEventListener("change", () => { page.depth = Number(ui.depth.value); loadDefaults(); });
  ui.defaults.addEventListener("click", loadDefaults);
  ui["add-threshold"].addEventListener("click", () => {
    const v = Number(ui["new-threshold"].value);
    if (!(v > 0)) { toast("a threshold is a rain rate > 0 mm/h"); return; }
    setThresholds([...page.thresholds, v]);
    ui["new-threshold"].value = "";
  });
  ui["threshold-bar"].addEventListener("click", addThresholdFromBar);
  ui.retrain.addEventListener("click", retrain);
  ui["tune-start"].addEventListener("click", suggestTree);
  ui["sweep-start"].addEventListener("click", cropSweep);
  // The latest sweep of this run (another viewer may have run it).
  api("/api/crop-sweep").then(jobs => { const done = jobs.filter(j => j.rows.length).at(-1); if (done) renderSweep(done); })
    .catch(() => {});
  const reloadTargets = debounce(loadTargets, 300);
  ui.crop.addEventListener("change", reloadTargets);
  ui.duration.addEventListener("change", reloadTargets);
  const onCutoff = debounce(() => Promise.all([refreshFilter(), renderCompare()]).catch(e => toast(e.message)), 40);
  ui.cutoff.addEventListener("input", onCutoff);
  ui.cutoff.addEventListener("input", debounce(shareCutoff, 150));
  for (const el of [ui.crop, ui.duration, ui["intensity-min"], ui["intensity-max"], ui["exclude-boxes"]])
    el.addEventListener("input", checkInputs);
  ui["sweep-sizes"].addEventListener("input", sweepSizes);
  ui["view-use"].addEventListener("click", useMatchingModel);
  ui["view-train"].addEventListener("click", trainForView);
  ui.split.addEventListener("change", () => Promise.all([refreshFilter(true), renderCompare()]).catch(e => toast(e.message)));
  ui["filter-model"].addEventListener("change", () => { page.filterModel = ui["filter-model"].value; refreshFilter(true).catch(e => toast(e.message)); });
  for (const el of [ui.cutoff, ui.split, ui["filter-model"]]) el.addEventListener("change", saveUrl);
  ui.cutoff.addEventListener("input", debounce(saveUrl, 200));
  applyUrlToView().catch(() => {});
  document.body.dataset.ready = "1";
}

document.addEventListener("DOMContentLoaded", init);
