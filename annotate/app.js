// gg-data label: the browser side of the labelling tool (no build step, no dependencies).
// Pixels: (u, v) = (column, row), pixel centres at integers, as in labels.json.
// Front and side boxes are [u0, v0, u1, v1]; the top box is oriented: [cu, cv, w, h, angle]
// (angle in radians from image u towards v). The server (goalgrasp_data/label/app.py) renders
// the cross views, lifts the 3D box and saves; this file draws, edits, undoes and autosaves.
"use strict";

const $ = (id) => document.getElementById(id);
const S = {
  config: null, captures: [], progress: null, cid: null,
  doc: null, rev: 0, saved: null, W: 0, H: 0, img: null, boxes: {},
  sel: null, history: [], future: [], suggestions: [], selSug: null,
  view: { s: 1, ox: 0, oy: 0 }, cross: null, cls: 0, drawForce: false,
  chain: Promise.resolve(), lastViewsMs: null, pending: 0,
};
// bright colours only: each stays readable on a dark object and on the labels' dark backing
const COLOURS = ["#ff5a6e", "#5fe07a", "#6fa8ff", "#ffa24c", "#d58cff", "#46f0f0", "#ff7ae8", "#d4ff4d",
  "#ffc2c2", "#3fe0d0", "#e6beff", "#ffd27a", "#fffac8", "#ff9f9f", "#aaffc3"];
const UNKNOWN = "unknown:";                      // a shape-class suggestion: the user gives it a class
const HANDLE = 7;

// ---------- API ----------
// every write is JSON and carries this server run's token (goalgrasp_data/label/app.py, Guard)
async function api(method, path, body) {
  const write = method !== "GET" && method !== "HEAD";
  const headers = write ? { "Content-Type": "application/json", [S.config.token_header]: S.config.token } : {};
  const r = await fetch(path, { method, headers, body: write ? JSON.stringify(body || {}) : undefined });
  let data = null;
  try { data = await r.json(); } catch (e) { data = { detail: r.statusText }; }
  if (!r.ok) { const err = new Error(data.detail || r.statusText); err.status = r.status; err.data = data; throw err; }
  return data;
}
function message(text, info, sticky) {
  const m = $("message");
  clearTimeout(message.t);
  if (!text) { m.hidden = true; return; }
  m.textContent = text; m.className = info ? "info" : ""; m.hidden = false;
  if (!sticky) message.t = setTimeout(() => { m.hidden = true; }, info ? 4000 : 9000);
}
$("message").onclick = () => { $("message").hidden = true; };
const clone = (x) => JSON.parse(JSON.stringify(x));

// ---------- loading ----------
async function init() {
  const r0 = await fetch("/api/config");
  S.config = await r0.json();
  const sel = $("class");
  S.config.classes.forEach((c, i) => { const o = document.createElement("option"); o.value = i; o.textContent = `${i < 9 ? i + 1 + " " : ""}${c}`; sel.appendChild(o); });
  sel.onchange = () => { setClass(+sel.value); sel.blur(); };
  const ms = localStorage.getItem("gg.minScore");
  $("min-score").value = ms !== null ? ms : S.config.min_score;
  const kl = $("keys");
  const labels = { draw: "draw a new box with the next drag (even over a box)", next: "next image", previous: "previous image",
    next_unlabelled: "next image not done", save: "save now", undo: "undo", redo: "redo (also Ctrl+Shift+Z)",
    delete: "delete the selected box", accept_suggestion: "accept the selected (or best) suggestion",
    suggest: "model suggestions", reviewed: "mark the image done (or not)", class_picker: "pick a class by typing its name", rotate_left: "rotate top box -5° (shift: 1°)",
    rotate_right: "rotate top box +5° (shift: 1°)", reset_zoom: "reset zoom", next_object: "select the next object",
    cancel: "deselect", turn_top: "turn the top view by 90° (it starts turned to match the photo)" };
  for (const [a, k] of Object.entries(S.config.keys)) {
    const dt = document.createElement("dt"); dt.textContent = k; const dd = document.createElement("dd"); dd.textContent = labels[a] || a;
    dt.dataset.action = a; kl.append(dt, dd);
  }
  kl.insertAdjacentHTML("beforeend", "<dt>1-9</dt><dd>class (of the selected box, and of new boxes); every class: " +
    `${S.config.keys.class_picker} and type its name</dd><dt>Enter</dt><dd>confirm this level's top and side boxes</dd>`);
  pollModel();
  await refreshList();
  const want = decodeURIComponent(location.hash.slice(1));
  const first = S.captures.find((c) => c.id === want) || S.captures.find((c) => c.status !== "done") || S.captures[0];
  if (first) await openCapture(first.id);
  window.gg.ready = true;
}

// the model loads when the server starts: the header says so until it is ready
async function pollModel() {
  const el = $("model-state");
  try {
    const st = await api("GET", "/api/model"); S.model = st;
    el.textContent = st.phase === "loading" ? `model loading… ${st.elapsed_s.toFixed(0)} s` : st.phase === "error" ? "model: error" : "model ready";
    el.title = st.phase === "error" ? st.step : (S.config.model_shapes ? "the model does not know this catalogue's classes: its suggestions carry a shape class (unknown:…), give each its class with a number key" : "");
    el.className = st.phase === "error" ? "err" : st.phase === "loading" ? "" : "ok";
    if (st.phase === "loading" || st.phase === "not loaded") setTimeout(pollModel, 500);
  } catch (e) { setTimeout(pollModel, 1000); }
}

async function refreshList() {
  const r = await api("GET", "/api/captures");
  S.captures = r.captures; S.progress = r.progress;
  const sel = $("capture"); const cur = S.cid;
  sel.innerHTML = "";
  for (const c of S.captures) {
    const o = document.createElement("option"); o.value = c.id;
    o.textContent = `${c.status === "done" ? "✓" : c.status === "in progress" ? "…" : c.status === "error" ? "✗" : "○"} ${c.id}`;
    o.title = `${c.id}: ${c.status}` + (c.error ? ` (${c.error})` : c.incomplete ? `, ${c.incomplete} objects without all their levels` : ""); sel.appendChild(o);
  }
  if (cur) sel.value = cur;
  const p = S.progress;
  $("progress").textContent = `done ${p.done} / ${p.total} · in progress ${p.status["in progress"]}` +
    (p.incomplete_objects ? ` · ${p.incomplete_objects} objects lack levels` : "");
  $("counts").innerHTML = Object.entries(p.per_class).map(([c, n]) => `<li>${c}: ${n}</li>`).join("") || "<li>none yet</li>";
}

async function openCapture(cid) {
  await S.chain;
  // the undo history belongs to one image: it goes as soon as another image is asked for,
  // whether or not that one opens
  // and no edit can reach the file of this id until its own labels are here
  Object.assign(S, { cid, doc: null, saved: null, boxes: {}, sel: null, history: [], future: [], suggestions: [], selSug: null,
    cross: null, openError: null });
  S.openToken = (S.openToken || 0) + 1; const token = S.openToken;
  S.crossToken = (S.crossToken || 0) + 1;             // cross views still loading belong to the last image
  if (location.hash !== "#" + encodeURIComponent(cid)) history.replaceState(null, "", "#" + encodeURIComponent(cid));
  $("capture").value = cid;
  let r, img;
  try {
    r = await api("GET", `/api/captures/${encodeURIComponent(cid)}/labels`);
    img = new Image();
    await new Promise((ok, bad) => { img.onload = ok; img.onerror = () => bad(new Error(`${cid}: the image failed to load; check ${cid}/rgb.png, then reload`)); img.src = `/api/captures/${encodeURIComponent(cid)}/image?r=${Date.now()}`; });
  } catch (e) {
    if (token !== S.openToken) return;
    Object.assign(S, { doc: null, img: null, saved: null, boxes: {}, openError: e.message });
    message(`This image cannot be opened: ${e.message}`, false, true);
    setSaveState("not opened", "err"); renderAll(); refreshList().catch(() => {}); return;
  }
  if (token !== S.openToken) return;
  Object.assign(S, { img, W: r.width, H: r.height, doc: r.doc, rev: r.doc.revision, saved: JSON.stringify(r.doc), boxes: r.boxes });
  if (!$("message").className) message("");
  renderOutside();
  $("reviewed").checked = !!S.doc.reviewed;
  fitView(); renderAll(); setSaveState(`rev ${S.rev}`, "ok");
}

// ---------- editing: every change goes through commit (undo history + autosave) ----------
function commit(mutate) {
  if (!S.doc) return;
  const before = JSON.stringify(S.doc);
  mutate(S.doc);
  if (JSON.stringify(S.doc) === before) return;
  S.history.push(before); S.future = [];
  save(); renderAll();
}
function undo() { if (!S.doc || !S.history.length) return; S.future.push(JSON.stringify(S.doc)); S.doc = JSON.parse(S.history.pop()); afterHistory(); }
function redo() { if (!S.doc || !S.future.length) return; S.history.push(JSON.stringify(S.doc)); S.doc = JSON.parse(S.future.pop()); afterHistory(); }
function afterHistory() {
  if ($("message").className === "info") message("");      // a note about the undone change is stale now
  if (S.sel && !objById(S.sel)) S.sel = null;
  S.cross = null; $("reviewed").checked = !!S.doc.reviewed; save(); renderAll();
  if (S.sel) openCross(S.sel);
}
function save() {
  const cid = S.cid, snapshot = clone(S.doc);
  S.pending++; setSaveState("saving…", "");
  S.chain = S.chain.then(async () => {
    try {
      const r = await api("PUT", `/api/captures/${encodeURIComponent(cid)}/labels`, { base_revision: S.rev, doc: snapshot });
      if (cid !== S.cid) return;
      S.rev = r.doc.revision; S.saved = JSON.stringify(r.doc); S.boxes = r.boxes;
      setSaveState(`saved rev ${S.rev}`, "ok"); renderOutside();
      refreshList(); drawFront();
    } catch (e) {
      if (cid !== S.cid) return;
      if (e.status === 409) {
        // another tab saved first: its labels win, this tab reloads them (docs/labelling.md)
        message("These labels were changed in another tab or window; reloaded them. Your last change was not saved.");
        S.doc = e.data.current; S.rev = S.doc.revision; S.saved = JSON.stringify(S.doc);
        S.history = []; S.future = []; S.cross = null; S.sel = null;
        const r = await api("GET", `/api/captures/${encodeURIComponent(cid)}/labels`); S.boxes = r.boxes;
        refreshList();
        setSaveState(`reloaded rev ${S.rev}`, "ok");        // in sync with the file again
      } else {
        message(`Not saved: ${e.message}`);
        S.doc = JSON.parse(S.saved);
        S.history.pop(); S.future = [];           // the refused change is not in the history to undo
        setSaveState("not saved", "err");
      }
      renderAll();
    } finally { S.pending--; }
  });
  return S.chain;
}
function setSaveState(t, cls) { const e = $("save-state"); e.textContent = t; e.className = cls || "muted"; }
const objById = (id) => S.doc && S.doc.objects.find((o) => o.id === id);
const nextId = () => Math.max(0, ...S.doc.objects.map((o) => o.id)) + 1;

function setClass(i) {
  if (!S.sel && S.selSug != null && S.suggestions[S.selSug]) { acceptSuggestion(i); return; }
  S.cls = i; $("class").value = i;
  const o = objById(S.sel);
  if (o && o.category !== S.config.classes[i]) commit(() => { o.category = S.config.classes[i]; o.source = "human"; delete o.score; });
  renderSide();
}

// ---------- the front (RGB) view: zoom, pan, draw, move, resize ----------
const front = $("front"), fctx = front.getContext("2d");
function fitView() {
  front.width = front.clientWidth; front.height = front.clientHeight;
  if (!S.W) return;
  const s = Math.min(front.width / S.W, front.height / S.H);
  S.view = { s, ox: (front.width - S.W * s) / 2, oy: (front.height - S.H * s) / 2 };
}
const toImg = (x, y) => [(x - S.view.ox) / S.view.s - 0.5, (y - S.view.oy) / S.view.s - 0.5];
const toCanvas = (u, v) => [S.view.ox + (u + 0.5) * S.view.s, S.view.oy + (v + 0.5) * S.view.s];
function classColour(cat) { return COLOURS[Math.max(0, S.config.classes.indexOf(cat)) % COLOURS.length]; }

function drawFront() {
  if (front.width !== front.clientWidth || front.height !== front.clientHeight) fitView();
  fctx.setTransform(1, 0, 0, 1, 0, 0); fctx.fillStyle = "#000"; fctx.fillRect(0, 0, front.width, front.height);
  if (!S.img || !S.doc) {
    if (S.openError) {                           // say on the canvas too why there is no image
      fctx.fillStyle = "#f77"; fctx.font = "14px sans-serif";
      wrapText(fctx, `This image cannot be opened: ${S.openError}`, 40, front.height / 2 - 30, front.width - 80, 20);
    }
    return;
  }
  fctx.imageSmoothingEnabled = S.view.s < 2;
  fctx.drawImage(S.img, S.view.ox, S.view.oy, S.W * S.view.s, S.H * S.view.s);
  for (const o of S.doc.objects) {
    const fb = S.boxes[o.id];
    if (fb && fb.wireframe) drawWire(fb.wireframe, o.id === S.sel ? "#7fff7f" : "rgba(127,255,127,.65)");
  }
  S.labelRects = [];
  for (const o of S.doc.objects) drawRect(o.front, S.config.classes.includes(o.category) ? classColour(o.category) : "#ff3030", o.id === S.sel, `${o.id} ${o.category}${o.levels.length < S.config.levels ? " (" + o.levels.length + "/" + S.config.levels + ")" : ""}`, false);
  visibleSuggestions().forEach(({ sg, i }) => {
    drawRect(sg.front, "#e8c547", i === S.selSug, `${sg.category.startsWith(UNKNOWN) ? sg.category.slice(UNKNOWN.length) + "?" : sg.category} ${sg.score.toFixed(2)}`, true);
    if (i === S.selSug && sg.feedback && sg.feedback.wireframe) drawWire(sg.feedback.wireframe, "rgba(232,197,71,.8)");
  });
  if (S.drag && S.drag.kind === "new") drawRect(S.drag.box, classColour(S.config.classes[S.cls]), true, "", false);
  if (S.pendingBox) drawRect(S.pendingBox, classColour(S.config.classes[S.cls]), true, "…", true);
}
// a suggestion over an object already labelled (IoU > 0.5, or mostly inside it) is not shown:
// accepting it would make a duplicate
function boxIoU(a, b) {
  const w = Math.max(0, Math.min(a[2], b[2]) - Math.max(a[0], b[0])), h = Math.max(0, Math.min(a[3], b[3]) - Math.max(a[1], b[1]));
  const ar = (x) => Math.max(1e-9, (x[2] - x[0]) * (x[3] - x[1])), i = w * h;
  return { iou: i / (ar(a) + ar(b) - i), inA: i / ar(a) };
}
function covered(sg) { return S.doc && S.doc.objects.some((o) => { const q = boxIoU(sg.front, o.front); return q.iou > 0.5 || q.inA > 0.8; }); }
function visibleSuggestions() { return S.suggestions.map((sg, i) => ({ sg, i })).filter(({ sg }) => !covered(sg)); }
function wrapText(ctx, text, x, y, w, lh) {
  let line = "";
  for (const word of text.split(" ")) {
    if (line && ctx.measureText(line + " " + word).width > w) { ctx.fillText(line, x, y); y += lh; line = word; }
    else line = line ? line + " " + word : word;
  }
  if (line) ctx.fillText(line, x, y);
}
function drawRect(b, colour, selected, label, dashed) {
  const [x0, y0] = toCanvas(b[0], b[1]), [x1, y1] = toCanvas(b[2], b[3]);
  fctx.save(); fctx.strokeStyle = colour; fctx.lineWidth = selected ? 2.5 : 1.5;
  if (dashed) fctx.setLineDash([6, 4]);
  fctx.strokeRect(x0, y0, x1 - x0, y1 - y0); fctx.setLineDash([]);
  if (selected && !dashed) { fctx.fillStyle = colour; for (const [x, y] of [[x0, y0], [x1, y0], [x0, y1], [x1, y1]]) fctx.fillRect(x - 4, y - 4, 8, 8); }
  if (label) {
    // each label takes a free place: above the box, else moved down inside it, never over another label
    fctx.font = "12px sans-serif"; const w = fctx.measureText(label).width + 6, rs = S.labelRects || [];
    let ly = y0 - 16;
    const hits = (y) => rs.some((r) => x0 < r[0] + r[2] && r[0] < x0 + w && y < r[1] + 16 && r[1] < y + 16);
    for (let k = 0; k < 40 && hits(ly); k++) ly += 16;
    rs.push([x0, ly, w]);
    fctx.fillStyle = "rgba(0,0,0,.75)"; fctx.fillRect(x0, ly, w, 16); fctx.fillStyle = colour; fctx.fillText(label, x0 + 3, ly + 12);
  }
  fctx.restore();
}
function drawWire(w, colour) {
  fctx.save(); fctx.strokeStyle = colour; fctx.lineWidth = 1.5; fctx.beginPath();
  for (const [a, b] of w.edges) { const p = toCanvas(...w.corners[a]), q = toCanvas(...w.corners[b]); fctx.moveTo(...p); fctx.lineTo(...q); }
  fctx.stroke(); fctx.restore();
}
function hitFront(x, y) {
  // a corner handle of the selected box, then the inside of any box (smallest first)
  const o = objById(S.sel);
  if (o) {
    const [x0, y0] = toCanvas(o.front[0], o.front[1]), [x1, y1] = toCanvas(o.front[2], o.front[3]);
    const cs = [[x0, y0, 0, 1], [x1, y0, 2, 1], [x0, y1, 0, 3], [x1, y1, 2, 3]];
    for (const [cx, cy, iu, iv] of cs) if (Math.abs(x - cx) <= HANDLE && Math.abs(y - cy) <= HANDLE) return { kind: "resize", id: o.id, iu, iv };
  }
  const [u, v] = toImg(x, y);
  const inside = (b) => u >= b[0] && u <= b[2] && v >= b[1] && v <= b[3];
  const area = (b) => (b[2] - b[0]) * (b[3] - b[1]);
  const sgs = visibleSuggestions().filter(({ sg }) => inside(sg.front)).sort((a, b) => area(a.sg.front) - area(b.sg.front));
  const objs = S.doc.objects.filter((ob) => inside(ob.front)).sort((a, b) => area(a.front) - area(b.front));
  if (objs.length) return { kind: "move", id: objs[0].id };
  if (sgs.length) return { kind: "suggestion", i: sgs[0].i };
  return null;
}
front.addEventListener("contextmenu", (e) => e.preventDefault());
front.addEventListener("mousedown", (e) => {
  if (!S.doc) return;
  const x = e.offsetX, y = e.offsetY;
  if (e.button === 2 || e.button === 1) { S.drag = { kind: "pan", x, y, ox: S.view.ox, oy: S.view.oy }; return; }
  const hit = S.drawForce ? null : hitFront(x, y);
  S.drawForce = false;
  const [u, v] = toImg(x, y);
  if (hit && hit.kind === "suggestion") { S.selSug = hit.i; S.sel = null; renderAll(); return; }
  if (hit) {
    if (S.sel !== hit.id) { S.sel = hit.id; S.selSug = null; openCross(hit.id); }
    const o = objById(hit.id);
    S.drag = { kind: hit.kind, id: hit.id, iu: hit.iu, iv: hit.iv, u, v, orig: o.front.slice(), box: o.front.slice() };
  } else {
    S.drag = { kind: "new", u, v, box: [u, v, u, v] };
  }
  renderAll();
});
window.addEventListener("mousemove", (e) => {
  const d = S.drag; if (!d) return;
  const r = front.getBoundingClientRect(), x = e.clientX - r.left, y = e.clientY - r.top;
  if (d.kind === "pan") { S.view.ox = d.ox + x - d.x; S.view.oy = d.oy + y - d.y; drawFront(); return; }
  const [u, v] = toImg(x, y).map((a, k) => Math.max(0, Math.min(a, (k ? S.H : S.W) - 1)));
  if (d.kind === "new") d.box = [Math.min(d.u, u), Math.min(d.v, v), Math.max(d.u, u), Math.max(d.v, v)];
  else if (d.kind === "move") { const du = u - d.u, dv = v - d.v; d.box = [d.orig[0] + du, d.orig[1] + dv, d.orig[2] + du, d.orig[3] + dv]; }
  else if (d.kind === "resize") { const b = d.orig.slice(); b[d.iu] = u; b[d.iv] = v; d.box = [Math.min(b[0], b[2]), Math.min(b[1], b[3]), Math.max(b[0], b[2]), Math.max(b[1], b[3])]; }
  if (d.kind !== "new") { const o = objById(d.id); o.front = d.box; }
  drawFront();
});
window.addEventListener("mouseup", async () => {
  const d = S.drag; S.drag = null; if (!d || d.kind === "pan") return;
  const round = (b) => b.map((a) => Math.round(a * 100) / 100);
  // a box is kept only when its frustum has points to label: the views are asked for first,
  // and a box on bare table (or off the objects) is dropped with the server's reason
  if (d.kind === "new") {
    const b = round(d.box);
    if (b[2] - b[0] < 3 || b[3] - b[1] < 3) { S.sel = null; S.cross = null; renderAll(); return; }
    const cid = S.cid; S.t0 = performance.now(); S.pendingBox = b; drawFront();
    let r = null;
    try { r = await (S.pendingViews = fetchViews(b, [])); } catch (e) { message(`No box drawn: ${e.message}`); }
    S.pendingBox = null;
    if (!r || cid !== S.cid) { S.t0 = null; renderAll(); return; }
    const id = nextId();
    S.sel = id; S.selSug = null;
    commit((doc) => doc.objects.push({ id, category: S.config.classes[S.cls], source: "human", front: b, levels: [] }));
    openCross(id, 1, r);
  } else {
    const o = objById(d.id); const nb = round(d.box);
    o.front = d.orig;                            // restore, then change through commit
    if (nb.some((a, k) => Math.abs(a - d.orig[k]) > 0.01)) {
      const cid = S.cid; S.t0 = performance.now();
      let r = null;
      try { r = await (S.pendingViews = fetchViews(nb, [], d.id)); } catch (e) { message(`The box was put back: ${e.message}`); }
      if (!r || cid !== S.cid) { S.t0 = null; renderAll(); return; }
      const hadLevels = o.levels.length > 0;
      commit(() => { o.front = nb; o.levels = []; o.source = "human"; delete o.score; delete o.box_table; });
      if (hadLevels) message("The front box changed, so its frustum did: label its cross views again.", true);
      openCross(d.id, 1, r);
    }
    renderAll();
  }
});
front.addEventListener("wheel", (e) => {
  e.preventDefault(); const f = Math.exp(-e.deltaY * 0.0015), x = e.offsetX, y = e.offsetY;
  S.view.ox = x - (x - S.view.ox) * f; S.view.oy = y - (y - S.view.oy) * f; S.view.s *= f; drawFront();
}, { passive: false });
window.addEventListener("resize", () => { fitView(); drawFront(); });

// ---------- cross views: top (oriented box) and side, one recursion level at a time ----------
const vcan = { top: $("top"), side: $("side") };
// the other objects' 3D boxes go along: their points are dimmed in the views
const fetchViews = (front, levels, id) => api("POST", `/api/captures/${encodeURIComponent(S.cid)}/views`, { front, levels,
  others: Object.entries(S.boxes || {}).filter(([k, fb]) => +k !== id && fb && fb.box_table && objById(+k)).map(([, fb]) => fb.box_table) });
// a top box turned by pi is the same box: angles are shown and started in (-90°, 90°]
const wrapAngle = (a) => { let x = a - Math.PI * Math.round(a / Math.PI); if (x <= -Math.PI / 2 + 1e-9) x += Math.PI; return x; };
async function openCross(id, level, pre) {
  const o = objById(id); if (!o) return;
  const k = level || Math.min(o.levels.length + 1, S.config.levels);      // 1-based level to show
  const token = (S.crossToken = (S.crossToken || 0) + 1);
  let r = pre;
  if (!r) {
    try { r = await fetchViews(o.front, o.levels.slice(0, k - 1), id); }
    catch (e) { if (token === S.crossToken) { S.cross = null; message(e.message); renderSide(); } return; }
  }
  if (token !== S.crossToken) return;
  const imgs = {};
  await Promise.all(["top", "side"].map((n) => new Promise((ok) => { const im = new Image(); im.onload = ok; im.src = r.images[n]; imgs[n] = im; })));
  if (token !== S.crossToken) return;
  const vt = {};
  for (const n of ["top", "side"]) vt[n] = fitContent(r.extent[n], vcan[n]);
  vt.top.rot = ((r.turn ? r.turn.top : 0) + (S.topTurn || 0)) % 4;      // the photo's up is up
  const stored = o.levels[k - 1];
  const same = stored && JSON.stringify(stored.view) === JSON.stringify(r.view);
  const guessTop = r.guess ? r.guess.top.slice() : null;
  if (guessTop) guessTop[4] = wrapAngle(guessTop[4]);
  S.cross = { id, level: k, data: r, imgs, top: same ? stored.top.slice() : guessTop,
    side: same ? stored.side.slice() : (r.guess ? r.guess.side.slice() : null), edited: !same && !!r.guess, sel: null, vt,
    finished: same && k === S.config.levels && o.levels.length >= S.config.levels };   // every level there already
  if (S.t0) { S.lastViewsMs = performance.now() - S.t0; window.gg.viewsMs.push(S.lastViewsMs); S.t0 = null; }
  renderSide();
}
// each cross view is shown zoomed onto its points (the object is small at 2 mm per pixel)
function fitContent(ext, cv) {
  const [u0, v0, u1, v1] = ext, m = 24, w = u1 - u0 + 1 + 2 * m, h = v1 - v0 + 1 + 2 * m;
  const s = Math.max(1, Math.min(6, cv.width / w, cv.height / h));
  return { s, ox: cv.width / 2 - s * (u0 + u1 + 1) / 2, oy: cv.height / 2 - s * (v0 + v1 + 1) / 2 };
}
function obbCorners(b) {
  const [cu, cv, w, h, a] = b, c = Math.cos(a), s = Math.sin(a);
  const d1 = [0.5 * w * c, 0.5 * w * s], d2 = [-0.5 * h * s, 0.5 * h * c];
  return [[1, 1], [-1, 1], [-1, -1], [1, -1]].map(([i, j]) => [cu + i * d1[0] + j * d2[0], cv + i * d1[1] + j * d2[1]]);
}
function drawViews() {
  for (const n of ["top", "side"]) {
    const cv = vcan[n], ctx = cv.getContext("2d");
    ctx.setTransform(1, 0, 0, 1, 0, 0); ctx.fillStyle = "#000"; ctx.fillRect(0, 0, cv.width, cv.height);
    if (!S.cross) continue;
    const t = S.cross.vt[n];
    ctx.setTransform(viewM(n)); ctx.imageSmoothingEnabled = false;
    ctx.drawImage(S.cross.imgs[n], 0, 0);
    drawCues(ctx, n, t, cv);
    ctx.setTransform(viewM(n));
    const b = S.cross[n]; if (!b) continue;
    const o = objById(S.cross.id); ctx.strokeStyle = o ? classColour(o.category) : "#fff"; ctx.lineWidth = 1.5 / t.s;
    const pts = n === "top" ? obbCorners(b) : [[b[0], b[1]], [b[2], b[1]], [b[2], b[3]], [b[0], b[3]]];
    ctx.beginPath(); pts.forEach(([u, v], i) => (i ? ctx.lineTo(u + 0.5, v + 0.5) : ctx.moveTo(u + 0.5, v + 0.5))); ctx.closePath(); ctx.stroke();
    ctx.fillStyle = ctx.strokeStyle; const hs = 3 / t.s; for (const [u, v] of pts) ctx.fillRect(u + 0.5 - hs, v + 0.5 - hs, 2 * hs, 2 * hs);
    if (n === "top") { const [p, q] = [pts[0], pts[3]]; ctx.beginPath(); ctx.moveTo((p[0] + q[0]) / 2 + .5, (p[1] + q[1]) / 2 + .5); ctx.lineTo(b[0] + .5, b[1] + .5); ctx.stroke(); }
  }
}
// what makes the hidden extent readable: the table's line in the side view, which side the
// camera is on (top view: below; side view: left), and a scale bar (views.view_cues)
function drawCues(ctx, n, t, cv) {
  const q = S.cross.data.cues; if (!q) return;
  if (n === "side") {
    const y = t.oy + (q.ground_v + 0.5) * t.s;
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    ctx.save(); ctx.strokeStyle = "rgba(214,170,96,.95)"; ctx.setLineDash([6, 4]); ctx.lineWidth = 1.5;
    ctx.beginPath(); ctx.moveTo(0, y); ctx.lineTo(cv.width, y); ctx.stroke(); ctx.restore();
    ctx.fillStyle = "rgba(214,170,96,.95)"; ctx.font = "11px sans-serif"; ctx.fillText("table", cv.width - 34, y - 4);
  }
  ctx.setTransform(1, 0, 0, 1, 0, 0);
  ctx.font = "11px sans-serif"; ctx.fillStyle = "#8fd3ff";
  if (n === "top") {
    const k = t.rot || 0, lab = ["camera ▼", "◀ camera", "camera ▲", "camera ▶"][k], w = ctx.measureText(lab).width;
    const [x, y] = [[(cv.width - w) / 2, cv.height - 6], [4, cv.height / 2], [(cv.width - w) / 2, 14], [cv.width - w - 4, cv.height / 2]][k];
    ctx.fillText(lab, x, y);
  }
  else ctx.fillText("◀ camera", 4, cv.height - 6);
  // a bar of a round length between 30 and 120 canvas pixels at the current zoom
  const pxPerM = t.s / q.scale_m;
  const m = [0.005, 0.01, 0.02, 0.05, 0.1, 0.2].find((x) => x * pxPerM >= 30) || 0.2, L = m * pxPerM;
  const x0 = cv.width - 10 - L, y0 = 14;
  ctx.fillStyle = "rgba(0,0,0,.55)"; ctx.fillRect(x0 - 4, 2, L + 8, 18);
  ctx.strokeStyle = "#fff"; ctx.lineWidth = 2; ctx.beginPath();
  ctx.moveTo(x0, y0 - 4); ctx.lineTo(x0, y0); ctx.lineTo(x0 + L, y0); ctx.lineTo(x0 + L, y0 - 4); ctx.stroke();
  ctx.fillStyle = "#fff"; ctx.font = "10px sans-serif";
  const lab = m < 0.01 ? `${m * 1000} mm` : `${m * 100} cm`; ctx.fillText(lab, x0 + L / 2 - ctx.measureText(lab).width / 2, y0 - 4);
  S.cross.scaleBar = S.cross.scaleBar || {}; S.cross.scaleBar[n] = { m, px: L };
}
// a view's pixels on its canvas: zoom s and offset (ox, oy), then ``rot`` quarter turns (clockwise)
// about the canvas centre (the top view is turned to match the photo, views.photo_turn, and by t)
function turnM(n) {
  const cv = vcan[n], k = (S.cross && S.cross.vt[n].rot) || 0;
  return new DOMMatrix().translate(cv.width / 2, cv.height / 2).rotate(90 * k).translate(-cv.width / 2, -cv.height / 2);
}
function viewM(n) { const t = S.cross.vt[n]; return turnM(n).translate(t.ox, t.oy).scale(t.s); }
function turnTop() {
  if (!S.cross) return;
  S.topTurn = ((S.topTurn || 0) + 1) % 4; S.cross.vt.top.rot = ((S.cross.data.turn ? S.cross.data.turn.top : 0) + S.topTurn) % 4;
  drawViews(); renderSide();
}
function viewPos(n, e) {
  const r = vcan[n].getBoundingClientRect(), t = S.cross.vt[n];
  const x = (e.clientX - r.left) * vcan[n].width / r.width, y = (e.clientY - r.top) * vcan[n].height / r.height;
  const p = viewM(n).inverse().transformPoint(new DOMPoint(x, y));
  return [p.x - 0.5, p.y - 0.5];
}
for (const n of ["top", "side"]) {
  vcan[n].addEventListener("contextmenu", (e) => e.preventDefault());
  vcan[n].addEventListener("wheel", (e) => {                 // zoom at the cursor
    if (!S.cross) return; e.preventDefault();
    const t = S.cross.vt[n], r = vcan[n].getBoundingClientRect(), f = Math.exp(-e.deltaY * 0.0015);
    const q = turnM(n).inverse().transformPoint(new DOMPoint((e.clientX - r.left) * vcan[n].width / r.width, (e.clientY - r.top) * vcan[n].height / r.height));
    const x = q.x, y = q.y;
    t.ox = x - (x - t.ox) * f; t.oy = y - (y - t.oy) * f; t.s *= f; drawViews();
  }, { passive: false });
  vcan[n].addEventListener("mousedown", (e) => {
    if (!S.cross) return; e.preventDefault();
    if (e.button === 2 || e.button === 1) {                    // pan
      const t = S.cross.vt[n]; S.vdrag = { n, kind: "pan", x: e.clientX, y: e.clientY, ox: t.ox, oy: t.oy }; return;
    }
    const [u, v] = viewPos(n, e), b = S.cross[n]; S.cross.sel = n;
    let kind = "new", corner = -1;
    if (b && !S.drawForce) {
      const pts = n === "top" ? obbCorners(b) : [[b[0], b[1]], [b[2], b[1]], [b[2], b[3]], [b[0], b[3]]];
      const tol = 6 / S.cross.vt[n].s;
      corner = pts.findIndex(([a, c]) => Math.abs(a - u) <= tol && Math.abs(c - v) <= tol);
      if (corner >= 0) kind = "resize";
      else if (n === "top" ? insideObb(b, u, v) : (u >= b[0] && u <= b[2] && v >= b[1] && v <= b[3])) kind = "move";
    }
    S.drawForce = false;
    S.vdrag = { n, kind, corner, u, v, orig: b ? b.slice() : null };
  });
}
function insideObb(b, u, v) { const [cu, cv, w, h, a] = b, du = u - cu, dv = v - cv; const x = du * Math.cos(a) + dv * Math.sin(a), y = -du * Math.sin(a) + dv * Math.cos(a); return Math.abs(x) <= w / 2 && Math.abs(y) <= h / 2; }
window.addEventListener("mousemove", (e) => {
  const d = S.vdrag; if (!d || !S.cross) return;
  if (d.kind === "pan") {
    const t = S.cross.vt[d.n], r = vcan[d.n].getBoundingClientRect();
    const inv = turnM(d.n).inverse(), sx = vcan[d.n].width / r.width, sy = vcan[d.n].height / r.height;
    const a = inv.transformPoint(new DOMPoint(d.x * sx, d.y * sy)), b = inv.transformPoint(new DOMPoint(e.clientX * sx, e.clientY * sy));
    t.ox = d.ox + b.x - a.x; t.oy = d.oy + b.y - a.y;
    drawViews(); return;
  }
  const [u, v] = viewPos(d.n, e);
  if (d.kind === "new") {
    const b = [Math.min(d.u, u), Math.min(d.v, v), Math.max(d.u, u), Math.max(d.v, v)];
    S.cross[d.n] = d.n === "top" ? [(b[0] + b[2]) / 2, (b[1] + b[3]) / 2, b[2] - b[0], b[3] - b[1], 0] : b;
  } else if (d.kind === "move") {
    const o = d.orig.slice(), du = u - d.u, dv = v - d.v;
    S.cross[d.n] = d.n === "top" ? [o[0] + du, o[1] + dv, o[2], o[3], o[4]] : [o[0] + du, o[1] + dv, o[2] + du, o[3] + dv];
  } else if (d.n === "top") {
    const [cu, cv, , , a] = d.orig, pts = obbCorners(d.orig), opp = pts[(d.corner + 2) % 4];
    const c = Math.cos(a), s = Math.sin(a), loc = (p) => [(p[0] - cu) * c + (p[1] - cv) * s, -(p[0] - cu) * s + (p[1] - cv) * c];
    const p = loc([u, v]), q = loc(opp), m = [(p[0] + q[0]) / 2, (p[1] + q[1]) / 2];
    S.cross.top = [cu + m[0] * c - m[1] * s, cv + m[0] * s + m[1] * c, Math.abs(p[0] - q[0]), Math.abs(p[1] - q[1]), a];
  } else {
    const b = d.orig.slice(), ix = [[0, 1], [2, 1], [2, 3], [0, 3]][d.corner]; b[ix[0]] = u; b[ix[1]] = v;
    S.cross.side = [Math.min(b[0], b[2]), Math.min(b[1], b[3]), Math.max(b[0], b[2]), Math.max(b[1], b[3])];
  }
  S.cross.edited = true; drawViews(); renderCrossControls();
});
window.addEventListener("mouseup", () => { if (S.vdrag) { const pan = S.vdrag.kind === "pan"; S.vdrag = null; if (!pan) renderCrossControls(); } });
function rotateTop(deg) { if (!S.cross || !S.cross.top) return; S.cross.top[4] = wrapAngle(S.cross.top[4] + deg * Math.PI / 180); S.cross.edited = true; drawViews(); renderCrossControls(); }
const valid = (c) => c && c.top && c.side && c.top[2] >= 1 && c.top[3] >= 1 && c.side[2] - c.side[0] >= 1 && c.side[3] - c.side[1] >= 1;
async function confirmLevel() {
  const c = S.cross; if (!valid(c)) return;
  if (c.finished && !c.edited) return;                // every level is there as shown: nothing to confirm
  const o = objById(c.id); if (!o) return;
  const r3 = (a) => a.map((x) => Math.round(x * 1000) / 1000);
  const lev = { view: c.data.view, top: r3(c.top), side: r3(c.side) };
  const old = o.levels[c.level - 1];
  if (!old || JSON.stringify(old) !== JSON.stringify(lev)) {
    // a changed level changes the views of the levels after it: those are labelled again
    commit(() => { o.levels = o.levels.slice(0, c.level - 1).concat([lev]); o.source = "human"; delete o.score; });
  }
  if (c.level < S.config.levels) await openCross(c.id, c.level + 1);
  else { await S.chain; if (S.cross && S.cross.id === c.id) { S.cross.finished = true; S.cross.edited = false; } renderSide(); }
}
function renderCrossControls() {
  const c = S.cross, fin = !!(c && c.finished && !c.edited);
  $("confirm-level").disabled = !valid(c) || fin;
  $("confirm-level").textContent = fin ? "✓ finished" : "confirm level (Enter)";
  const st = $("finished"); st.hidden = !fin;
  if (fin) st.textContent = `Object ${c.id} is finished: all ${S.config.levels} levels labelled. Draw the next box, pick a suggestion, or mark the image done (${S.config.keys.reviewed}).`;
  $("box-info").textContent = c ? `top ${c.top ? c.top.slice(0, 4).map((x) => x.toFixed(1)).join(", ") + ", " + (wrapAngle(c.top[4]) * 180 / Math.PI).toFixed(1) + "°" : "-"} · side ${c.side ? c.side.map((x) => x.toFixed(1)).join(", ") : "-"} · ${c.data.n_points} points` : "";
}
function renderSide() {
  const o = objById(S.sel), tabs = $("level-tabs");
  tabs.innerHTML = "";
  if (o) {
    for (let k = 1; k <= S.config.levels; k++) {
      const b = document.createElement("button"); b.textContent = `L${k}${o.levels.length >= k ? " ✓" : ""}`;
      b.disabled = k > o.levels.length + 1; if (S.cross && S.cross.level === k) b.className = "cur";
      b.onclick = () => openCross(o.id, k); tabs.appendChild(b);
    }
  }
  const fb = o && S.boxes[o.id];
  const rot = S.cross ? S.cross.vt.top.rot || 0 : 0;
  $("top-caption").textContent = `top: looking down${rot ? ` · turned ${90 * rot}° to match the photo` : ""} (${S.config.keys.turn_top}: turn 90°; [ ] rotate the box)`;
  $("level-label").textContent = !o ? "(select or draw a box)" : S.cross ? (S.cross.finished && !S.cross.edited ? `object ${o.id} ✓ finished` : `object ${o.id}, level ${S.cross.level} of ${S.config.levels}`) : "";
  if (o && o.levels.length >= S.config.levels && fb && fb.box_table) $("level-label").textContent += ` · box ${fb.box_table.size.map((x) => (x * 100).toFixed(1)).join(" × ")} cm`;
  drawViews(); renderCrossControls();
}

// ---------- lists ----------
function renderAll() {
  drawFront();
  const ul = $("objects"); ul.innerHTML = "";
  if (S.doc) for (const o of S.doc.objects) {
    const li = document.createElement("li"); li.dataset.id = o.id;
    li.textContent = `${o.id} ${o.category} · ${o.source || "human"}${o.score != null ? " " + o.score.toFixed(2) : ""} · levels ${o.levels.length}/${S.config.levels}`;
    if (o.id === S.sel) li.className = "sel";
    li.onclick = () => { S.sel = o.id; S.selSug = null; openCross(o.id); renderAll(); };
    ul.appendChild(li);
  }
  const su = $("suggestions"); su.innerHTML = "";
  visibleSuggestions().forEach(({ sg, i }) => {
    const unk = sg.category.startsWith(UNKNOWN);
    const li = document.createElement("li"); li.textContent = unk ? `suggestion: a ${sg.category.slice(UNKNOWN.length)} shape ${sg.score.toFixed(2)} (press its class: 1-${Math.min(9, S.config.classes.length)} or ${S.config.keys.class_picker})`
      : `suggestion: ${sg.category} ${sg.score.toFixed(2)} (press ${S.config.keys.accept_suggestion})`;
    if (i === S.selSug) li.className = "sel";
    li.onclick = () => { S.selSug = i; S.sel = null; renderAll(); }; su.appendChild(li);
  });
  $("undo").disabled = !S.history.length; $("redo").disabled = !S.future.length;
  renderOutside();
  $("reviewed").checked = !!(S.doc && S.doc.reviewed);
  const so = objById(S.sel);                      // the class list shows the selected box's class
  if (so && S.config.classes.indexOf(so.category) >= 0) { S.cls = S.config.classes.indexOf(so.category); $("class").value = S.cls; }
  renderSide();
}

// ---------- objects of another catalogue: named, re-classed or deleted one by one, or folder-wide ----------
function renderOutside() {
  const box = $("outside-box"), out = S.doc ? S.doc.objects.filter((o) => !S.config.classes.includes(o.category)) : [];
  const key = JSON.stringify(out.map((o) => [o.id, o.category]));
  if (key === S.outsideKey) return;              // rebuilt only when its objects change
  S.outsideKey = key;
  box.hidden = !out.length; if (!out.length) { box.innerHTML = ""; return; }
  const esc = (x) => String(x).replace(/[&<>"']/g, (ch) => `&#${ch.charCodeAt(0)};`);   // names are text, never markup
  const opts = (sel) => `<option value="">class…</option>` + S.config.classes.map((c) => `<option value="${esc(c)}"${c === sel ? " selected" : ""}>${esc(c)}</option>`).join("");
  const cats = [...new Set(out.map((o) => o.category))];
  box.innerHTML = `<strong>${out.length} object${out.length > 1 ? "s are" : " is"} not of this catalogue</strong> (labelled under another one): ` +
    "give each a class or delete it; each fix saves.<ul>" +
    out.map((o) => `<li data-id="${o.id}">${o.id} <b></b> <select class="fix-class">${opts()}</select> <button class="fix-delete">delete</button></li>`).join("") +
    `</ul><div>every <select id="fix-from">${cats.map((c) => `<option></option>`).join("")}</select> in the folder becomes <select id="fix-to">${opts()}</select> <button id="fix-all">apply</button></div>`;
  box.querySelectorAll("li").forEach((li, k) => { li.querySelector("b").textContent = out[k].category; });
  box.querySelectorAll("#fix-from option").forEach((op, k) => { op.textContent = cats[k]; op.value = cats[k]; });
  box.querySelectorAll(".fix-class").forEach((sel) => { sel.onchange = () => { const id = +sel.closest("li").dataset.id, c = sel.value; if (!c) return;
    commit((doc) => { const o = doc.objects.find((x) => x.id === id); o.category = c; o.source = "human"; delete o.score; }); renderOutside(); }; });
  box.querySelectorAll(".fix-delete").forEach((b) => { b.onclick = () => { const id = +b.closest("li").dataset.id; if (S.sel === id) { S.sel = null; S.cross = null; }
    commit((doc) => { doc.objects = doc.objects.filter((x) => x.id !== id); }); renderOutside(); }; });
  $("fix-all").onclick = async () => {
    const from = $("fix-from").value, to = $("fix-to").value; if (!to) { message("pick the class it becomes"); return; }
    await S.chain;
    try {
      const r = await api("POST", "/api/reclass", { from, to });
      message(`${r.objects} objects of class ${from} in ${r.images.length} images are now ${to}`, true);
      await openCapture(S.cid); await refreshList();
    } catch (e) { message(e.message); }
  };
}

// ---------- suggestions, navigation, import / export ----------
async function suggest() {
  if (!S.doc || S.suggesting) return;
  const cid = S.cid, t = Math.max(0, Math.min(1, +$("min-score").value || 0)), t0 = performance.now();
  S.suggesting = true; $("suggest").disabled = true;
  const prog = $("model-progress"); prog.hidden = false; prog.textContent = "model: starting…";
  // the page shows what the model is doing while it runs (GET /api/model)
  const poll = setInterval(async () => {
    try {
      const st = await api("GET", "/api/model");
      prog.textContent = `model: ${st.step || st.phase} · ${((performance.now() - t0) / 1000).toFixed(1)} s`;
    } catch (e) { /* the answer comes with the suggestions */ }
  }, 250);
  try {
    const r = await api("POST", `/api/captures/${encodeURIComponent(cid)}/suggest`, { min_score: t });
    if (cid === S.cid) {
      S.suggestions = r.suggestions.filter((sg) => sg.score >= t || sg.category.startsWith(UNKNOWN)).sort((a, b) => b.score - a.score);
      const vis = visibleSuggestions(), hidden = S.suggestions.length - vis.length;
      S.selSug = vis.length ? vis[0].i : null; S.suggestMs = performance.now() - t0; window.gg.suggestMs.push(S.suggestMs);
      message(`${vis.length} suggestions (${(S.suggestMs / 1000).toFixed(1)} s)` + (hidden ? `; ${hidden} over labelled objects hidden` : "") +
        (vis.some(({ sg }) => sg.category.startsWith(UNKNOWN)) ? ": give a shape suggestion its class with a number key" : ""), true);
    }
  } catch (e) { message(e.message); }
  finally { clearInterval(poll); prog.hidden = true; S.suggesting = false; $("suggest").disabled = false; }
  renderAll();
}
$("min-score").addEventListener("change", (e) => {
  const t = Math.max(0, Math.min(1, +e.target.value || 0)); e.target.value = t; localStorage.setItem("gg.minScore", String(t));
  S.suggestions = S.suggestions.filter((sg) => sg.score >= t || sg.category.startsWith(UNKNOWN)); if (S.selSug != null && S.selSug >= S.suggestions.length) S.selSug = null;
  renderAll(); e.target.blur();
});
// accept the selected (or best) suggestion; with class index ``cls`` it takes that class (a number
// key or the picker on a selected suggestion), which a shape-class suggestion (unknown:...) needs
function acceptSuggestion(cls) {
  const vis = visibleSuggestions(); if (!vis.length) return;
  const i = S.selSug != null && !covered(S.suggestions[S.selSug] || { front: [0, 0, 0, 0] }) ? S.selSug : vis[0].i, sg = S.suggestions[i];
  let category = sg.category;
  if (cls != null) category = S.config.classes[cls];
  else if (!S.config.classes.includes(category)) {
    S.selSug = i; renderAll();
    message(`This suggestion is a ${category.slice(UNKNOWN.length)} shape: press the number of its class (1-${Math.min(9, S.config.classes.length)}) or ${S.config.keys.class_picker} to type it`, true);
    return;
  }
  const id = nextId();
  S.suggestions.splice(i, 1);
  S.selSug = null;
  S.sel = id;                                    // selected before the render, so the class list shows its class
  if (cls != null) { S.cls = cls; $("class").value = cls; }
  commit((doc) => doc.objects.push({ id, category, source: "model", score: sg.score, front: sg.front, levels: sg.levels }));
  openCross(id);
}
function deleteSelected() {
  if (S.sel) { const id = S.sel; S.sel = null; S.cross = null; commit((doc) => { doc.objects = doc.objects.filter((o) => o.id !== id); }); }
  else if (S.selSug != null) { S.suggestions.splice(S.selSug, 1); const v = visibleSuggestions(); S.selSug = v.length ? v[0].i : null; renderAll(); }
}
function go(step) {
  const i = S.captures.findIndex((c) => c.id === S.cid), j = i + step;
  if (j >= 0 && j < S.captures.length) openCapture(S.captures[j].id);
}
async function nextUnlabelled() {
  await S.chain; await refreshList();
  const i = S.captures.findIndex((c) => c.id === S.cid), n = S.captures.length;
  for (let k = 1; k <= n; k++) { const c = S.captures[(i + k) % n]; if (c.status !== "done" && c.status !== "error") return openCapture(c.id); }
  message("Every image is done.", true);
}
async function exportAs(format) {
  await S.chain;
  try {
    const r = await api("POST", "/api/export", { format }), sk = Object.keys(r.skipped);
    message(`exported ${format.toUpperCase()} of the ${r.counts.images} images marked done to ${r.path}` +
      (sk.length ? `; skipped ${sk.length} that cannot be read: ${sk.map((k) => `${k} (${r.skipped[k]})`).join("; ")}` : "") +
      (Object.keys(r.not_taken || {}).length ? `; not done, left out: ${Object.keys(r.not_taken).join(", ")}` : ""), !sk.length);
    window.gg.lastExport = r;
  }
  catch (e) { message(e.message); }
}
$("import").addEventListener("change", async (e) => {
  const files = {}; for (const f of e.target.files) files[f.webkitRelativePath || f.name] = await f.text();
  const format = Object.keys(files).some((n) => n.endsWith(".json")) ? "coco" : "yolo";
  try { const r = await api("POST", "/api/import", { format, files }); message(`imported ${r.added} boxes into ${r.images} images (${r.skipped} already there${r.unmatched.length ? ", no capture for " + r.unmatched.join(", ") : ""})`, true); await refreshList(); await openCapture(S.cid); }
  catch (err) { message(err.message); }
  e.target.value = "";
});
// the class picker: type part of a name, Enter takes the first match (arrows move), Escape closes
function normName(x) { return x.toLowerCase().replace(/[\s_-]+/g, ""); }
function pickerMatches() {
  const q = normName($("class-filter").value);
  return S.config.classes.map((c, i) => ({ c, i })).filter(({ c }) => normName(c).includes(q));
}
function renderPicker() {
  const ul = $("class-matches"), ms = pickerMatches(); ul.innerHTML = "";
  S.pickIdx = Math.max(0, Math.min(S.pickIdx || 0, ms.length - 1));
  ms.forEach(({ c, i }, k) => {
    const li = document.createElement("li"); li.textContent = c; li.dataset.index = i; if (k === S.pickIdx) li.className = "sel";
    li.onmousedown = (e) => { e.preventDefault(); closePicker(); setClass(i); }; ul.appendChild(li);
  });
}
function openPicker() { const f = $("class-filter"); f.value = ""; f.hidden = false; $("class-matches").hidden = false; S.pickIdx = 0; renderPicker(); f.focus(); }
function closePicker() { $("class-filter").hidden = true; $("class-matches").hidden = true; $("class-filter").blur(); }
$("class-filter").addEventListener("input", () => { S.pickIdx = 0; renderPicker(); });
$("class-filter").addEventListener("blur", () => setTimeout(closePicker, 0));
$("class-filter").addEventListener("keydown", (e) => {
  const ms = pickerMatches();
  if (e.key === "Escape") { e.preventDefault(); closePicker(); }
  else if (e.key === "ArrowDown" || e.key === "ArrowUp") { e.preventDefault(); S.pickIdx += e.key === "ArrowDown" ? 1 : -1; renderPicker(); }
  else if (e.key === "Enter") { e.preventDefault(); const m = ms[S.pickIdx || 0]; closePicker(); if (m) setClass(m.i); }
  e.stopPropagation();
});
window.addEventListener("hashchange", () => {        // a link or a typed #scene_id switches the image
  const want = decodeURIComponent(location.hash.slice(1));
  if (want && want !== S.cid && S.captures.some((c) => c.id === want)) openCapture(want);
});
$("prev").onclick = () => go(-1); $("next").onclick = () => go(1); $("next-unlabelled").onclick = nextUnlabelled;
$("capture").onchange = (e) => { openCapture(e.target.value); e.target.blur(); };
$("reviewed").onchange = (e) => commit((doc) => { doc.reviewed = e.target.checked; });
$("undo").onclick = undo; $("redo").onclick = redo; $("suggest").onclick = suggest;
$("export-yolo").onclick = () => exportAs("yolo"); $("export-coco").onclick = () => exportAs("coco");
$("confirm-level").onclick = confirmLevel;

document.addEventListener("keydown", (e) => {
  if (!S.config || e.target.tagName === "INPUT") return;
  const ctrl = e.ctrlKey || e.metaKey;
  // Shift is part of a Ctrl chord's name, so Ctrl+Shift+Z ("ctrl+shift+z") is never Ctrl+Z
  const name = (ctrl ? "ctrl+" : "") + (e.altKey ? "alt+" : "") + (ctrl && e.shiftKey ? "shift+" : "") + e.key;
  const keys = S.config.keys, act = Object.keys(keys).find((a) => keys[a] === name || keys[a] === name.toLowerCase());
  if (!act && !e.ctrlKey && !e.metaKey && /^[1-9]$/.test(e.key)) { const i = +e.key - 1; if (i < S.config.classes.length) setClass(i); return; }
  if (!act && (e.key === "{" || e.key === "}")) { rotateTop(e.key === "{" ? -1 : 1); e.preventDefault(); return; }
  if (!act && e.key === "Enter") { confirmLevel(); e.preventDefault(); return; }
  if (!act && ctrl && e.shiftKey && e.key.toLowerCase() === "z") { redo(); e.preventDefault(); return; }
  if (!act) return;
  e.preventDefault();
  ({ draw: () => { S.drawForce = true; }, next: () => go(1), previous: () => go(-1), next_unlabelled: nextUnlabelled,
    save: () => save(), undo, redo, delete: deleteSelected, accept_suggestion: acceptSuggestion, suggest,
    reviewed: () => commit((doc) => { doc.reviewed = !doc.reviewed; }), class_picker: openPicker,
    turn_top: turnTop, rotate_left: () => rotateTop(-5), rotate_right: () => rotateTop(5), reset_zoom: () => { fitView(); drawFront(); },
    next_object: () => { if (!S.doc.objects.length) return; const i = S.doc.objects.findIndex((o) => o.id === S.sel); S.sel = S.doc.objects[(i + 1) % S.doc.objects.length].id; openCross(S.sel); renderAll(); },
    cancel: () => { S.sel = null; S.selSug = null; S.cross = null; renderAll(); } })[act]();
});

// test and scripting hooks: coordinates of image pixels on screen, state, timings
window.gg = {
  ready: false, viewsMs: [], suggestMs: [], lastExport: null,
  state: () => S, doc: () => S.doc,
  idle: async () => {                             // the box being checked, then every save, have finished
    try { await S.pendingViews; } catch (e) { /* reported on the page */ }
    await new Promise((ok) => setTimeout(ok, 0)); await S.chain; return S.pending === 0;
  },
  imageToClient: (u, v) => { const r = front.getBoundingClientRect(), [x, y] = toCanvas(u, v); return [r.left + x, r.top + y]; },
  viewToClient: (n, u, v) => {
    const r = vcan[n].getBoundingClientRect(), p = viewM(n).transformPoint(new DOMPoint(u + 0.5, v + 0.5));
    return [r.left + p.x * r.width / vcan[n].width, r.top + p.y * r.height / vcan[n].height];
  },
};
init().catch((e) => message(`could not start: ${e.message}`));
