// Live page: polls /api/live/{trace,status,step} and follows the stream; the scrub slider walks
// back through the service's ring buffer (the last minutes).
"use strict";

const state = { since: -1, steps: [], readings: [], capacity: 3000, follow: true, selected: null, info: null,
                cutoff: 0.25 };  // the shared error-probability cutoff (/api/cutoff), read at start and with the status
// An estimate the model stands behind: error probability below the cutoff (rainfall_core.evaluation.kept_by_cutoff).
const sure = p => p.error_prob < state.cutoff;

async function getJSON(url) {
  const r = await fetch(url);
  if (!r.ok) throw new Error(`${url}: ${r.status} ${(await r.json().catch(() => ({}))).detail || ""}`);
  return r.json();
}

function fmt(v, d = 1) { return v === null || v === undefined ? "–" : Number(v).toFixed(d); }

function windowSteps() { return state.steps.filter(s => s.posterior); }

function drawTrace() {
  const all = windowSteps();
  const w = all.filter(s => sure(s.posterior)), unsure = all.filter(s => !sure(s.posterior));
  const tx = s => new Date(1000 * (s.window_t_s ?? s.t_s));
  // Uncertain windows: their 5-95 % range in grey, outside the prediction line (which they do not break).
  const ux = [], uy = [];
  for (const s of unsure) { const x = tx(s); ux.push(x, x, null); uy.push(s.posterior.band_lo_mmh, s.posterior.band_hi_mmh, null); }
  const traces = [
    { x: w.map(tx), y: w.map(s => s.posterior.prediction_mmh), name: "prediction", mode: "lines", line: { color: "#1f5fa8" } },
    { x: w.map(tx), y: w.map(s => s.posterior.window_hi_mmh), mode: "lines", line: { width: 0 }, showlegend: false, hoverinfo: "skip" },
    { x: w.map(tx), y: w.map(s => s.posterior.window_lo_mmh), name: "window", mode: "lines", line: { width: 0 },
      fill: "tonexty", fillcolor: "rgba(31,95,168,0.15)", hoverinfo: "skip" },
    { x: ux, y: uy, name: `uncertain (P(err) ≥ ${state.cutoff}): 5-95 %`, mode: "lines", line: { color: "#9e9e9e", width: 2 },
      hoverinfo: "skip" },
    { x: state.readings.map(r => new Date(1000 * r[0])), y: state.readings.map(r => r[1]), name: "disdrometer",
      mode: "markers", marker: { color: "#d96c00", size: 6 } },
    { x: all.map(tx), y: all.map(s => s.posterior.error_prob), name: "error probability", yaxis: "y2", mode: "lines",
      line: { color: "#999", dash: "dot" } },
  ];
  const shapes = [];
  if (!state.follow && state.selected) {
    const x = tx(state.selected);
    shapes.push({ type: "line", x0: x, x1: x, yref: "paper", y0: 0, y1: 1, line: { color: "#c00", width: 1 } });
  }
  Plotly.react("trace-plot", traces, {
    margin: { t: 10, r: 50, b: 40, l: 50 }, height: 280, shapes, legend: { orientation: "h" },
    yaxis: { title: "mm/h", rangemode: "tozero" },
    yaxis2: { overlaying: "y", side: "right", range: [0, 1], title: "p(error)", tickmode: "linear", tick0: 0, dtick: 0.25 },
  }, { displayModeBar: false });
}

function drawStep(step) {
  if (!step || !step.posterior) return;
  const p = step.posterior, certain = sure(p);
  // A number only where the model stands behind it; else "uncertain" with the mixture's 5-95 % range.
  document.getElementById("prediction").textContent = certain ? fmt(p.prediction_mmh) : "uncertain";
  document.getElementById("prediction").classList.toggle("uncertain", !certain);
  document.getElementById("prediction-unit").hidden = !certain;
  document.getElementById("error-prob").textContent = fmt(p.error_prob, 2);
  document.getElementById("window-range").textContent = certain ? `${fmt(p.window_lo_mmh)} – ${fmt(p.window_hi_mmh)} mm/h`
    : `5–95 %: ${fmt(p.band_lo_mmh)} – ${fmt(p.band_hi_mmh)} mm/h`;
  if (p.pdf) {
    Plotly.react("pdf-plot", [{ x: p.grid_mmh, y: p.pdf, mode: "lines", fill: "tozeroy", line: { color: "#1f5fa8" } }],
      { margin: { t: 10, r: 10, b: 40, l: 50 }, height: 240, xaxis: { title: "rain rate (mm/h)" },
        shapes: [{ type: "line", x0: p.prediction_mmh, x1: p.prediction_mmh, yref: "paper", y0: 0, y1: 1, line: { color: "#c00" } }] },
      { displayModeBar: false });
  }
  const th = (state.info && state.info.thresholds_mmh) || p.gate_probs.map((_, i) => i);
  Plotly.react("gates-plot", [{ x: th.map(h => `${h} mm/h`), y: p.gate_probs, type: "bar", marker: { color: "#6a8fc7" } }],
    { margin: { t: 10, r: 10, b: 40, l: 50 }, height: 240, yaxis: { range: [0, 1] } }, { displayModeBar: false });
  document.getElementById("scrub-time").textContent = new Date(1000 * (step.window_t_s ?? step.t_s)).toISOString().slice(11, 21);
}

async function pollTrace() {
  try {
    // A long poll: the answer comes as soon as the next frame is processed.
    const tr = await getJSON(`/api/live/trace?since=${state.since}&wait_s=2`);
    for (const s of tr.steps) { state.steps.push(s); state.since = s.seq; }
    if (state.steps.length > state.capacity) state.steps.splice(0, state.steps.length - state.capacity);
    state.readings = tr.readings;
    const w = windowSteps();
    const scrub = document.getElementById("scrub");
    scrub.max = Math.max(w.length - 1, 0);
    if (state.follow) {
      scrub.value = scrub.max;
      if (w.length) {
        const step = await getJSON(`/api/live/step?seq=${w[w.length - 1].seq}`).catch(() => null);
        drawStep(step);
      }
    }
    if (state.readings.length) document.getElementById("disdro-last").textContent = `${fmt(state.readings[state.readings.length - 1][1])} mm/h`;
    drawTrace();
  } catch (e) { document.getElementById("status-line").textContent = `page: ${e.message}`; }
}

async function pollStatus() {
  try {
    state.cutoff = (await getJSON("/api/cutoff").catch(() => ({ cutoff: state.cutoff }))).cutoff;
    const st = await getJSON("/api/live/status");
    const src = st.source;
    const parts = [`${fmt(st.frame_rate_hz)} fps`, `latency ${fmt(st.latency_ms, 0)} ms (p95 ${fmt(st.latency_p95_ms, 0)})`,
      `CPU ${fmt(st.cpu_ms_per_frame)} ms/frame`, `packets ${src.packets}`, `lost ${src.lost_packets}`,
      `reordered ${src.reordered_packets}`, `refused ${src.rejected_packets}`, `dropped frames ${st.frames_dropped}`,
      `buffer ${st.ring_frames}/${st.ring_capacity} frames`];
    if (st.learning_background) parts.unshift("learning the background…");
    if (st.disdrometer) parts.push(`disdrometer ${st.disdrometer.readings} readings, ${st.disdrometer.rejected} refused`);
    if (st.recording) parts.push(`recording ${st.recording.frames} frames, ${st.recording.mb} MB` +
      (st.recording.mb_per_min !== null ? ` (${st.recording.mb_per_min} MB/min)` : ""));
    const line = document.getElementById("status-line");
    line.textContent = parts.join(" · ");
    // What is wrong, in words (the service's own list): a dead thread first, in red.
    const problems = st.problems || [];
    const box = document.getElementById("problems");
    box.replaceChildren(...problems.map(p => Object.assign(document.createElement("li"), { textContent: p })),
      ...(st.notes || []).map(p => Object.assign(document.createElement("li"), { textContent: p, className: "note" })));
    box.hidden = box.children.length === 0;
    box.classList.toggle("failed", st.healthy === false);
    line.classList.toggle("warn", problems.length > 0);
  } catch (e) { document.getElementById("status-line").textContent = `page: ${e.message}`; }
}

async function start() {
  const cfg = await getJSON("/api/config").catch(() => ({}));
  if (cfg.viser_port) document.getElementById("viser-link").href = `${location.protocol}//${location.hostname}:${cfg.viser_port}/`;
  state.cutoff = cfg.cutoff ?? state.cutoff;
  state.info = await getJSON("/api/live");
  const match = state.info.match;
  if (match && !match.ok) {  // the model was trained on features made otherwise: no estimate at all
    document.getElementById("prediction").textContent = "no estimate";
    document.getElementById("prediction-unit").hidden = true;
    document.getElementById("mismatch").textContent = `${match.note[0].toUpperCase()}${match.note.slice(1)}: start the ` +
      "service with a model trained with the stream's settings (rainfall features / train with them).";
    document.getElementById("mismatch").hidden = false;
  }
  state.capacity = Math.round(state.info.ring_s * 10);
  const s = state.info.settings;
  document.getElementById("live-source").textContent = state.info.source;
  document.getElementById("model-line").textContent =
    `model ${state.info.model} (depth ${state.info.depth}) · crop box ${s.crop_size_m} m · ${s.duration_s} s windows · noise ${s.noise}` +
    (state.info.record_dir ? ` · recording to ${state.info.record_dir}` : "");
  document.getElementById("follow").addEventListener("change", e => { state.follow = e.target.checked; });
  document.getElementById("scrub").addEventListener("input", async e => {
    state.follow = false; document.getElementById("follow").checked = false;
    const w = windowSteps();
    const s2 = w[Number(e.target.value)];
    if (s2) { state.selected = s2; drawStep(await getJSON(`/api/live/step?seq=${s2.seq}`).catch(() => null)); drawTrace(); }
  });
  (async function traceLoop() {
    for (;;) { const t0 = Date.now(); await pollTrace(); if (Date.now() - t0 < 100) await new Promise(r => setTimeout(r, 100)); }
  })();
  pollStatus();
  setInterval(pollStatus, 1000);
}

start();
