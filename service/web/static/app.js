// The ViTaPEs page: plain JavaScript over the service's own HTTP API (no build step, no libraries).
// URLs are relative, so the page also works behind a proxy that serves the API under a path prefix.
"use strict";

const STATS_EVERY_MS = 1000;
const STATS_POINTS = 120; // two minutes of history on the live charts
const COLORS = { throughput: "#2563eb", p50: "#16a34a", p90: "#d97706", p99: "#dc2626" };

const state = {
  files: { visual: null, tactile: null, tactile_b: null },
  needsTactileB: false,
  examples: [],
  history: [],
};

const $ = (selector) => document.querySelector(selector);

function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs)) {
    if (key === "class") node.className = value;
    else if (key === "style") node.style.cssText = value;
    else node.setAttribute(key, value);
  }
  for (const child of children) node.append(child);
  return node;
}

function fmt(value, digits = 1) {
  return Number(value).toFixed(digits);
}

function kib(bytes) {
  return bytes < 1024 ? `${bytes} B` : `${fmt(bytes / 1024)} KiB`;
}

// -- the API key ---------------------------------------------------------------------------------
// A server with VITAPES_API_KEY_SCOPE=all answers 401 without a key: the page then asks for one and
// sends it on every request. It lives in this tab's sessionStorage only.
const KEY_ITEM = "vitapes-api-key";

function api(path, options = {}) {
  const key = sessionStorage.getItem(KEY_ITEM);
  const headers = { ...(options.headers || {}) };
  if (key) headers.Authorization = `Bearer ${key}`;
  return fetch(path, { ...options, headers });
}

function askForKey(message) {
  $("#key-box").hidden = false;
  $("#key-message").textContent = message;
}

function useKey() {
  const key = $("#api-key").value.trim();
  if (key) sessionStorage.setItem(KEY_ITEM, key);
  else sessionStorage.removeItem(KEY_ITEM);
  loadModels().then(loadModel);
}

// -- the model in use ---------------------------------------------------------------------------
// -- the model ------------------------------------------------------------------------------------
// A server may serve several models (GET /models); the one chosen here is named in every request
// (`model`), and empty means the server's default.
function chosenModel() {
  return $("#model-select").value;
}

function withModel(path) {
  const model = chosenModel();
  if (!model) return path;
  return `${path}${path.includes("?") ? "&" : "?"}model=${encodeURIComponent(model)}`;
}

async function loadModels() {
  const select = $("#model-select");
  try {
    const r = await api("models");
    if (!r.ok) return;
    const listed = await r.json();
    // The default model is the empty choice: requests then name no model, as any client's would.
    const ready = listed.models.filter((m) => m.state === "ready");
    const label = (m) => `${m.name} v${m.version}`;
    const first = ready.filter((m) => m.name === listed.default).map((m) => el("option", { value: "" }, `${label(m)} (default)`));
    const others = ready.filter((m) => m.name !== listed.default).map((m) => el("option", { value: m.name }, label(m)));
    select.replaceChildren(...first, ...others);
    select.value = "";
  } catch {
    // an older server without /models: the default model only
  }
}

async function loadModel() {
  const box = $("#model");
  try {
    const r = await api(withModel("model"));
    const info = await r.json();
    if (r.status === 401 || r.status === 403) {
      askForKey(r.status === 401 ? "this server needs an API key" : "that API key is wrong");
    } else if (r.ok) {
      $("#key-box").hidden = !sessionStorage.getItem(KEY_ITEM);
      $("#key-message").textContent = "";
    }
    if (!r.ok) throw new Error(errorText(r.status, info));
    const engine = info.engine || {};
    state.needsTactileB = (info.architecture || {}).tactile_channels === 6 || (info.inputs || {}).tactile_b != null;
    document.querySelector('.drop[data-field="tactile_b"]').hidden = !state.needsTactileB;
    showSensors(info);
    const heads = (info.outputs.heads || []).map((h) => `${h.name} (${h.labels.length})`).join(", ");
    box.replaceChildren(
      el("div", { class: "model-name" }, `${info.name} `, el("span", { class: "muted" }, `v${info.version}`)),
      el("div", {}, `engine ${engine.runtime || "?"} ${engine.precision || ""}`),
      el("div", { class: "muted small" }, `heads: ${heads}; ${info.references} references`),
    );
  } catch (err) {
    box.replaceChildren(el("span", { class: "error-inline" }, `model unavailable: ${err.message}`));
  }
  updateButton();
}

// A model fed difference frames subtracts the tactile sensor's no-contact frame: offer its sensors,
// the training sensor first (what the service uses when none is named).
function showSensors(info) {
  const reference = (info.preprocess || {}).tactile_reference;
  const select = $("#sensor");
  $("#sensor-option").hidden = !reference;
  if (!reference) return;
  const names = (info.sensors || []).filter((n) => n !== reference.trained_on);
  select.replaceChildren(...[reference.trained_on, ...names].map((n) => el("option", { value: n }, n)));
}

// -- images: drop, choose, or an example ---------------------------------------------------------
function setImage(field, file) {
  const zone = document.querySelector(`.drop[data-field="${field}"]`);
  const img = zone.querySelector("img");
  if (img.src) URL.revokeObjectURL(img.src);
  state.files[field] = file;
  img.src = URL.createObjectURL(file);
  img.hidden = false;
  zone.querySelector(".drop-name").textContent = `${file.name}, ${kib(file.size)}`;
  zone.classList.add("filled");
  updateButton();
}

function wireDrop(zone) {
  const field = zone.dataset.field;
  const input = zone.querySelector("input[type=file]");
  input.addEventListener("change", () => input.files[0] && setImage(field, input.files[0]));
  zone.addEventListener("dragover", (e) => { e.preventDefault(); zone.classList.add("over"); });
  zone.addEventListener("dragleave", () => zone.classList.remove("over"));
  zone.addEventListener("drop", (e) => {
    e.preventDefault();
    zone.classList.remove("over");
    const file = e.dataTransfer.files[0];
    if (file) setImage(field, file);
  });
  zone.addEventListener("keydown", (e) => { if (e.key === "Enter") input.click(); });
}

async function loadExamples() {
  const select = $("#example");
  try {
    const r = await fetch("examples/index.json");
    if (!r.ok) throw new Error(String(r.status));
    state.examples = await r.json();
  } catch {
    state.examples = [];
  }
  $("#use-example").disabled = state.examples.length === 0;
  $("#stream-start").disabled = state.examples.length === 0;
  if (!state.examples.length) return;
  select.replaceChildren(...state.examples.map((ex, i) =>
    el("option", { value: String(i) }, ex.label ? `${ex.name} (${ex.label})` : ex.name)));
}

async function useExample() {
  const ex = state.examples[Number($("#example").value)];
  if (!ex) return;
  hideError();
  for (const field of ["visual", "tactile", "tactile_b"]) {
    const path = ex.files[field];
    if (!path) continue;
    const r = await fetch(`examples/${path}`);
    if (!r.ok) { showError(`example file ${path}: HTTP ${r.status}`); return; }
    const blob = await r.blob();
    setImage(field, new File([blob], `${ex.name}/${path.split("/").pop()}`, { type: blob.type }));
  }
  // an example taken by another sensor says which; the select offers it for a model fed difference frames
  const select = $("#sensor");
  const wanted = ex.sensor || (select.options[0] || {}).value;
  if (wanted && [...select.options].some((o) => o.value === wanted)) select.value = wanted;
}

function updateButton() {
  const f = state.files;
  $("#predict").disabled = !(f.visual && f.tactile && (!state.needsTactileB || f.tactile_b));
}

// -- predict ------------------------------------------------------------------------------------
function errorText(status, body) {
  const e = body && body.error;
  return e ? `${status} ${e.code}: ${e.message}` : `HTTP ${status}`;
}

function showError(text) {
  const box = $("#error");
  box.textContent = text;
  box.hidden = false;
}

function hideError() {
  $("#error").hidden = true;
}

async function predict() {
  const form = new FormData();
  for (const [field, file] of Object.entries(state.files)) {
    if (file && (field !== "tactile_b" || state.needsTactileB)) form.append(field, file, file.name);
  }
  if (!$("#sensor-option").hidden) form.append("sensor", $("#sensor").value);
  if (chosenModel()) form.append("model", chosenModel());
  form.append("top_k", $("#top_k").value);
  form.append("matches", $("#matches").value);
  const button = $("#predict");
  button.disabled = true;
  button.textContent = "Predicting...";
  hideError();
  const started = performance.now();
  try {
    const r = await api("predict", { method: "POST", body: form });
    const body = await r.json().catch(() => null);
    if (!r.ok) { showError(errorText(r.status, body)); return; }
    renderResult(body, performance.now() - started);
  } catch (err) {
    showError(`the request failed: ${err.message}`);
  } finally {
    button.textContent = "Predict";
    updateButton();
  }
}

function renderResult(body, roundTripMs) {
  const result = body.results[0];
  const t = body.timing;
  $("#timing").classList.remove("muted");
  $("#timing").replaceChildren(
    el("b", {}, `${fmt(t.total_ms)} ms`), " on the server: ",
    `queue ${fmt(t.queue_ms)} ms, inference ${fmt(t.inference_ms)} ms, batch of ${t.batch_size}; `,
    el("span", { class: "muted" }, `${fmt(roundTripMs)} ms in the browser`),
  );
  $("#heads").replaceChildren(...Object.entries(result.predictions).map(([head, ranked]) =>
    el("div", { class: "head", "data-head": head }, el("h3", { class: "head-name" }, head),
      ...ranked.map((p) => bar(p.label, p.score, `${fmt(100 * p.score)}%`)))));
  const rows = result.matches.map((m) => el("tr", {},
    el("td", { class: "mono" }, m.id), el("td", {}, m.label),
    el("td", { class: "num" }, fmt(m.similarity, 3)),
    el("td", { class: "sim" }, el("div", { class: "bar-fill", style: `width:${Math.max(0, 100 * m.similarity)}%` }))));
  $("#matches-table tbody").replaceChildren(...(rows.length ? rows
    : [el("tr", {}, el("td", { colspan: "4", class: "muted" }, "no references requested"))]));
}

function bar(label, fraction, text) {
  return el("div", { class: "bar" },
    el("span", { class: "bar-label" }, label),
    el("span", { class: "bar-track" }, el("span", { class: "bar-fill", style: `width:${100 * fraction}%` })),
    el("span", { class: "bar-value num" }, text));
}

// -- live stats ---------------------------------------------------------------------------------
async function pollStats() {
  try {
    const r = await api("stats", { cache: "no-store" });
    if (r.ok) addStats(await r.json());
  } catch {
    // the server is restarting or gone: keep the chart, try again next tick
  }
  setTimeout(pollStats, STATS_EVERY_MS);
}

function addStats(s) {
  const e2e = s.latency.end_to_end_ms;
  state.history.push({ pairs: s.throughput.last_10s.pairs_per_s, p50: e2e.p50, p90: e2e.p90, p99: e2e.p99 });
  if (state.history.length > STATS_POINTS) state.history.shift();
  const h = state.history;
  drawChart($("#throughput-chart"), [{ values: h.map((p) => p.pairs), color: COLORS.throughput }], "pairs/s");
  drawChart($("#latency-chart"), ["p50", "p90", "p99"].map((q) => ({ values: h.map((p) => p[q]), color: COLORS[q] })),
    "ms");
  const engine = s.engine || {};
  $("#stats-now").replaceChildren(
    stat("pairs/s (10 s)", fmt(s.throughput.last_10s.pairs_per_s, 2)),
    stat("pairs/s (since start)", fmt(s.throughput.since_start.pairs_per_s, 2)),
    stat("requests", String(s.totals.requests)),
    stat("mean batch", fmt(s.batches.mean_size, 2)),
    stat("queued pairs", String(s.queue.pairs)),
    stat("p50 / p99 ms", `${fmt(e2e.p50)} / ${fmt(e2e.p99)}`),
    stat("engine", `${engine.runtime || "?"} ${engine.precision || ""}`),
    stat("status", s.ready ? "ready" : "not ready"),
  );
}

function stat(name, value) {
  return el("div", { class: "stat" }, el("div", { class: "stat-value" }, value), el("div", { class: "muted small" }, name));
}

function niceMax(value) {
  if (value <= 0) return 1;
  const step = 10 ** Math.floor(Math.log10(value));
  return [1, 2, 2.5, 5, 10].map((m) => m * step).find((m) => m >= value);
}

function drawChart(canvas, series, unit) {
  const ratio = window.devicePixelRatio || 1;
  const cssW = canvas.clientWidth || canvas.width;
  const cssH = canvas.clientHeight || canvas.height;
  canvas.width = cssW * ratio;
  canvas.height = cssH * ratio;
  const g = canvas.getContext("2d");
  g.setTransform(ratio, 0, 0, ratio, 0, 0);
  g.clearRect(0, 0, cssW, cssH);
  const pad = { l: 48, r: 12, t: 22, b: 20 };
  const w = cssW - pad.l - pad.r;
  const h = cssH - pad.t - pad.b;
  const top = niceMax(Math.max(0, ...series.flatMap((s) => s.values)));
  g.font = "11px system-ui, sans-serif";
  g.strokeStyle = "#e5e7eb";
  g.fillStyle = "#6b7280";
  g.lineWidth = 1;
  for (let k = 0; k <= 4; k++) {
    const y = pad.t + h - (k / 4) * h;
    g.beginPath(); g.moveTo(pad.l, y); g.lineTo(pad.l + w, y); g.stroke();
    g.textAlign = "right"; g.textBaseline = "middle";
    g.fillText(String(+(top * k / 4).toPrecision(3)), pad.l - 6, y);
  }
  g.textAlign = "left"; g.textBaseline = "alphabetic";
  g.fillText(unit, 4, 12);
  g.textAlign = "right";
  g.fillText(`last ${STATS_POINTS * STATS_EVERY_MS / 1000} s`, pad.l + w, cssH - 4);
  for (const s of series) {
    g.strokeStyle = s.color;
    g.lineWidth = 2;
    g.beginPath();
    s.values.forEach((v, i) => {
      const x = pad.l + w - (s.values.length - 1 - i) * (w / (STATS_POINTS - 1));
      const y = pad.t + h - (v / top) * h;
      if (i === 0) g.moveTo(x, y); else g.lineTo(x, y);
    });
    g.stroke();
  }
  // For tests and curious readers: how many points are drawn and the newest value of the first series.
  const first = series[0].values;
  canvas.dataset.points = String(first.length);
  canvas.dataset.last = String(first.length ? first[first.length - 1] : 0);
}

// -- the live stream ------------------------------------------------------------------------------
// The examples' pairs as /stream messages (a /predict body with an id), one every 1/rate s. Answers
// come back in order, each with its frame's id: computed, dropped (the server keeps the newest) or failed.
const STREAM_ROWS = 12; // the newest answers shown
const stream = { socket: null, timer: null, sent: {}, names: {}, answered: 0, dropped: 0, failed: 0, rtts: [] };

async function base64Of(path) {
  const r = await fetch(`examples/${path}`);
  if (!r.ok) throw new Error(`example file ${path}: HTTP ${r.status}`);
  const bytes = new Uint8Array(await r.arrayBuffer());
  let text = "";
  for (let i = 0; i < bytes.length; i += 0x8000) text += String.fromCharCode(...bytes.subarray(i, i + 0x8000));
  return btoa(text);
}

async function streamPairs() {
  const fields = state.needsTactileB ? ["visual", "tactile", "tactile_b"] : ["visual", "tactile"];
  const usable = state.examples.filter((ex) => fields.every((f) => ex.files[f]));
  const pairs = [];
  for (const ex of usable) {
    const pair = {};
    for (const f of fields) pair[f] = await base64Of(ex.files[f]);
    if (ex.sensor && [...$("#sensor").options].some((o) => o.value === ex.sensor)) pair.sensor = ex.sensor;
    pairs.push({ name: ex.name, pair });
  }
  return pairs;
}

function percentile(values, q) {
  const sorted = [...values].sort((a, b) => a - b);
  return sorted.length ? sorted[Math.min(sorted.length - 1, Math.floor(q * sorted.length))] : 0;
}

function showStreamSummary(done) {
  const s = stream;
  const rtt = s.rtts.length ? `; round trip p50 ${fmt(percentile(s.rtts, 0.5))} ms, p99 ${fmt(percentile(s.rtts, 0.99))} ms` : "";
  const box = $("#stream-summary");
  box.classList.remove("muted");
  box.dataset.answered = String(s.answered);
  box.dataset.dropped = String(s.dropped);
  box.dataset.state = done ? "done" : "streaming";
  box.textContent = `${done ? "done" : "streaming"}: ${Object.keys(s.names).length} frames sent, ` +
    `${s.answered} answered, ${s.dropped} dropped, ${s.failed} failed${rtt}`;
}

function onStreamAnswer(event) {
  const a = JSON.parse(event.data);
  const rtt = performance.now() - (stream.sent[a.id] || performance.now());
  delete stream.sent[a.id];
  let category;
  if (a.dropped) { stream.dropped += 1; category = "dropped"; }
  else if (a.error) { stream.failed += 1; category = `${a.error.code}: ${a.error.message}`; }
  else {
    stream.answered += 1;
    stream.rtts.push(rtt);
    const best = a.results[0].predictions.category;
    category = best ? `${best[0].label} ${fmt(100 * best[0].score)}%` : "";
  }
  const row = el("tr", { "data-id": String(a.id) }, el("td", { class: "num" }, String(a.id)),
    el("td", {}, stream.names[a.id] || ""), el("td", {}, category), el("td", { class: "num" }, a.dropped ? "" : fmt(rtt)));
  const body = $("#stream-table tbody");
  body.prepend(row);
  while (body.children.length > STREAM_ROWS) body.lastChild.remove();
  showStreamSummary(false);
}

async function startStream() {
  hideError();
  let pairs;
  try { pairs = await streamPairs(); } catch (err) { showError(err.message); return; }
  if (!pairs.length) { showError("no example pairs to stream"); return; }
  Object.assign(stream, { sent: {}, names: {}, answered: 0, dropped: 0, failed: 0, rtts: [] });
  $("#stream-table tbody").replaceChildren();
  const url = new URL(withModel("stream?priority=realtime&timeout_ms=1000"), location.href);
  url.protocol = url.protocol === "https:" ? "wss:" : "ws:";
  const socket = new WebSocket(url);
  stream.socket = socket;
  const rate = Number($("#stream-rate").value);
  const total = Math.round(rate * Number($("#stream-seconds").value));
  socket.addEventListener("message", onStreamAnswer);
  socket.addEventListener("close", (e) => {
    if (e.code !== 1000 && e.code !== 1005) showError(`the stream closed: ${e.code} ${e.reason}`);
    stopStream();
  });
  socket.addEventListener("open", () => {
    let id = 0;
    const started = performance.now();
    const send = () => {
      if (socket.readyState !== WebSocket.OPEN) return;
      if (id >= total) {  // every frame sent: close once the last answer is in
        if (Object.keys(stream.sent).length === 0) { socket.close(1000); return; }
        stream.timer = setTimeout(send, 50);
        return;
      }
      const { name, pair } = pairs[id % pairs.length];
      stream.names[id] = name;
      stream.sent[id] = performance.now();
      socket.send(JSON.stringify({ id, pairs: [pair], top_k: 1, matches: 0 }));
      id += 1;
      stream.timer = setTimeout(send, Math.max(0, started + (id * 1000) / rate - performance.now()));
    };
    send();
  });
  $("#stream-start").disabled = true;
  $("#stream-stop").disabled = false;
  showStreamSummary(false);
}

function stopStream() {
  clearTimeout(stream.timer);
  if (stream.socket && stream.socket.readyState <= WebSocket.OPEN) stream.socket.close(1000);
  stream.socket = null;
  $("#stream-start").disabled = state.examples.length === 0;
  $("#stream-stop").disabled = true;
  showStreamSummary(true);
}

// -- start ----------------------------------------------------------------------------------------
document.addEventListener("DOMContentLoaded", () => {
  document.querySelectorAll(".drop").forEach(wireDrop);
  $("#use-example").addEventListener("click", useExample);
  $("#predict").addEventListener("click", predict);
  $("#use-key").addEventListener("click", useKey);
  $("#api-key").addEventListener("keydown", (e) => { if (e.key === "Enter") useKey(); });
  $("#stream-start").addEventListener("click", startStream);
  $("#stream-stop").addEventListener("click", stopStream);
  $("#model-select").addEventListener("change", loadModel);
  loadModels().then(loadModel);
  loadExamples();
  pollStats();
});
