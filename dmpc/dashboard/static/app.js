// The dmpc dashboard's page: one event stream (/events) brings a Snapshot, then Updates
// (dmpc/dashboard/view.py has their fields). The page keeps what it was sent and draws it; the
// time slider picks the step shown (a finished step's detail comes from /api/detail/<step>).
"use strict";

const K0 = 273.15;
const COMPACT_ABOVE = 24;  // rooms: more, and the grid's tiles shrink to a name and a number
const state = {
  run: null, steps: [], details: {}, live: null, zones: {}, events: [], lastSeq: 0,
  tally: null, kpis: null, ended: false, selected: null, cursor: null, connected: false, reconnects: 0,
};
const $ = (id) => document.getElementById(id);
const charts = {};
let source = null;
let renderQueued = false;

// -- the stream -------------------------------------------------------------------------------
function connect() {
  if (source) source.close();
  source = new EventSource("/events");
  source.onopen = () => { state.connected = true; scheduleRender(); };
  source.onerror = () => { state.connected = false; scheduleRender(); };  // EventSource reconnects by itself
  source.onmessage = (e) => {
    const msg = JSON.parse(e.data);
    if (msg.type === "snapshot") applySnapshot(msg); else applyUpdate(msg);
    scheduleRender();
  };
}

function applySnapshot(s) {
  state.run = s.run; state.steps = s.steps.slice(); state.live = s.live; state.zones = s.zones;
  state.events = s.events.slice(); state.lastSeq = s.events.length ? s.events[s.events.length - 1].seq : 0;
  state.tally = s.tally; state.kpis = s.kpis; state.ended = s.ended;
  if (s.live) state.details[s.live.step] = s.live;
  if (state.selected === null && s.run.rooms.length) state.selected = s.run.rooms[0].id;
  buildGrid();
}

function applyUpdate(u) {
  for (const step of u.steps) {
    if (step.step > state.steps.length) {  // an update was dropped for this page: start again from a snapshot
      state.reconnects += 1; connect(); return;
    }
    state.steps[step.step] = step;
  }
  for (const detail of u.finished || []) {  // a step's last word, which the rate-bounded live detail may have missed
    state.details[detail.step] = detail;
    if (state.live && state.live.step === detail.step) state.live = detail;
  }
  if (u.live) { state.live = u.live; state.details[u.live.step] = u.live; }
  if (u.zones) state.zones = u.zones;
  for (const ev of u.events) if (ev.seq > state.lastSeq) { state.events.push(ev); state.lastSeq = ev.seq; }
  if (state.events.length > 500) state.events.splice(0, state.events.length - 500);
  if (u.tally) state.tally = u.tally;
  state.ended = u.ended;
}

function scheduleRender() {
  if (renderQueued) return;
  renderQueued = true;
  requestAnimationFrame(() => { renderQueued = false; render(); });
}

// -- helpers ----------------------------------------------------------------------------------
const fmt = (v, d = 2) => (v === null || v === undefined || Number.isNaN(v) ? "–" : Number(v).toFixed(d));
const celsius = (k) => (k === null || k === undefined ? null : k - K0);
const roomIndex = (id) => state.run.rooms.findIndex((r) => r.id === id);

function shownStep() {  // the finished step the page shows: the slider's, or the latest
  if (!state.steps.length) return null;
  return state.cursor === null ? state.steps.length - 1 : Math.min(state.cursor, state.steps.length - 1);
}

function shownDetail() {  // the step whose predictions are drawn: the live one when following
  if (state.cursor === null) {
    // a step that has only started has no prediction yet: the last step's stays until it has
    const live = state.live;
    if (live && !Object.keys(live.predicted_K).length && state.details[live.step - 1]) return state.details[live.step - 1];
    return live;
  }
  const j = shownStep();
  if (state.details[j]) return state.details[j];
  fetchDetail(j);
  return null;
}

const pending = new Set();
function fetchDetail(j) {
  if (pending.has(j) || state.run.source === "run directory") return;
  pending.add(j);
  fetch(`/api/detail/${j}`).then((r) => (r.ok ? r.json() : null)).then((d) => {
    pending.delete(j);
    if (d) { state.details[j] = d; scheduleRender(); }
  }).catch(() => pending.delete(j));
}

function clock(stepIndex) {  // the building's local date and time at the start of a step
  // the scenario's start is local time without an offset: reckoned as UTC, so the browser's zone never shifts it
  const start = /[zZ]|[+-]\d\d:\d\d$/.test(state.run.start) ? state.run.start : state.run.start + "Z";
  const t = new Date(new Date(start).getTime() + stepIndex * state.run.sampling_s * 1000);
  return t.toISOString().slice(0, 16).replace("T", " ");
}

// a flow scale from 0 (an all-zero series would otherwise get uPlot's 0-100)
const flowRange = (u, min, max) => [0, Math.max((max || 0) * 1.1, 1e-3)];
// an x axis of one point (the first step) spans a step: uPlot would widen it to 0-100 before asking,
// so the range is read off the data
const spanRange = (width) => (u) => {
  const xs = u.data[0];
  if (!xs || !xs.length) return [0, width()];
  return [xs[0], Math.max(xs[xs.length - 1], xs[0] + width())];
};
const stepHours = () => (state.run ? state.run.sampling_s / 3600 : 0.25);
const expValues = (u, vals) => vals.map((v) => (v === null ? "" : v.toExponential(0)));
const flowValues = (u, vals) => vals.map((v) => (v === null ? "" : Number(v.toPrecision(3)).toString()));

function comfortClass(air, lower, upper) {
  if (air === null || air === undefined || lower === null || upper === null || lower === undefined) return "unknown";
  if (air < lower - 1e-3) return "below";
  if (air > upper + 1e-3) return "above";
  return "inband";
}

// -- the room grid ------------------------------------------------------------------------------
function buildGrid() {
  const grid = $("grid");
  grid.textContent = "";
  const groups = new Map();
  for (const room of state.run.rooms) {
    const key = room.circuit || "no CCA circuit";
    if (!groups.has(key)) groups.set(key, []);
    groups.get(key).push(room);
  }
  for (const [circuit, rooms] of groups) {
    const box = document.createElement("div");
    box.className = "circuit" + (state.run.rooms.length > COMPACT_ABOVE ? " compact" : "");
    box.innerHTML = `<h4>${groups.size > 1 ? "circuit " : ""}${circuit} · ${rooms.length} rooms</h4>`;
    const tiles = document.createElement("div");
    tiles.className = "tiles";
    for (const room of rooms) {
      const tile = document.createElement("div");
      tile.className = "room unknown";
      tile.dataset.room = room.id;
      tile.innerHTML = `<b>${room.id}</b><span class="temp">–</span><span class="status"></span>`;
      tile.onclick = () => { state.selected = room.id; rebuildRoomCharts(); scheduleRender(); };
      tiles.appendChild(tile);
    }
    box.appendChild(tiles);
    grid.appendChild(box);
  }
  rebuildRoomCharts();
}

function renderGrid(j) {
  const step = j === null ? null : state.steps[j];
  const compact = state.run.rooms.length > COMPACT_ABOVE;
  const counts = {};
  for (const tile of document.querySelectorAll(".room")) {
    const id = tile.dataset.room, r = roomIndex(id);
    const zone = state.zones[id] || { status: "waiting" };
    // following a live run: each zone's status now; a step picked with the slider, or a finished
    // run (whose agents have all left): the controller the room had in that step
    const now = state.cursor === null && state.run.source === "live";
    const status = now || !step ? zone.status : (step.fallback[r] ? "fallback" : "mpc");
    counts[status] = (counts[status] || 0) + 1;
    const air = step ? step.air_K[r] : null;
    tile.className = `room ${comfortClass(air, step && step.lower_K[r], step && step.upper_K[r])} ${status}${id === state.selected ? " selected" : ""}`;
    tile.dataset.airK = air === null ? "" : String(air);
    tile.dataset.status = status;
    // a large building's tiles are small: one decimal, no unit
    tile.querySelector(".temp").textContent = air === null ? "–" : compact ? fmt(celsius(air), 1) : `${fmt(celsius(air), 2)} °C`;
    tile.querySelector(".status").textContent = status.replace("_", " ");
  }
  $("rooms-summary").textContent = Object.entries(counts).map(([s, n]) => `${n} ${s.replace("_", " ")}`).join(" · ");
}

// -- charts -------------------------------------------------------------------------------------
function chartWidth(id) { return Math.max($(id).clientWidth || 400, 300); }

function makeChart(id, opts, data) {
  if (charts[id]) charts[id].destroy();
  $(id).textContent = "";
  charts[id] = new uPlot({ width: chartWidth(id), height: 170, legend: { live: false }, ...opts }, data, $(id));
}

function rebuildRoomCharts() {
  if (!state.run) return;
  const hours = { x: { time: false, range: spanRange(stepHours) } };
  makeChart("chart-temperature", {
    scales: hours,
    axes: [{ label: "h since start" }, { label: "°C" }],
    series: [{}, { label: "measured", stroke: "#1d232a", width: 2 }, { label: "band low", stroke: "#3fa34d", dash: [4, 3] },
      { label: "band high", stroke: "#d64541", dash: [4, 3] }, { label: "predicted", stroke: "#8e44ad", width: 1.5 }],
  }, [[], [], [], [], []]);
  const room = state.run.rooms[roomIndex(state.selected)];
  const circuit = room ? room.circuit : null;
  const members = circuit ? state.run.rooms.filter((r) => r.circuit === circuit).map((r) => r.id) : [];
  charts.ccaMembers = members;
  $("cca-circuit").textContent = circuit || "– (the room is on no circuit)";
  const palette = ["#3b82c4", "#e67e22", "#16a085", "#8e44ad", "#c0392b", "#7f8c8d", "#2c3e50", "#d35400"];
  makeChart("chart-cca", {
    legend: { live: false, show: members.length <= 8 },  // 24 copies need no legend: the selected room's is the thicker line
    scales: { ...hours, y: { range: flowRange } },
    axes: [{ label: "h since start" }, { label: "kg/s", values: flowValues, size: 60 }],
    series: [{}, { label: "global", stroke: "#1d232a", width: 3 },
      ...members.map((id, i) => ({ label: id, stroke: palette[i % palette.length], width: id === state.selected ? 2 : 1 }))],
  }, [[], [], ...members.map(() => [])]);
  makeChart("chart-inputs", {
    scales: { ...hours, y: { range: flowRange }, frac: { range: [0, 1] } },
    axes: [{ label: "h since start" }, { label: "kg/s", values: flowValues, size: 60 }, { side: 1, scale: "frac", label: "blind", grid: { show: false } }],
    series: [{}, { label: "convector kg/s", stroke: "#d64541", paths: uPlot.paths.stepped({ align: 1 }) },
      { label: "CCA kg/s", stroke: "#3b82c4", paths: uPlot.paths.stepped({ align: 1 }) },
      { label: "blind position", stroke: "#b36b00", scale: "frac", paths: uPlot.paths.stepped({ align: 1 }) }],
  }, [[], [], [], []]);
}

function buildAdmmChart() {
  makeChart("chart-admm", {
    scales: { x: { time: false, range: spanRange(() => 1) }, res: { distr: 3 }, it: { range: [0, Math.max(2, (state.tally && state.tally.iterations_max) || 1) + 1] } },
    axes: [{ label: "step" }, { scale: "res", label: "residual (log)", values: expValues, size: 60 },
      { side: 1, scale: "it", label: "iterations", grid: { show: false } }],
    series: [{}, { label: "iterations", scale: "it", stroke: "#1d232a", width: 0, points: { show: true, size: 6, fill: "#1d232a" } },
      { label: "primal kg/s", scale: "res", stroke: "#3b82c4" }, { label: "dual kg/s", scale: "res", stroke: "#16a085" },
      { label: "Nash K", scale: "res", stroke: "#8e44ad" }],
  }, [[], [], [], [], []]);
}

function renderRoom(j, detail) {
  const r = roomIndex(state.selected);
  if (r < 0) return;
  const room = state.run.rooms[r];
  const dt_h = state.run.sampling_s / 3600;
  const step = j === null ? null : state.steps[j];
  const zone = state.zones[room.id] || { status: "waiting", since_step: 0 };
  const live = state.cursor === null && state.run.source === "live";
  $("room-name").textContent = room.id;
  $("room-facts").textContent = `${room.circuit ? "circuit " + room.circuit : "no CCA circuit"} · neighbours ${room.neighbours.join(", ") || "none"}` +
    (live ? ` · ${zone.status.replace("_", " ")} since step ${zone.since_step}` : "");
  const values = step ? [
    ["air", `${fmt(celsius(step.air_K[r]))} °C`], ["band", `${fmt(celsius(step.lower_K[r]), 1)} – ${fmt(celsius(step.upper_K[r]), 1)} °C`],
    ["convector", `${fmt(step.inputs.convector_mass_flow_kg_s[r], 4)} kg/s`], ["CCA", `${fmt(step.inputs.cca_mass_flow_kg_s[r], 4)} kg/s`],
    ["blind", fmt(step.inputs.blind_position[r], 2)], ["light", `${fmt(step.inputs.artificial_illuminance_lux[r], 0)} lux`],
    ["discomfort", `${fmt(step.discomfort_Kh[r], 3)} Kh`], ["controller", step.fallback[r] ? "fallback" : "MPC"],
  ] : [];
  const gain = detail && detail.heat_gain_W ? detail.heat_gain_W[room.id] : undefined;
  if (gain !== undefined && gain !== null) values.push(["model misses", `${fmt(gain, 0)} W on the air`]);
  $("room-values").innerHTML = values.map(([k, v]) => `<div><span>${k}</span> ${v}</div>`).join("");

  // temperature: the measured history up to the step shown, then the prediction made in it
  const upto = j === null ? 0 : j + 1;
  const start = detail ? detail.step : upto;
  const predicted = detail && detail.predicted_K[room.id];
  const n = Math.max(upto, predicted ? start + predicted.length : 0);
  const x = [], meas = [], lo = [], hi = [], pred = [];
  for (let k = 0; k < n; k++) {
    x.push((k + 1) * dt_h);
    const s = k < upto ? state.steps[k] : null;
    meas.push(s ? celsius(s.air_K[r]) : null);
    const i = k - start;
    const fLo = detail && detail.lower_K[room.id], fHi = detail && detail.upper_K[room.id];
    lo.push(s && s.lower_K[r] !== null ? celsius(s.lower_K[r]) : (fLo && i >= 0 && i < fLo.length ? celsius(fLo[i]) : null));
    hi.push(s && s.upper_K[r] !== null ? celsius(s.upper_K[r]) : (fHi && i >= 0 && i < fHi.length ? celsius(fHi[i]) : null));
    pred.push(predicted && i >= 0 && i < predicted.length ? celsius(predicted[i]) : null);
  }
  charts["chart-temperature"].setData([x, meas, lo, hi, pred]);

  // the consensus of the step shown: global CCA and every local copy of the room's circuit
  const members = charts.ccaMembers || [];
  const circuit = room.circuit;
  const global = detail && circuit ? detail.cca_global_kg_s[circuit] : null;
  const h = global ? global.length : 0;
  const cx = [];
  for (let i = 0; i < h; i++) cx.push((start + i) * dt_h);
  charts["chart-cca"].setData([cx, global || [], ...members.map((id) => (detail && detail.cca_local_kg_s[id]) || cx.map(() => null))]);

  const ix = [], conv = [], cca = [], blind = [];
  for (let k = 0; k < upto; k++) {
    const s = state.steps[k];
    ix.push(k * dt_h);
    conv.push(s.inputs.convector_mass_flow_kg_s[r]); cca.push(s.inputs.cca_mass_flow_kg_s[r]); blind.push(s.inputs.blind_position[r]);
  }
  charts["chart-inputs"].setData([ix, conv, cca, blind]);
}

function renderAdmm(j, detail) {
  const upto = j === null ? 0 : j + 1;
  const pos = (v) => (v === null || v === undefined || v <= 0 ? null : v);
  const x = [], it = [], p = [], d = [], nash = [];
  for (let k = 0; k < upto; k++) {
    const s = state.steps[k];
    x.push(k); it.push(s.iterations); p.push(pos(s.primal_residual)); d.push(pos(s.dual_residual)); nash.push(pos(s.nash_residual));
  }
  const itMax = Math.max(2, ...it) + 1;
  if (!charts.admmMax || charts.admmMax < itMax) { charts.admmMax = itMax; buildAdmmChart(); charts["chart-admm"].setScale("it", { min: 0, max: itMax }); }
  charts["chart-admm"].setData([x, it, p, d, nash]);
  const now = detail && detail.residuals.length ? detail.residuals[detail.residuals.length - 1] : null;
  $("admm-now").textContent = detail ? `step ${detail.step}: iteration ${detail.iteration}, ${detail.status}` +
    (now ? ` · primal ${fmt(now.primal_residual, 5)} · dual ${fmt(now.dual_residual, 5)} · Nash ${fmt(now.nash_residual, 4)}` : "") : "";
}

function renderKpis() {
  const t = state.tally;
  if (!t) return;
  const rows = [["steps", t.steps], ["discomfort", `${fmt(t.discomfort_Kh, 3)} Kh`], ["iterations", `mean ${fmt(t.iterations_mean, 2)}, max ${t.iterations_max}`],
    ["fallback steps", t.fallback_steps_by_room.reduce((a, b) => a + b, 0)], ["solver failures", t.solver_failures], ["rejected payloads", t.messages_rejected]];
  const k = state.kpis;
  if (k) {
    rows.push(["energy (kpis.json)", `${fmt(k.energy_kJ, 0)} kJ`], ["discomfort (kpis.json)", `${fmt(k.discomfort_Kh, 3)} Kh`],
      ["consensus MAE", `${Number(k.consensus_mae).toExponential(2)} kg/s`], ["computation", `${fmt(k.computation_s, 1)} s`]);
  }
  $("kpis").innerHTML = rows.map(([a, b]) => `<div><span>${a}</span> ${b}</div>`).join("");
}

function renderEvents() {
  const items = state.events.slice(-150).reverse();
  $("events").innerHTML = items.map((e) => `<li>step ${e.step ?? "–"} · <span class="ev ${e.event}">${e.event.replaceAll("_", " ")}</span>` +
    `${e.zone ? " · " + e.zone : ""}${e.detail ? ` <span class="muted">${e.detail}</span>` : ""}</li>`).join("");
}

// -- the whole page ---------------------------------------------------------------------------
function render() {
  if (!state.run) return;
  const run = state.run;
  $("scenario").textContent = run.scenario + (run.strategy ? ` · ${run.strategy}` : "");
  $("source").textContent = run.source;
  $("source").className = "badge" + (run.source === "live" ? " live" : "");
  $("location").textContent = run.location;
  $("steps-done").textContent = String(state.steps.length);
  $("steps-planned").textContent = run.planned_steps ? ` / ${run.planned_steps}` : "";
  const conn = $("connection");
  conn.textContent = state.ended ? (run.source === "live" ? "run ended" : "finished run") : state.connected ? "connected" : "connection lost";
  conn.className = "badge " + (state.ended ? "ended" : state.connected ? "live" : "lost");

  const slider = $("slider");
  slider.max = String(Math.max(state.steps.length - 1, 0));
  const j = shownStep();
  if (state.cursor === null && j !== null) slider.value = String(j);
  $("slider-label").textContent = j === null ? "no step finished yet" : `step ${j} · ${clock(j)} – ${clock(j + 1).slice(11)}`;
  $("sim-time").textContent = j === null ? "" : clock(j + 1);
  const detail = shownDetail();
  renderGrid(j);
  renderRoom(j, detail);
  renderAdmm(j, detail);
  renderKpis();
  renderEvents();
  $("footer").textContent = `uPlot ${"1.6.32"} · served by dmpc dashboard · ${state.reconnects} resynchronisations after dropped updates`;
  document.body.dataset.ready = "1";
}

$("slider").addEventListener("input", (e) => {
  state.cursor = Number(e.target.value);
  $("follow").checked = false;
  scheduleRender();
});
$("follow").addEventListener("change", (e) => { state.cursor = e.target.checked ? null : shownStep(); scheduleRender(); });
window.addEventListener("resize", () => { rebuildRoomCharts(); charts.admmMax = 0; scheduleRender(); });
connect();
