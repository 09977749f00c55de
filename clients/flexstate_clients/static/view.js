// flexstate view: the page side. Server-Sent Events from /events carry what changed per
// camera; this keeps a model per camera and redraws on the next animation frame.
"use strict";

const COLORS = ["#5aa9e6", "#f2a65a", "#7bd389", "#e56b6f", "#b388eb", "#f2e26b", "#4ecdc4", "#ff8fab"];
// The method's mask layers over the frame (flex: "change" against the episode's first frame,
// "bright"/"dark" against the running extreme), translucent.
// Maps, not plain objects: a layer named "constructor" or "__proto__" must not find
// Object.prototype's members (it broke the whole update).
const MASK_COLORS = new Map([["change", [0, 200, 255]], ["bright", [110, 240, 80]], ["dark", [110, 240, 80]]]);
const MASK_FALLBACK = [[0, 200, 255], [110, 240, 80], [190, 120, 255], [255, 170, 60]];
const MASK_ALPHA = 0.55;
const MASK_TEXT = new Map([["change", "changed since the episode's first frame"],
                           ["bright", "brighter than the running minimum"], ["dark", "darker than the running maximum"]]);
const cams = new Map();       // cam id -> {model, el}
let dirty = new Set();
let lastEvent = 0;
let streamOpen = false;       // the page's own link to this view's server
let zenoh = null;             // {linked, endpoints}: the view's link to the daemons

function $(root, sel) { return root.querySelector(sel); }
function fmt(x, nd = 3) { return x === null || x === undefined ? "–" : Number(x).toFixed(nd); }
function esc(s) { return String(s).replace(/[&<>"']/g, (c) => `&#${c.charCodeAt(0)};`); }
function fmtInt(x) { return x === null || x === undefined ? "–" : Number(x).toLocaleString("en-US"); }
function fmtUptime(s) {
  if (s === null || s === undefined) return "–";
  s = Math.floor(s);
  const h = Math.floor(s / 3600), m = Math.floor((s % 3600) / 60), sec = s % 60;
  return (h ? h + "h " : "") + (h || m ? m + "m " : "") + sec + "s";
}
function color(i) { return COLORS[i % COLORS.length]; }

function newCamera(id) {
  const tpl = document.getElementById("cam-template");
  const el = tpl.content.firstElementChild.cloneNode(true);
  el.dataset.cam = id;
  el.id = "cam-" + id;
  $(el, ".cam-id").textContent = id;
  const main = document.getElementById("cams");
  const after = [...main.querySelectorAll("section.cam")].find((s) => s.dataset.cam > id);
  main.insertBefore(el, after || null);
  document.getElementById("empty").classList.add("hidden");
  const model = { alive: false, actions: [], belief: null, trace: null, previous: null,
                  decisions: [], tally: null, preview: null, previewImg: null, mask: null,
                  status: null, statusAt: 0 };
  const cam = { model, el };
  for (const box of el.querySelectorAll(".frame-legend input")) {
    box.addEventListener("change", () => { dirty.add(id); schedule(); });
  }
  cams.set(id, cam);
  return cam;
}

function mergeTrace(old, u) {
  if (!old || u.reset || old.serial !== u.serial) {
    return { ...u, frames: u.frames.slice(), posteriors: u.posteriors.slice() };
  }
  old.frames.push(...u.frames);
  old.posteriors.push(...u.posteriors);
  Object.assign(old, { label: u.label, name: u.name, truncated: u.truncated, decision_frame: u.decision_frame,
                       decision: u.decision, correct: u.correct });
  return old;
}

function applyUpdate(msg) {
  if (msg.zenoh) { zenoh = msg.zenoh; showConnection(); }
  for (const id of msg.gone || []) {   // forgotten by the view (offline and silent, or room for another)
    const cam = cams.get(id);
    if (cam) { cam.el.remove(); cams.delete(id); dirty.delete(id); }
  }
  if (!cams.size) document.getElementById("empty").classList.remove("hidden");
  for (const [id, u] of Object.entries(msg.cams || {})) {
    // One camera's update that fails here must not cost the others theirs.
    try { applyCamera(id, u); } catch (err) { console.error("camera", id, err); }
  }
  schedule();
}

function applyCamera(id, u) {
  {
    const cam = cams.get(id) || newCamera(id);
    const m = cam.model;
    if ("alive" in u) m.alive = u.alive;
    if (u.actions) m.actions = u.actions;
    if ("belief" in u) m.belief = u.belief;
    if (u.previous) m.previous = u.previous;
    if (u.trace) {
      if (u.trace.reset && m.trace && m.trace.serial !== u.trace.serial && !u.previous) m.previous = m.trace;
      m.trace = mergeTrace(m.trace, u.trace);
    }
    if (u.trace_head && m.trace && m.trace.serial === u.trace_head.serial) Object.assign(m.trace, u.trace_head);
    if (u.previous_head && m.previous && m.previous.serial === u.previous_head.serial) Object.assign(m.previous, u.previous_head);
    if (u.decisions) m.decisions = u.decisions;
    if (u.tally) m.tally = u.tally;
    if (u.status) { m.status = u.status; m.statusAt = performance.now(); }
    if (u.preview) {
      m.preview = u.preview;
      m.mask = u.preview.mask ? maskCanvas(u.preview.mask) : null;
      const img = new Image();
      img.onload = () => { m.previewImg = img; dirty.add(id); schedule(); };
      img.src = u.preview.src;
    }
    dirty.add(id);
  }
}

function maskColor(name, i) { return MASK_COLORS.get(name) || MASK_FALLBACK[i % MASK_FALLBACK.length]; }

// {size: [h, w], layers: [...], bits: base64}: one bit a cell, layer after layer, row-major,
// most significant bit first (numpy's packbits). -> an offscreen canvas of h x w cells.
function maskCanvas(mask) {
  const [h, w] = mask.size, n = h * w;
  const raw = atob(mask.bits);
  const c = document.createElement("canvas");
  c.width = w; c.height = h;
  const g = c.getContext("2d");
  const img = g.createImageData(w, h);
  const counts = mask.layers.map(() => 0);
  mask.layers.forEach((name, l) => {
    const [r, gg, b] = maskColor(name, l);
    for (let i = 0; i < n; i++) {
      const k = l * n + i;
      if (!((raw.charCodeAt(k >> 3) >> (7 - (k & 7))) & 1)) continue;
      counts[l]++;
      const o = 4 * i;
      if (img.data[o + 3]) {   // in two layers: their mean
        img.data[o] = (img.data[o] + r) >> 1; img.data[o + 1] = (img.data[o + 1] + gg) >> 1; img.data[o + 2] = (img.data[o + 2] + b) >> 1;
      } else {
        img.data[o] = r; img.data[o + 1] = gg; img.data[o + 2] = b; img.data[o + 3] = 255;
      }
    }
  });
  g.putImageData(img, 0, 0);
  return { canvas: c, layers: mask.layers, counts, size: mask.size };
}

let scheduled = false;
function schedule() {
  if (scheduled) return;
  scheduled = true;
  requestAnimationFrame(() => {
    scheduled = false;
    const todo = dirty;
    dirty = new Set();
    for (const id of todo) {
      const cam = cams.get(id);
      if (!cam) continue;
      try { render(cam); } catch (err) { console.error("render", id, err); }
    }
    updateTitle();
  });
}

function render(cam) {
  const { model: m, el } = cam;
  const alive = $(el, ".badge.alive");
  alive.textContent = m.alive ? "live" : "offline";
  alive.className = "badge alive " + (m.alive ? "on" : "off");
  el.classList.toggle("offline", !m.alive);
  const st = m.status;
  const t = m.trace;
  // The latest belief's episode (a status answer is up to a second older).
  const episode = (t && t.episode) || (st && st.episode) || null;
  $(el, ".episode").textContent = episode || "–";
  const label = (t && t.episode === episode && t.label) || (st && st.episode === episode && st.label) || null;
  $(el, ".label").textContent = label || "–";
  $(el, ".seqname").textContent = (t && t.episode === episode && t.name) || "–";
  $(el, ".model").textContent = st ? st.model_id.slice(0, 12) : "–";
  // An offline camera's last status is history: its source is not "running" now.
  $(el, ".source").textContent = !m.alive ? (st ? "daemon offline" : "–") : st ? (st.source || "–") : "–";
  $(el, ".uptime").textContent = st ? fmtUptime(st.uptime_s) : "–";
  if (st) {
    el.dataset.started = String(Math.round(st.started_ms / 1000));   // seconds: jitter of the clocks stays below
    $(el, ".uptime").title = "started " + new Date(st.started_ms).toLocaleTimeString("en-GB");
  }
  renderLegend(el, m);
  renderFrame(el, m);
  renderPlot(el, m);
  renderBelief(el, m);
  renderStatus(el, m);
  renderDecisions(el, m);
}

// The tab's title says each camera's leading action (or that it is offline): a page kept
// open in a background tab still tells what is going on.
function updateTitle() {
  const parts = [...cams.entries()].sort().map(([id, { model: m }]) => {
    if (!m.alive) return `${id} offline`;
    const p = m.belief ? m.belief.posterior : [];
    if (!p.length) return id;
    const a = p.indexOf(Math.max(...p));
    return `${id} ${m.actions[a] ?? a} ${fmt(p[a], 2)}`;
  });
  document.title = (parts.length ? parts.join(" · ") + " — " : "") + "flexstate view";
}

function renderLegend(el, m) {
  const box = $(el, ".legend");
  const post = m.belief ? m.belief.posterior : [];
  box.replaceChildren(...m.actions.map((a, i) => {
    const item = document.createElement("span");
    item.className = "item";
    item.innerHTML = `<span class="sw" style="background:${color(i)}"></span><span class="name"></span> <span class="p"></span>`;
    item.querySelector(".name").textContent = a;
    item.querySelector(".p").textContent = post[i] === undefined ? "–" : fmt(post[i]);
    return item;
  }));
}

function renderFrame(el, m) {
  const c = $(el, ".frame-canvas");
  const g = c.getContext("2d");
  const p = m.preview;
  if (!p || !m.previewImg) return;
  const [fh, fw] = p.frame_shape;
  // The canvas keeps the frame's aspect: 256 px on its longer side.
  const cw = fw >= fh ? 256 : Math.max(16, Math.round(256 * fw / fh));
  const ch = fh >= fw ? 256 : Math.max(16, Math.round(256 * fh / fw));
  if (c.width !== cw || c.height !== ch) { c.width = cw; c.height = ch; }
  g.imageSmoothingEnabled = true;
  g.drawImage(m.previewImg, 0, 0, c.width, c.height);
  const sx = c.width / fw, sy = c.height / fh;
  const showMask = $(el, ".show-mask").checked, showPoints = $(el, ".show-points").checked;
  const legend = $(el, ".mask-legend");
  if (m.mask) {
    if (showMask) {
      g.imageSmoothingEnabled = false;     // the mask's own cells (64 x 64), not a blur of them
      g.globalAlpha = MASK_ALPHA;
      g.drawImage(m.mask.canvas, 0, 0, c.width, c.height);
      g.globalAlpha = 1;
      g.imageSmoothingEnabled = true;
    }
    const cells = m.mask.size[0] * m.mask.size[1];
    legend.replaceChildren(...m.mask.layers.map((name, i) => {
      const span = document.createElement("span");
      span.className = "mask-layer";
      const [r, gg, b] = maskColor(name, i);
      span.innerHTML = `<span class="sw" style="background:rgb(${r},${gg},${b})"></span> `;
      span.append(`${name} ${(100 * m.mask.counts[i] / cells).toFixed(0)}%`);
      span.title = MASK_TEXT.get(name) || name;
      return span;
    }), `(${m.mask.size[1]}×${m.mask.size[0]} mask)`);
    legend.classList.remove("dim");
  } else {
    legend.textContent = "mask: none from this method";
    legend.classList.add("dim");
  }
  if (p.roi && showPoints) {
    const [x0, y0, x1, y1] = p.roi;
    g.strokeStyle = "rgba(242,193,78,0.9)";
    g.setLineDash([4, 3]);
    g.lineWidth = 1;
    g.strokeRect(x0 * sx - 2, y0 * sy - 2, (x1 - x0) * sx + 4, (y1 - y0) * sy + 4);
    g.setLineDash([]);
  }
  g.fillStyle = "#ff4fa3";
  g.strokeStyle = "rgba(0,0,0,0.8)";
  const radius = m.mask ? 2.0 : 2.6;   // beside a mask the points are for orientation: smaller
  for (const [x, y] of showPoints ? p.points : []) {
    g.beginPath();
    g.arc((x + 0.5) * sx, (y + 0.5) * sy, radius, 0, 2 * Math.PI);
    g.fill();
    g.stroke();
  }
  // The paper method reads its key points (none: missing evidence); flex reads the mask, the
  // points are drawn for orientation.
  const method = m.status && m.status.method;
  const paper = method === "paper";
  $(el, ".frame-caption").textContent =
    `seq ${p.seq} · frame ${fw}×${fh} (shown from ${p.size[1]}×${p.size[0]}) · ` +
    (p.points.length ? `${p.points.length} ${paper || !method ? "key points" : "contour points (the model reads the mask)"}`
      : paper ? "too few edges: missing evidence" : "too few edges for points");
}

function renderPlot(el, m) {
  const c = $(el, ".plot-canvas");
  const dpr = window.devicePixelRatio || 1;
  const W = Math.max(200, Math.round(c.clientWidth * dpr)), H = Math.round(256 * dpr);
  if (c.width !== W || c.height !== H) { c.width = W; c.height = H; }
  const g = c.getContext("2d");
  g.setTransform(dpr, 0, 0, dpr, 0, 0);
  const w = W / dpr, h = H / dpr;
  const L = 40, R = 12, T = 10, B = 26;
  g.clearRect(0, 0, w, h);
  const traces = [m.previous, m.trace].filter((t) => t && t.frames.length);
  let xmax = 10;
  for (const t of traces) xmax = Math.max(xmax, t.frames[t.frames.length - 1]);
  xmax = niceCeil(xmax);
  const X = (f) => L + (f / xmax) * (w - L - R);
  const Y = (p) => T + (1 - p) * (h - T - B);
  // grid and axes
  g.strokeStyle = "#2c323d"; g.lineWidth = 1; g.fillStyle = "#8a93a3";
  g.font = "11px DejaVu Sans Mono, monospace";
  g.textAlign = "right"; g.textBaseline = "middle";
  for (const p of [0, 0.25, 0.5, 0.75, 1]) {
    g.beginPath(); g.moveTo(L, Y(p)); g.lineTo(w - R, Y(p)); g.stroke();
    g.fillText(p.toFixed(2), L - 5, Y(p));
  }
  g.textAlign = "center"; g.textBaseline = "top";
  const step = xmax / 5;
  for (let i = 0; i <= 5; i++) {
    const f = Math.round(i * step);
    g.beginPath(); g.moveTo(X(f), T); g.lineTo(X(f), h - B); g.stroke();
    g.fillText(String(f), X(f), h - B + 4);
  }
  g.textAlign = "right";
  g.fillText("frame in episode", w - R, h - 12);
  const A = m.actions.length;
  const draw = (t, alpha, width, dash) => {
    g.globalAlpha = alpha; g.lineWidth = width; g.setLineDash(dash);
    for (let a = 0; a < A; a++) {
      g.strokeStyle = color(a);
      g.beginPath();
      t.frames.forEach((f, i) => { const y = Y(t.posteriors[i][a]); i ? g.lineTo(X(f), y) : g.moveTo(X(f), y); });
      g.stroke();
    }
    g.globalAlpha = 1; g.setLineDash([]);
  };
  if (m.previous && m.previous.frames.length) draw(m.previous, 0.28, 1.5, [5, 3]);
  if (m.trace && m.trace.frames.length) {
    draw(m.trace, 1, 2.2, []);
    const df = m.trace.decision_frame;
    if (df !== null && df !== undefined) {
      g.strokeStyle = "#f2c14e"; g.lineWidth = 1.5; g.setLineDash([3, 3]);
      g.beginPath(); g.moveTo(X(df), T); g.lineTo(X(df), h - B); g.stroke(); g.setLineDash([]);
      const d = m.belief && m.belief.decision;
      g.fillStyle = "#f2c14e"; g.textAlign = "left"; g.textBaseline = "top";
      g.font = "bold 12px DejaVu Sans, sans-serif";
      g.fillText("decided" + (d ? `: ${d.action} ${fmt(d.probability)}` : ""), Math.min(X(df) + 4, w - 160), T + 2);
    }
  }
  const prev = m.previous;
  $(el, ".previous-line").replaceChildren(...(prev ? previousLine(prev) : []));
  if (!traces.length) {
    g.fillStyle = "#8a93a3"; g.textAlign = "center"; g.textBaseline = "middle";
    g.font = "13px DejaVu Sans, sans-serif";
    g.fillText("no belief yet in this view", w / 2, h / 2);
  }
}

function verdictSpan(correct, action) {
  const s = document.createElement("span");
  if (action === "unknown") { s.textContent = "abstained (unknown)"; s.className = "verdict dim"; }
  else if (correct === true) { s.textContent = "✓ right"; s.className = "verdict ok"; }
  else if (correct === false) { s.textContent = "✗ wrong"; s.className = "verdict no"; }
  else { s.textContent = "right? no label yet"; s.className = "verdict dim"; }
  return s;
}

function previousLine(t) {
  const parts = [`previous: ${t.episode}` + (t.name ? ` (${t.name})` : "") + `, ${t.frames.length} frames`];
  if (t.decision) parts.push(`, decided ${t.decision} at frame ${t.decision_frame}`);
  else parts.push(", no early decision");
  if (t.label) parts.push(`, label ${t.label}`);
  const out = [parts.join("")];
  if (t.decision) out.push(verdictSpan(t.correct, t.decision));
  return out;
}

function niceCeil(x) {
  const e = Math.pow(10, Math.floor(Math.log10(x)));
  for (const k of [1, 1.2, 1.5, 2, 2.5, 3, 4, 5, 6, 8, 10]) if (k * e >= x) return k * e;
  return 10 * e;
}

function renderBelief(el, m) {
  const b = m.belief;
  const t = m.trace && b && m.trace.episode === b.episode ? m.trace : null;
  $(el, ".frame-no").textContent = b ? (t ? `${b.frame - t.first_frame} (seq ${b.frame})` : b.frame) : "–";
  // flex: its states are the actions (the posterior); paper: the HMM's hidden states.
  const names = stateNames(m, b);
  $(el, ".map-state").textContent = b ? (names[b.map_state] !== undefined && names.isActions
    ? `${names[b.map_state]} (state ${b.map_state} of ${b.n_states})` : `state ${b.map_state} of ${b.n_states}`) : "–";
  $(el, ".missing").classList.toggle("hidden", !(b && b.missing));
  const c = $(el, ".states-canvas");
  const g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  if (b) {
    const n = b.state_posterior.length, bw = c.width / n;
    g.font = "9px DejaVu Sans Mono, monospace"; g.textAlign = "center"; g.textBaseline = "bottom";
    b.state_posterior.forEach((p, i) => {
      const hh = Math.max(1, p * (c.height - 12));
      g.fillStyle = i === b.map_state ? "#f2c14e" : "#4a5466";
      g.fillRect(i * bw + 1, c.height - 11 - hh, bw - 2, hh);
      g.fillStyle = "#8a93a3";
      if (n <= 20) g.fillText(fitText(g, names[i], bw - 2), i * bw + bw / 2, c.height);
    });
    c.setAttribute("aria-label", "states: " + b.state_posterior.map((p, i) => `${names[i]} ${fmt(p, 2)}`).join(", "));
  }
  const box = $(el, ".decided");
  const d = b && b.decision;
  if (d) {
    // The published decision of this episode, when it came: the frame within the episode,
    // latency and the verdict (its label from the start, the daemon or a told outcome).
    const row = m.decisions.find((r) => r.episode === b.episode && r.kind === "early");
    const inEp = row ? row.frame_in_episode : t ? t.decision_frame : null;
    box.innerHTML = `early decision: <span class="big"></span> p <span class="mono p"></span> at frame <span class="mono f"></span><span class="lat dim"></span>`;
    box.querySelector(".big").textContent = d.action;
    box.querySelector(".p").textContent = fmt(d.probability);
    box.querySelector(".f").textContent = inEp ?? d.frame;
    box.querySelector(".lat").textContent = row && row.latency_ms !== null ? ` · ${fmt(row.latency_ms, 2)} ms` : "";
    box.appendChild(verdictSpan(row ? row.correct : t ? t.correct : null, d.action));
  } else {
    box.textContent = b ? `no early decision yet (${b.n_processed ?? "?"} frames processed)` : "";
  }
}

// A bar's label: the action's name where the states are the actions, else s0, s1, ...
function stateNames(m, b) {
  const n = b ? b.state_posterior.length : 0;
  const method = m.status && m.status.method;
  const isActions = n > 0 && n === m.actions.length && method !== "paper";
  const names = Array.from({ length: n }, (_, i) => isActions ? String(m.actions[i]) : `s${i}`);
  names.isActions = isActions;
  return names;
}

function fitText(g, text, width) {
  if (g.measureText(text).width <= width) return text;
  let t = text;
  while (t.length > 1 && g.measureText(t + "…").width > width) t = t.slice(0, -1);
  return t + "…";
}

const COUNTER_ROWS = [["received", true], ["processed", true], ["decimated", false], ["dropped", true],
  ["bad", true], ["outside_episode", false], ["pending", false], ["seq_gaps", false],
  ["episodes", false], ["decisions", false]];

function renderStatus(el, m) {
  const st = m.status;
  const body = $(el, ".counters tbody");
  if (!st) { body.innerHTML = `<tr><td class="dim">no status answer yet</td></tr>`; return; }
  const rows = COUNTER_ROWS.map(([name, rated]) => {
    const v = st.counters[name];
    const r = rated && st.rates && st.rates[name] !== undefined ? `${fmt(st.rates[name], 1)}/s` : "";
    const alert = (name === "dropped" || name === "bad") && v > 0 ? "alert" : "";
    // Why frames were rejected (size, shape, seq, ...): "bad 768" alone said nothing.
    const why = name === "bad" && v > 0 && st.bad_reasons
      ? Object.entries(st.bad_reasons).map(([k, n]) => `${esc(k)} ${fmtInt(n)}`).join(", ") : "";
    return `<tr class="${alert}"><td>${name}</td><td class="n">${fmtInt(v)}</td><td class="r">${r}</td></tr>` +
      (why ? `<tr class="${alert} reasons"><td colspan="3">rejected: ${why}</td></tr>` : "");
  });
  rows.push(`<tr><td>capture→publish p99</td><td class="n">${fmt(st.p99_ms, 2)} ms</td><td class="r">p50 ${fmt(st.p50_ms, 2)}</td></tr>`);
  body.innerHTML = rows.join("");
}

function renderTally(el, m) {
  const box = $(el, ".tally");
  const t = m.tally;
  if (!t) { box.textContent = ""; return; }
  const part = (kind) => {
    const k = t[kind], n = k.right + k.wrong;
    const s = document.createElement("span");
    s.textContent = `${kind}: ` + (n ? `${k.right} of ${n} right (${(100 * k.right / n).toFixed(0)}%)` : "none labelled") +
      (k.abstained ? `, ${k.abstained} abstained` : "") + (k.unlabelled ? `, ${k.unlabelled} without label` : "");
    if (n) s.className = !k.wrong ? "ok" : k.wrong > k.right ? "no" : "warn";
    return s;
  };
  const sep = () => { const s = document.createElement("span"); s.className = "sep"; s.textContent = "·"; return s; };
  const extra = document.createElement("span");
  extra.className = "dim";
  extra.textContent = `episodes seen by this view; ${t.outcomes} told outcome${t.outcomes === 1 ? "" : "s"}`;
  box.replaceChildren(part("early"), sep(), part("final"), sep(), extra);
}

function renderDecisions(el, m) {
  renderTally(el, m);
  const body = $(el, ".decisions tbody");
  const rows = m.decisions.slice().reverse().map((d) => {
    const tr = document.createElement("tr");
    tr.className = d.kind;
    const when = new Date(d.t_publish_ns / 1e6).toLocaleTimeString("en-GB");
    const right = d.action === "unknown" ? ["abstained", "dim"]
      : d.correct === null || d.correct === undefined ? ["–", ""] : d.correct ? ["✓ right", "ok"] : ["✗ wrong", "no"];
    const label = d.label ? d.label + (d.label_from === "outcome" ? " (outcome)" : "") : "–";
    const cells = [[when], [d.episode + (d.name ? ` · ${d.name}` : "")], [d.kind, "kind"], [d.reason || "–"], [d.action || "–"],
      [fmt(d.probability)], [d.frame_in_episode ?? d.frame ?? "–"], [d.latency_ms === null ? "–" : `${fmt(d.latency_ms, 2)} ms`],
      [label], right];
    for (const [text, cls] of cells) {
      const td = document.createElement("td");
      td.textContent = text;
      if (cls) td.className = cls;
      tr.appendChild(td);
    }
    return tr;
  });
  if (!rows.length) {
    const tr = document.createElement("tr");
    tr.innerHTML = `<td colspan="10" class="dim">no decision yet</td>`;
    rows.push(tr);
  }
  body.replaceChildren(...rows);
}

// "connected" only when both links are up: the page to this server, and this server's
// Zenoh session to a router or a daemon (a dead endpoint showed "connected" before).
function showConnection() {
  const conn = document.getElementById("conn");
  if (!streamOpen) { conn.textContent = "view server unreachable, retrying…"; conn.className = "badge off"; }
  else if (zenoh && zenoh.linked === false) {
    conn.textContent = `no Zenoh link${zenoh.endpoints ? " (" + zenoh.endpoints + ")" : ""}: nothing reachable, retrying…`;
    conn.className = "badge off";
  } else if (!zenoh || zenoh.linked === null) { conn.textContent = "connecting to Zenoh…"; conn.className = "badge off"; }
  else { conn.textContent = "connected"; conn.className = "badge on"; }
}

function connect() {
  const es = new EventSource("/events");
  es.addEventListener("hello", (e) => {
    const h = JSON.parse(e.data);
    document.getElementById("prefix").textContent = "prefix " + h.prefix;
    streamOpen = true; showConnection();
  });
  es.addEventListener("update", (e) => {
    lastEvent = performance.now();
    applyUpdate(JSON.parse(e.data));
  });
  es.onopen = () => { streamOpen = true; showConnection(); };
  es.onerror = () => { streamOpen = false; showConnection(); };
}

setInterval(() => {
  document.getElementById("clock").textContent = new Date().toLocaleTimeString("en-GB");
  for (const cam of cams.values()) {
    const age = cam.model.statusAt ? (performance.now() - cam.model.statusAt) / 1000 : null;
    const el = $(cam.el, ".status-age");
    el.textContent = age === null ? "" : !cam.model.alive ? `· daemon offline, last answer ${age.toFixed(0)} s ago`
      : age < 3 ? "· live" : `· ${age.toFixed(0)} s old`;
  }
}, 500);

connect();
