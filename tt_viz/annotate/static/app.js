// tt-viz annotate: place and label the landmarks of one frame (plain JavaScript, no libraries).
//
// Coordinates: image pixels with x right, y down, origin at the top-left pixel's corner (pixel
// i covers [i, i + 1)), as in landmarks.json. The view maps image to CSS pixels of the canvas as
// screen = image * s + (ox, oy); the canvas bitmap is its CSS size times its own pixel ratio.
"use strict";

const ROLES = ["tissue", "tool_tip", "tool_shaft"];
const PALETTE = ["#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4", "#42d4f4", "#f032e6",
  "#bfef45", "#fabed4", "#469990", "#dcbeff", "#9a6324", "#fffac8", "#800000", "#aaffc3"];
const TOOL_COLOURS = { tool_tip: "#ffe119", tool_shaft: "#ff9f1c" };
const UNLABELLED = "#b0b0b0";
const HIT_PX = 9;
const DRAG_PX = 3;
const MAX_UNDO = 500;

const $ = (id) => document.getElementById(id);
const canvas = $("canvas");
const ctx = canvas.getContext("2d");

const S = {
  info: null,
  frame: 0,
  img: null,
  mask: null,
  landmarks: [], // {id, role, cluster|null, xy: [x, y]}
  regions: [],
  selected: -1,
  view: { s: 1, ox: 0, oy: 0 },
  history: [],
  preview: null,
  savedState: null,
  drag: null,
};

// ------------------------------------------------------------------------- helpers

function toImage(p) {
  return [(p.x - S.view.ox) / S.view.s, (p.y - S.view.oy) / S.view.s];
}

function toScreen(xy) {
  return { x: xy[0] * S.view.s + S.view.ox, y: xy[1] * S.view.s + S.view.oy };
}

function local(e) {
  const r = canvas.getBoundingClientRect();
  return { x: e.clientX - r.left, y: e.clientY - r.top };
}

function round3(v) {
  return Math.round(v * 1000) / 1000;
}

function regionColour(name) {
  if (!name) return UNLABELLED;
  const i = S.regions.indexOf(name);
  return PALETTE[(i < 0 ? 0 : i) % PALETTE.length];
}

function colour(lm) {
  return lm.role === "tissue" ? regionColour(lm.cluster) : TOOL_COLOURS[lm.role];
}

function documentOf() {
  return {
    version: 1,
    frame: S.frame,
    landmarks: S.landmarks.map((lm) => {
      const item = { id: lm.id, role: lm.role };
      if (lm.role === "tissue" && lm.cluster) item.cluster = lm.cluster;
      item.xy = [round3(lm.xy[0]), round3(lm.xy[1])];
      return item;
    }),
  };
}

function stateKey() {
  return JSON.stringify(documentOf());
}

function newId(role, except) {
  const used = new Set(S.landmarks.filter((lm) => lm !== except).map((lm) => lm.id));
  if (role === "tool_tip" && !used.has("tool_tip")) return "tool_tip";
  const prefix = role === "tissue" ? "tissue_" : role + "_";
  for (let n = 0; ; n++) if (!used.has(prefix + n)) return prefix + n;
}

function currentRole() {
  return document.querySelector("input[name=role]:checked").value;
}

function setRoleRadio(role) {
  document.querySelector(`input[name=role][value=${role}]`).checked = true;
}

function say(text, kind) {
  const m = $("message");
  m.textContent = text;
  m.className = kind || "";
}

// ------------------------------------------------------------------------- history

function remember() {
  S.history.push(JSON.stringify({ frame: S.frame, landmarks: S.landmarks }));
  if (S.history.length > MAX_UNDO) S.history.shift();
}

function changed() {
  S.preview = null;
  for (const lm of S.landmarks) {
    if (lm.cluster && !S.regions.includes(lm.cluster)) S.regions.push(lm.cluster);
  }
  renderRegions();
  renderList();
  draw();
  scheduleCheck();
}

function undo() {
  const last = S.history.pop();
  if (last === undefined) return;
  const st = JSON.parse(last);
  const frameChanged = st.frame !== S.frame;
  S.landmarks = st.landmarks;
  S.selected = -1;
  if (frameChanged) loadFrame(st.frame);
  changed();
}

// ------------------------------------------------------------------------- view

function resize() {
  const r = canvas.getBoundingClientRect();
  const dpr = window.devicePixelRatio || 1;
  canvas.width = Math.max(1, Math.round(r.width * dpr));
  canvas.height = Math.max(1, Math.round(r.height * dpr));
  draw();
}

function fit() {
  if (!S.info) return;
  const r = canvas.getBoundingClientRect();
  const s = Math.min(r.width / S.info.width, r.height / S.info.height);
  S.view = { s, ox: (r.width - S.info.width * s) / 2, oy: (r.height - S.info.height * s) / 2 };
  draw();
}

function oneToOne() {
  if (!S.info) return;
  // Image pixels on whole device pixels: each drawn exactly, nothing resampled.
  const r = canvas.getBoundingClientRect();
  const dpr = window.devicePixelRatio || 1;
  const snap = (edge, free) => Math.round((edge + free / 2) * dpr) / dpr - edge;
  S.view = {
    s: 1,
    ox: snap(r.left, r.width - S.info.width),
    oy: snap(r.top, r.height - S.info.height),
  };
  draw();
}

function zoomAt(p, factor) {
  const s = Math.min(64, Math.max(0.05, S.view.s * factor));
  const k = s / S.view.s;
  S.view = { s, ox: p.x - (p.x - S.view.ox) * k, oy: p.y - (p.y - S.view.oy) * k };
  draw();
}

// ------------------------------------------------------------------------- drawing

function marker(lm, p, selected) {
  ctx.fillStyle = colour(lm);
  ctx.strokeStyle = "#181818";
  ctx.lineWidth = 1.5;
  ctx.beginPath();
  if (lm.role === "tissue") {
    ctx.arc(p.x, p.y, 5, 0, 2 * Math.PI);
  } else if (lm.role === "tool_tip") {
    ctx.moveTo(p.x, p.y - 7);
    ctx.lineTo(p.x + 7, p.y);
    ctx.lineTo(p.x, p.y + 7);
    ctx.lineTo(p.x - 7, p.y);
    ctx.closePath();
  } else {
    ctx.rect(p.x - 5, p.y - 5, 10, 10);
  }
  ctx.fill();
  ctx.stroke();
  // The exact position: a thin cross through it.
  ctx.strokeStyle = "rgba(24,24,24,0.85)";
  ctx.lineWidth = 1;
  ctx.beginPath();
  ctx.moveTo(p.x - 3, p.y);
  ctx.lineTo(p.x + 3, p.y);
  ctx.moveTo(p.x, p.y - 3);
  ctx.lineTo(p.x, p.y + 3);
  ctx.stroke();
  if (selected) {
    ctx.strokeStyle = "#fff";
    ctx.lineWidth = 2;
    ctx.beginPath();
    ctx.arc(p.x, p.y, 10, 0, 2 * Math.PI);
    ctx.stroke();
  }
}

function drawPreview() {
  const pv = S.preview;
  if (!pv) return;
  pv.ids.forEach((id, j) => {
    const lm = S.landmarks.find((l) => l.id === id);
    const c = lm ? colour(lm) : "#fff";
    ctx.strokeStyle = c;
    ctx.lineWidth = 1.5;
    ctx.beginPath();
    pv.xy.forEach((row, t) => {
      const p = toScreen(row[j]);
      if (t === 0) ctx.moveTo(p.x, p.y);
      else ctx.lineTo(p.x, p.y);
    });
    ctx.stroke();
    pv.xy.forEach((row, t) => {
      const p = toScreen(row[j]);
      ctx.beginPath();
      ctx.arc(p.x, p.y, t === pv.xy.length - 1 ? 4 : 2, 0, 2 * Math.PI);
      if (pv.visible[t][j]) {
        ctx.fillStyle = c;
        ctx.fill();
      } else {
        ctx.strokeStyle = c;
        ctx.stroke();
      }
    });
  });
}

function draw() {
  const r = canvas.getBoundingClientRect();
  const kx = canvas.width / Math.max(r.width, 1);
  const ky = canvas.height / Math.max(r.height, 1);
  ctx.setTransform(1, 0, 0, 1, 0, 0);
  ctx.fillStyle = "#111";
  ctx.fillRect(0, 0, canvas.width, canvas.height);
  const { s, ox, oy } = S.view;
  ctx.setTransform(kx * s, 0, 0, ky * s, kx * ox, ky * oy);
  // Zoomed in, each image pixel is drawn as a sharp square: what the expert aims at.
  ctx.imageSmoothingEnabled = s < 1;
  if (S.img) ctx.drawImage(S.img, 0, 0);
  if (S.mask && $("mask").checked) {
    ctx.globalAlpha = 0.3;
    ctx.drawImage(S.mask, 0, 0);
    ctx.globalAlpha = 1;
  }
  ctx.setTransform(kx, 0, 0, ky, 0, 0);
  drawPreview();
  S.landmarks.forEach((lm, i) => marker(lm, toScreen(lm.xy), i === S.selected));
  $("zoom").textContent = `${Math.round(s * 100)}%`;
}

// ------------------------------------------------------------------------- side panel

function renderRegions() {
  const sel = $("region");
  const keep = sel.value;
  sel.innerHTML = "";
  const auto = document.createElement("option");
  auto.value = "";
  auto.textContent = "(automatic)";
  sel.appendChild(auto);
  for (const name of S.regions) {
    const o = document.createElement("option");
    o.value = name;
    o.textContent = name;
    o.style.color = regionColour(name);
    sel.appendChild(o);
  }
  sel.value = S.regions.includes(keep) ? keep : "";
}

function renderList() {
  const body = $("list").querySelector("tbody");
  body.innerHTML = "";
  S.landmarks.forEach((lm, i) => {
    const tr = document.createElement("tr");
    tr.dataset.index = i;
    if (i === S.selected) tr.className = "selected";
    const cells = [lm.id, lm.role, lm.cluster || "", lm.xy[0].toFixed(2), lm.xy[1].toFixed(2)];
    cells.forEach((text, c) => {
      const td = document.createElement("td");
      if (c === 2) {
        const sw = document.createElement("span");
        sw.className = "swatch";
        sw.style.background = colour(lm);
        td.appendChild(sw);
      }
      td.appendChild(document.createTextNode(text));
      if (c >= 3) td.className = "num";
      tr.appendChild(td);
    });
    tr.addEventListener("click", () => select(i));
    body.appendChild(tr);
  });
}

function select(i) {
  S.selected = i;
  const lm = S.landmarks[i];
  if (lm) {
    setRoleRadio(lm.role);
    if (lm.role === "tissue") $("region").value = lm.cluster || "";
  }
  renderList();
  draw();
}

// ------------------------------------------------------------------------- editing

function addLandmark(xy) {
  remember();
  const role = currentRole();
  const cluster = role === "tissue" ? $("region").value || null : null;
  S.landmarks.push({ id: newId(role), role, cluster, xy });
  // Not selected: the role and region controls keep stamping the next points, and change a
  // landmark only once it is clicked.
  S.selected = -1;
  changed();
}

function deleteSelected() {
  if (S.selected < 0) return;
  remember();
  S.landmarks.splice(S.selected, 1);
  S.selected = -1;
  changed();
}

function setRole(role) {
  const lm = S.landmarks[S.selected];
  if (!lm || lm.role === role) return;
  remember();
  lm.role = role;
  lm.id = newId(role, lm);
  lm.cluster = role === "tissue" ? $("region").value || null : null;
  changed();
}

function setRegion(name) {
  const lm = S.landmarks[S.selected];
  if (!lm || lm.role !== "tissue" || (lm.cluster || "") === name) return;
  remember();
  lm.cluster = name || null;
  changed();
}

function addRegion() {
  const name = $("new-region").value.trim();
  if (!name) return;
  if (!S.regions.includes(name)) S.regions.push(name);
  $("new-region").value = "";
  renderRegions();
  $("region").value = name;
  setRegion(name);
  renderList();
  draw();
}

function nudge(dx, dy) {
  const lm = S.landmarks[S.selected];
  if (!lm) return;
  remember();
  lm.xy = [lm.xy[0] + dx / S.view.s, lm.xy[1] + dy / S.view.s];
  changed();
}

// ------------------------------------------------------------------------- frames

function loadImage(url) {
  return new Promise((resolve, reject) => {
    const im = new Image();
    im.onload = () => resolve(im);
    im.onerror = () => reject(new Error(`could not load ${url}`));
    im.src = url;
  });
}

async function loadFrame(k) {
  S.frame = k;
  $("frame").value = k;
  S.preview = null;
  try {
    const [img, mask] = await Promise.all([
      loadImage(`/api/frame/${k}.png`),
      S.info.masks ? loadImage(`/api/mask/${k}.png`) : Promise.resolve(null),
    ]);
    if (S.frame !== k) return;
    S.img = img;
    S.mask = mask;
    canvas.dataset.frame = String(k);
  } catch (err) {
    say(String(err.message || err), "error");
  }
  draw();
}

function stepFrame(k) {
  if (!S.info) return;
  k = Math.min(S.info.n_frames - 1, Math.max(0, k));
  if (k === S.frame) return;
  remember();
  loadFrame(k);
  scheduleCheck();
}

// ------------------------------------------------------------------------- server

async function post(path, body) {
  const res = await fetch(path, {
    method: "POST",
    headers: { "Content-Type": "application/json" },
    body: JSON.stringify(body),
  });
  let answer = {};
  try {
    answer = await res.json();
  } catch (err) {
    answer = { error: `${res.status} ${res.statusText}` };
  }
  return { status: res.status, answer };
}

let checkTimer = null;
function scheduleCheck() {
  clearTimeout(checkTimer);
  checkTimer = setTimeout(check, 250);
}

async function check() {
  const { answer } = await post("/api/validate", documentOf());
  const el = $("cursor");
  el.dataset.check = answer.ok ? "ok" : "error";
  el.title = answer.ok ? "" : answer.error || "";
  el.textContent = answer.ok ? "ready to save" : `not yet: ${tail(answer.error || "")}`;
}

function tail(message) {
  const i = message.indexOf(": ");
  return i >= 0 ? message.slice(i + 2) : message;
}

async function save() {
  say("saving…");
  const { status, answer } = await post("/api/save", documentOf());
  if (status === 200) {
    S.savedState = stateKey();
    const kept = answer.backup ? ` (the previous file kept as ${answer.backup})` : "";
    say(`saved ${answer.saved}${kept}`, "ok");
  } else {
    say(`not saved: ${answer.error}`, "error");
  }
}

async function preview() {
  const n = parseInt($("preview-n").value, 10) || 20;
  say(`tracking ${n} frames from frame ${S.frame}…`);
  const t0 = performance.now();
  const { status, answer } = await post("/api/preview", { annotation: documentOf(), n_frames: n });
  if (status !== 200) {
    say(`no preview: ${answer.error}`, "error");
    return;
  }
  S.preview = answer;
  const last = answer.start + answer.xy.length - 1;
  const secs = ((performance.now() - t0) / 1000).toFixed(1);
  say(`preview: frames ${answer.start}–${last} tracked in ${secs} s (filled: seen, hollow: ` +
    "hidden); move the points that track badly, then save");
  draw();
}

// ------------------------------------------------------------------------- input

function hitTest(p) {
  let best = -1;
  let bestD = HIT_PX;
  S.landmarks.forEach((lm, i) => {
    const q = toScreen(lm.xy);
    const d = Math.hypot(q.x - p.x, q.y - p.y);
    if (d <= bestD) {
      best = i;
      bestD = d;
    }
  });
  return best;
}

canvas.addEventListener("pointerdown", (e) => {
  if (e.button !== 0 && e.button !== 1) return;
  e.preventDefault();
  canvas.setPointerCapture(e.pointerId);
  const p = local(e);
  const hit = e.button === 0 && !e.shiftKey ? hitTest(p) : -1;
  if (hit >= 0) {
    select(hit);
    const q = toScreen(S.landmarks[hit].xy);
    S.drag = { kind: "move", index: hit, start: p, grab: { x: q.x - p.x, y: q.y - p.y },
      before: JSON.stringify({ frame: S.frame, landmarks: S.landmarks }), moved: false };
  } else {
    const kind = e.button === 1 || e.shiftKey ? "pan" : "pending";
    S.drag = { kind, start: p, view: { ...S.view } };
  }
});

canvas.addEventListener("pointermove", (e) => {
  const p = local(e);
  if (S.info && !S.drag) {
    const [x, y] = toImage(p);
    $("cursor").textContent = `x ${x.toFixed(2)}  y ${y.toFixed(2)}`;
  }
  const d = S.drag;
  if (!d) return;
  const far = Math.hypot(p.x - d.start.x, p.y - d.start.y) > DRAG_PX;
  if (d.kind === "move" && (d.moved || far)) {
    d.moved = true;
    S.landmarks[d.index].xy = toImage({ x: p.x + d.grab.x, y: p.y + d.grab.y });
    S.preview = null;
    draw();
  } else if (d.kind === "pending" && far) {
    d.kind = "pan";
  }
  if (d.kind === "pan") {
    S.view = { ...d.view, ox: d.view.ox + p.x - d.start.x, oy: d.view.oy + p.y - d.start.y };
    draw();
  }
});

canvas.addEventListener("pointerup", (e) => {
  const d = S.drag;
  S.drag = null;
  if (!d) return;
  if (d.kind === "move" && d.moved) {
    S.history.push(d.before);
    changed();
  } else if (d.kind === "pending" && e.button === 0) {
    addLandmark(toImage(d.start));
  }
});

canvas.addEventListener("pointercancel", () => {
  S.drag = null;
});

canvas.addEventListener("wheel", (e) => {
  e.preventDefault();
  zoomAt(local(e), Math.exp(-e.deltaY * 0.0015));
}, { passive: false });

document.addEventListener("keydown", (e) => {
  const tag = (e.target && e.target.tagName) || "";
  const typing = tag === "INPUT" && e.target.type !== "radio" && e.target.type !== "checkbox";
  if ((e.ctrlKey || e.metaKey) && e.key.toLowerCase() === "z") {
    if (!typing) {
      e.preventDefault();
      undo();
    }
    return;
  }
  if (typing || tag === "SELECT") return;
  const step = e.shiftKey ? 10 : 1;
  const keys = {
    Delete: deleteSelected,
    Backspace: deleteSelected,
    Escape: () => select(-1),
    "[": () => stepFrame(S.frame - 1),
    "]": () => stepFrame(S.frame + 1),
    1: () => { setRoleRadio("tissue"); setRole("tissue"); },
    2: () => { setRoleRadio("tool_tip"); setRole("tool_tip"); },
    3: () => { setRoleRadio("tool_shaft"); setRole("tool_shaft"); },
    ArrowLeft: () => nudge(-step, 0),
    ArrowRight: () => nudge(step, 0),
    ArrowUp: () => nudge(0, -step),
    ArrowDown: () => nudge(0, step),
  };
  const act = keys[e.key];
  if (act) {
    e.preventDefault();
    act();
  }
});

// ------------------------------------------------------------------------- start

function wire() {
  $("prev").addEventListener("click", () => stepFrame(S.frame - 1));
  $("next").addEventListener("click", () => stepFrame(S.frame + 1));
  $("frame").addEventListener("change", () => stepFrame(parseInt($("frame").value, 10) || 0));
  for (const r of document.querySelectorAll("input[name=role]")) {
    r.addEventListener("change", () => setRole(r.value));
  }
  $("region").addEventListener("change", () => setRegion($("region").value));
  $("add-region").addEventListener("click", addRegion);
  $("new-region").addEventListener("keydown", (e) => {
    if (e.key === "Enter") addRegion();
  });
  $("undo").addEventListener("click", undo);
  $("delete").addEventListener("click", deleteSelected);
  $("fit").addEventListener("click", fit);
  $("one").addEventListener("click", oneToOne);
  $("mask").addEventListener("change", draw);
  $("save").addEventListener("click", save);
  $("preview").addEventListener("click", preview);
  new ResizeObserver(resize).observe(canvas);
  window.addEventListener("beforeunload", (e) => {
    if (S.savedState !== null && S.savedState !== stateKey()) e.preventDefault();
  });
}

async function start() {
  wire();
  const res = await fetch("/api/session");
  const info = await res.json();
  S.info = info;
  document.title = `tt-viz annotate: ${info.name}`;
  $("title").textContent = `tt-viz annotate: ${info.name} (${info.width}x${info.height})`;
  $("nframes").textContent = String(info.n_frames);
  $("frame").max = info.n_frames - 1;
  $("preview-n").max = info.max_preview;
  if (!info.masks) $("mask-label").style.display = "none";
  if (info.annotation) {
    S.landmarks = info.annotation.landmarks.map((lm) => ({
      id: lm.id, role: lm.role, cluster: lm.cluster || null, xy: [lm.xy[0], lm.xy[1]],
    }));
  }
  const notes = [];
  if (info.error) notes.push(`landmarks.json as it is: ${info.error}`);
  if (info.warning) notes.push(info.warning); // points of another frame over this one
  if (notes.length) say(notes.join("\n"), "error");
  resize();
  fit();
  await loadFrame(info.frame);
  S.savedState = stateKey();
  changed();
  document.body.dataset.ready = "1";
}

start();
