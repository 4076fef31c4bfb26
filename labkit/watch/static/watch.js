// labkit watch: the page. It listens to /api/stream (server-sent events), keeps the plots'
// points as the server sends them (only what is new each time) and draws them with Plotly.
// It sends nothing but GET requests: it reads, it cannot command.
"use strict";

const AXES = ["outer", "middle", "inner"];
const COLOURS = ["#1f77b4", "#d62728", "#2ca02c"];
const W = {info: null, state: null, series: {}, events: [], zoom: {}, windows: {}, messages: 0,
           connected: false, closed: false};
window.labkitWatch = W;           // what the page holds, for a look from the browser's console

// plot id -> which series and columns it draws
const PLOTS = {
  "plot-angles": {series: "table", cols: [0, 1, 2], names: AXES, y: "angle (deg)", limits: "position"},
  "plot-rates": {series: "table", cols: [3, 4, 5], names: AXES, y: "rate (deg/s)", limits: "rate"},
  "plot-gyro": {series: "imu", cols: [0, 1, 2], names: ["gyro x", "gyro y", "gyro z"], y: "rate (deg/s)"},
  "plot-accel": {series: "imu", cols: [3, 4, 5], names: ["accel x", "accel y", "accel z"], y: "specific force (m/s²)"},
  "plot-temp": {series: "imu", cols: [6], names: ["temperature"], y: "°C"},
  "plot-pdop": {series: "pdop", cols: [0], names: ["PDOP"], y: "PDOP"},
};
const $ = (id) => document.getElementById(id);

function fmt(x, digits) {
  if (x === null || x === undefined || Number.isNaN(x)) return "–";
  return Number(x).toFixed(digits);
}

function duration(s) {
  if (s === null || s === undefined) return "–";
  if (s < 120) return `${s.toFixed(1)} s`;
  if (s < 7200) return `${Math.floor(s / 60)} min ${Math.round(s % 60)} s`;
  return `${Math.floor(s / 3600)} h ${Math.round((s % 3600) / 60)} min`;
}

function setValue(id, value, text) {
  const el = $(id);
  if (!el) return;
  el.dataset.value = value === null || value === undefined ? "" : String(value);
  el.textContent = text;
}

// -- the records, as the server sends them ------------------------------------------------
function applySeries(name, part) {
  const held = W.series[name];
  const perColumnT = Array.isArray(part.t[0]);
  if (!held || held.gen !== part.gen || part.start === 0) {
    W.series[name] = {gen: part.gen, width: part.width, t: part.t, v: part.v, perColumnT};
    return;
  }
  held.width = part.width;
  if (perColumnT) {
    held.t = held.t.map((col, j) => col.slice(0, part.start).concat(part.t[j]));
  } else {
    held.t = held.t.slice(0, part.start).concat(part.t);
  }
  held.v = held.v.map((col, j) => col.slice(0, part.start).concat(part.v[j]));
}

function onMessage(msg) {
  W.messages += 1;
  if (msg.type === "waiting") {
    $("file").textContent = msg.waiting;
    setStatus("waiting");
    return;
  }
  if (msg.type === "closing") {
    W.closed = true;
    $("conn").textContent = "the watcher has stopped";
    $("conn").classList.add("lost");
    return;
  }
  if (msg.info) {
    W.info = msg.info;
    W.series = {};
    W.events = [];
    $("events").innerHTML = "";
    showInfo();
  }
  W.state = msg.state;
  W.error = msg.error;
  for (const [name, part] of Object.entries(msg.series || {})) applySeries(name, part);
  for (const e of msg.events || []) W.events.push(e);
  addEvents(msg.events || []);
  scheduleRender(Object.keys(msg.series || {}));
}

// -- drawing ------------------------------------------------------------------------------
let pending = new Set();
let frame = null;
function scheduleRender(changed) {
  for (const c of changed) pending.add(c);
  if (frame === null) frame = requestAnimationFrame(() => { frame = null; render(); });
}

function setStatus(word) {
  const el = $("status");
  el.dataset.status = word;
  el.textContent = word;
}

function showInfo() {
  const i = W.info;
  $("file").textContent = i.file;
  $("simulated").hidden = !i.simulated;
  const serial = i.imu_serial === null ? "unknown" : i.imu_serial;
  $("who").textContent = `${i.procedure} · IMU SN ${serial} · mounting ${i.mounting} · ` +
    `operator ${i.operator} · started ${i.start_utc} · ${i.stream_mode}` +
    (i.nominal_rate_hz ? ` at ${i.nominal_rate_hz} Hz` : "") + (i.sim_clock ? ` · clock ${i.sim_clock}` : "");
  $("table-panel").hidden = !i.table;
  $("gps-panel").hidden = !i.gps;
  $("plan-note").textContent = i.plan_note || "";
  const body = $("plan").tBodies[0];
  body.innerHTML = "";
  for (const s of (i.plan ? i.plan.steps : [])) {
    const tr = body.insertRow();
    tr.id = `plan-step-${s.index}`;
    for (const text of [s.index + 1, s.line, s.kind, s.description, duration(s.expected_s), "–"]) {
      tr.insertCell().textContent = text;
    }
  }
  for (const ax of AXES) {
    const lim = i.limits ? i.limits[ax] : null;
    $(`poslim-${ax}`).textContent = !lim ? "–" : lim.position_min_deg === null ? "continuous"
      : `${lim.position_min_deg} .. ${lim.position_max_deg}`;
    $(`ratelim-${ax}`).textContent = lim ? `± ${lim.max_rate_dps}` : "–";
  }
}

function render() {
  if (!W.state || !W.info) return;
  const started = performance.now();
  const s = W.state;
  setStatus(s.status.word);
  $("reason").textContent = s.status.ended ? `${s.status.word}: ${s.status.reason || ""}` : "";
  const err = W.error || "";
  $("error").hidden = !err;
  $("error").textContent = err;
  setValue("run-time", s.now_s, `${fmt(s.now_s, 1)} s`);
  setValue("samples", s.samples, String(s.samples) + (s.catching_up ? " (reading…)" : ""));
  const hb = s.status.heartbeat_utc_s;
  $("flush-age").textContent = hb ? `${Math.max(0, Date.now() / 1000 - hb).toFixed(1)} s ago` +
    ` (${s.status.flushes} flushes)` : "none yet";
  renderProgress(s.progress);
  renderTable(s);
  renderImu(s);
  renderQuality(s);
  renderSafeStop(s.safe_stop);
  if (s.gps) renderGps(s.gps);
  for (const id of Object.keys(PLOTS)) {
    if (pending.has(PLOTS[id].series) || !W.drawn || !W.drawn[id]) drawPlot(id);
  }
  if (pending.has("track") || !(W.drawn && W.drawn["plot-track"])) drawTrack();
  pending = new Set();
  W.renders = (W.renders || 0) + 1;
  W.lastRenderMs = performance.now() - started;      // what one update costs the page
  W.maxRenderMs = Math.max(W.maxRenderMs || 0, W.lastRenderMs);
  if (W.renders === 1) W.firstRenderMs = W.lastRenderMs;
}

function renderProgress(p) {
  const cur = p.current;
  const el = $("step-current");
  el.dataset.index = cur === null ? "" : String(cur);
  const desc = cur === null ? "" : (W.info.plan && W.info.plan.steps[cur]
    ? W.info.plan.steps[cur].kind : p.descriptions[String(cur)] || "");
  el.textContent = cur === null ? "–" : `${cur + 1}/${p.steps_total} ${desc}` +
    (W.state.status.ended ? " (the run has ended)" : "");
  setValue("step-left", p.step_left_s, duration(p.step_left_s));
  setValue("time-left", p.total_left_s, duration(p.total_left_s));
  const rows = $("plan").tBodies[0].rows;
  for (const tr of rows) {
    const k = Number(tr.id.replace("plan-step-", ""));
    const started = p.started[String(k)];
    tr.className = k === cur && !W.state.status.ended ? "current"
      : started !== undefined ? "done" : "";
    tr.cells[5].textContent = started === undefined ? "–" : `${fmt(started, 1)} s`;
  }
}

function renderTable(s) {
  const t = s.latest_table;
  setValue("table-t", t ? t.t_s : null, t ? fmt(t.t_s, 2) : "–");
  $("telemetry-rows").textContent = String(s.telemetry_rows);
  AXES.forEach((ax, k) => {
    setValue(`angle-${ax}`, t ? t.position_deg[k] : null, t ? fmt(t.position_deg[k], 3) : "–");
    setValue(`rate-${ax}`, t ? t.rate_dps[k] : null, t ? fmt(t.rate_dps[k], 4) : "–");
    if (t) $(`angle-${ax}`).dataset.t = String(t.t_s);
  });
}

function renderImu(s) {
  const l = s.latest_imu;
  if (!l) return;
  const v = l.values;
  $("imu-now").textContent = `at ${fmt(l.t_s, 2)} s: gyro ${fmt(v[0], 4)}, ${fmt(v[1], 4)}, ` +
    `${fmt(v[2], 4)} deg/s · accel ${fmt(v[3], 4)}, ${fmt(v[4], 4)}, ${fmt(v[5], 4)} m/s² · ` +
    `${fmt(v[6], 2)} °C · sample times: ${s.imu_basis === "model" ? "the unit's clock model"
      : s.imu_basis === "host" ? "host receive times (the clock model is fitted at the end)"
      : "as stored"}`;
}

function renderQuality(s) {
  const q = s.quality;
  const tm = q.timing || {};
  const rows = [
    ["good packets", q.good_packets], ["bad packets (checksum)", q.bad_packets],
    ["bytes skipped", q.skipped_bytes], ["samples in the file", s.samples],
    ["gaps (> 1.5 periods)", tm.gaps], ["times that went back", tm.backward],
    ["duplicates", tm.duplicates],
    ["longest interval", tm.longest_interval_s === undefined ? undefined
      : `${(1000 * tm.longest_interval_s).toFixed(1)} ms`],
  ];
  const rs = q.run_summary;
  if (rs) rows.push(["lost in records (the run's count)", rs.loss_fraction === null ? "n/a"
    : `${(100 * rs.loss_fraction).toFixed(3)} % (${rs.recorded_in_segments} of ${rs.expected_in_segments})`]);
  const body = $("quality").tBodies[0];
  body.innerHTML = "";
  for (const [k, v] of rows) {
    const tr = body.insertRow();
    tr.insertCell().textContent = k;
    const td = tr.insertCell();
    td.textContent = v === undefined || v === null ? "–" : String(v);
    if ((k.startsWith("bad") || k.startsWith("gaps")) && v) tr.className = "warn";
  }
  const rec = $("records").tBodies[0];
  rec.innerHTML = "";
  for (const seg of s.segments) {
    if (seg.kind === "warmup") continue;
    const tr = rec.insertRow();
    for (const text of [seg.label, seg.kind, fmt(seg.t_start_s, 1),
                        seg.t_end_s === null ? "open" : fmt(seg.t_end_s, 1),
                        seg.recorded ?? "–", seg.expected ?? "–", seg.lost ?? "–"]) {
      tr.insertCell().textContent = text;
    }
  }
}

function renderSafeStop(st) {
  const el = $("safe-stop");
  el.dataset.state = st.state;
  el.dataset.t = st.t_s === null ? "" : String(st.t_s);
  const word = {confirmed: "", "not-confirmed": "", pending: "not yet: ", none: "",
                "never-commanded": "", unknown: ""}[st.state] || "";
  el.textContent = word + (st.summary || "the table's safe stop ends every run") +
    (st.t_s !== null && st.t_s !== undefined ? ` at run time ${fmt(st.t_s, 2)} s` : "");
  const ol = $("safe-lines");
  ol.innerHTML = "";
  for (const ln of st.lines) {
    const li = document.createElement("li");
    li.textContent = `${fmt(ln.t_s, 2)} s  ${ln.text}`;
    if (!ln.ok) li.className = "bad";
    ol.appendChild(li);
  }
}

function addEvents(events) {
  const ol = $("events");
  const atBottom = ol.scrollTop + ol.clientHeight >= ol.scrollHeight - 4;
  for (const e of events) {
    const li = document.createElement("li");
    li.className = e.level;
    if (e.message.startsWith("safe stop:") || e.message.startsWith("table safe:")) li.classList.add("safe");
    if (e.message.startsWith("TABLE NOT CONFIRMED SAFE")) li.classList.add("unsafe");
    li.textContent = `${fmt(e.t_s, 2).padStart(9)} s  ${e.level.padEnd(7)} ${e.message}`;
    ol.appendChild(li);
  }
  while (ol.children.length > 3000) ol.removeChild(ol.firstChild);
  if (atBottom) ol.scrollTop = ol.scrollHeight;
  $("events-count").textContent = W.state ? `(${W.state.events_total})` : "";
}

function renderGps(g) {
  const l = g.latest;
  $("gps-now").textContent = !l ? "no epoch yet" :
    `${l.has_fix ? "fix" : "NO FIX"} (${l.solution}) · ${l.n_sats} satellites · PDOP ${fmt(l.pdop, 1)}` +
    ` · HDOP ${fmt(l.hdop, 1)} · ${fmt(l.lat_deg, 7)}°, ${fmt(l.lon_deg, 7)}°, ${fmt(l.h_m, 1)} m · ` +
    `${g.fixes} epochs with a fix, ${g.no_fix} without · ${g.outages_total} outages`;
  const body = $("outages").tBodies[0];
  body.innerHTML = "";
  for (const o of g.outages.slice(-50)) {
    const tr = body.insertRow();
    for (const text of [fmt(o.t_start_s, 1), o.t_end_s === null ? "going on" : fmt(o.t_end_s, 1),
                        fmt(o.duration_s, 1), o.what]) tr.insertCell().textContent = text;
  }
}

// -- plots --------------------------------------------------------------------------------
function limitShapes(id, spec, lo, hi) {
  // The station's limits, when they are near enough the data to read beside it; the table
  // above gives them always.
  if (!spec.limits || !W.info.limits) return {shapes: [], note: ""};
  const shapes = [];
  const off = [];
  const span = Math.max(hi - lo, 1e-9);
  AXES.forEach((ax, k) => {
    const lim = W.info.limits[ax];
    const ys = spec.limits === "position"
      ? (lim.position_min_deg === null ? [] : [lim.position_min_deg, lim.position_max_deg])
      : [-lim.max_rate_dps, lim.max_rate_dps];
    for (const y of ys) {
      if (y < lo - 3 * span || y > hi + 3 * span) { off.push(`${ax} ${y}`); continue; }
      shapes.push({type: "line", xref: "paper", x0: 0, x1: 1, y0: y, y1: y,
                   line: {color: COLOURS[k], dash: "dash", width: 1}});
    }
  });
  return {shapes, note: off.length ? `limits off scale: ${off.join(", ")}` : ""};
}

function traces(spec, data) {
  return spec.cols.map((c, j) => ({
    x: data.perColumnT ? data.t[c] : data.t, y: data.v[c], name: spec.names[j], type: "scatter",
    mode: "lines", line: {width: 1, color: spec.cols.length > 1 ? COLOURS[j] : "#444"},
    hoverinfo: "x+y+name",
  }));
}

function drawPlot(id) {
  const spec = PLOTS[id];
  const el = $(id);
  if (!el || el.offsetParent === null) return;
  if (W.zoom[id]) return;                           // a zoomed plot holds its window
  const data = W.series[spec.series];
  if (!data) return;
  W.drawn = W.drawn || {};
  const tr = traces(spec, data);
  let lo = Infinity, hi = -Infinity;
  for (const t of tr) for (const y of t.y) if (y !== null) { lo = Math.min(lo, y); hi = Math.max(hi, y); }
  const lim = limitShapes(id, spec, lo, hi);
  const layout = {margin: {l: 55, r: 10, t: 22, b: 30}, showlegend: spec.cols.length > 1,
                  legend: {orientation: "h", y: 1.15}, uirevision: id, shapes: lim.shapes,
                  xaxis: {title: {text: "run time (s)"}}, yaxis: {title: {text: spec.y}},
                  annotations: lim.note ? [{text: lim.note, xref: "paper", yref: "paper", x: 1,
                                            y: 0.98, xanchor: "right", yanchor: "top",
                                            showarrow: false, font: {size: 10}}] : []};
  Plotly.react(el, tr, layout, {responsive: true, displaylogo: false});
  if (!W.drawn[id]) {
    el.on("plotly_relayout", (ev) => onZoom(id, ev));
  }
  W.drawn[id] = true;
}

function drawTrack() {
  const el = $("plot-track");
  const data = W.series.track;
  if (!data || el.offsetParent === null) return;
  W.drawn = W.drawn || {};
  const tr = [{x: data.v[1], y: data.v[0], type: "scatter", mode: "lines+markers",
               marker: {size: 3}, line: {width: 1}, name: "track", text: data.t,
               hovertemplate: "E %{x:.1f} m, N %{y:.1f} m, t %{text:.1f} s<extra></extra>"}];
  Plotly.react(el, tr, {margin: {l: 55, r: 10, t: 10, b: 40}, uirevision: "track",
                        xaxis: {title: {text: "east (m)"}}, yaxis: {title: {text: "north (m)"},
                        scaleanchor: "x"}}, {responsive: true, displaylogo: false});
  W.drawn["plot-track"] = true;
}

async function onZoom(id, ev) {
  const spec = PLOTS[id];
  if (ev["xaxis.autorange"] || ev.autosize) {
    if (W.zoom[id]) { W.zoom[id] = null; drawPlot(id); }
    return;
  }
  const t0 = ev["xaxis.range[0]"], t1 = ev["xaxis.range[1]"];
  if (t0 === undefined || t1 === undefined || spec.series === "pdop") return;
  W.zoom[id] = [t0, t1];
  const width = Math.max(200, Math.round($(id).clientWidth * 2));
  const r = await fetch(`/api/window?series=${spec.series}&t0=${t0}&t1=${t1}&points=${4 * width}`);
  if (!r.ok || !W.zoom[id]) return;
  const got = await r.json();
  W.windows[id] = got;
  const tr = spec.cols.map((c, j) => ({x: got.t[c], y: got.v[c]}));
  Plotly.restyle($(id), {x: tr.map((t) => t.x), y: tr.map((t) => t.y)});
  $(id).dataset.fullRate = String(got.full_rate);
}

// -- the connection -----------------------------------------------------------------------
function connect() {
  const src = new EventSource("/api/stream");
  src.onopen = () => { W.connected = true; $("conn").textContent = "live"; $("conn").classList.remove("lost"); };
  src.onerror = () => {
    W.connected = false;
    if (!W.closed) { $("conn").textContent = "connection lost, retrying"; $("conn").classList.add("lost"); }
  };
  src.onmessage = (ev) => onMessage(JSON.parse(ev.data));
}
connect();
