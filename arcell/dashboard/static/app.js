// arcell dashboard page: live sections over a websocket. Every string from the cell is set as text
// (textContent), never as markup; the server's Content-Security-Policy allows only this script.
"use strict";

const $ = (id) => document.getElementById(id);
const token = new URLSearchParams(location.search).get("token");
const state = { plan: null, steps: null, fixing: null, control: null };
let ws = null;
let nextId = 1;

function el(tag, text, cls) {
  const e = document.createElement(tag);
  if (text !== undefined && text !== null) e.textContent = String(text);
  if (cls) e.className = cls;
  return e;
}

function row(cells) {
  const tr = document.createElement("tr");
  for (const c of cells) tr.appendChild(c instanceof Node ? c : el("td", c));
  return tr;
}

function badge(text, cls) {
  const td = el("td");
  td.appendChild(el("span", text, "badge " + String(cls || "").replace(/[^a-z-]/g, "")));
  return td;
}

function hms(t) {
  if (!t) return "";
  const d = new Date(t * 1000);
  return d.toLocaleTimeString([], { hour12: false }) + "." + String(d.getMilliseconds()).padStart(3, "0");
}

function fmt(v, nd) {
  return (typeof v === "number" && isFinite(v)) ? v.toFixed(nd) : "–";
}

// ---------------------------------------------------------------- cameras
// A frame's JPEG comes base64 in its section and is shown as a data: URL: in chromium that costs half
// the CPU of a binary message shown through a blob: URL or createImageBitmap (measured, README). The
// detections are drawn on a canvas over it.
function showCamera(c) {
  const img = $("cam-" + c.camera);
  if (!img) return;
  img.onload = () => { img.dataset.seq = String(c.seq); drawBoxes(c); };
  img.src = "data:image/jpeg;base64," + c.jpeg;
  $("cap-" + c.camera).textContent =
    `${c.camera}: frame ${c.seq}, sim ${fmt(c.stamp_s, 2)} s, ${fmt(c.rate_hz, 1)} Hz, ${c.detections} detection(s)`;
}

function drawBoxes(c) {
  const cv = $("boxes-" + c.camera);
  if (!cv) return;
  const boxes = Array.isArray(c.boxes) ? c.boxes : [];
  if (!boxes.length && cv.dataset.drawn !== "1") return;  // nothing on it, nothing to draw: leave it be
  if (cv.width !== c.w || cv.height !== c.h) { cv.width = c.w; cv.height = c.h; }
  const g = cv.getContext("2d");
  g.clearRect(0, 0, cv.width, cv.height);
  cv.dataset.drawn = boxes.length ? "1" : "0";
  g.strokeStyle = g.fillStyle = "rgb(40, 220, 40)";
  g.lineWidth = 1;
  g.font = "9px sans-serif";
  for (const b of boxes) {
    const [x, y, w, h, label] = b;
    g.strokeRect(x + 0.5, y + 0.5, w, h);
    g.fillText(String(label), x, Math.max(8, y - 3));  // canvas text: never markup
  }
}

// ---------------------------------------------------------------- collection radar
function showCollection(v) {
  const cv = $("radar"), g = cv.getContext("2d");
  const W = cv.width, H = cv.height, cx = W / 2, cy = H / 2, R = Math.min(W, H) / 2 - 8;
  g.clearRect(0, 0, W, H);
  const h = v.histogram;
  let filled = 0;
  if (Array.isArray(h) && h.length) {
    const nv = h.length, ns = h[0].length, per = Math.max(1, v.per_bin || 1);
    for (let i = 0; i < nv; i++) {
      const r0 = R * i / nv, r1 = R * (i + 1) / nv;
      for (let j = 0; j < ns; j++) {
        const c = Math.min(h[i][j], per) / per;
        if (c > 0) filled++;
        const a0 = -Math.PI / 2 + 2 * Math.PI * (j - 0.5) / ns, a1 = a0 + 2 * Math.PI / ns;
        g.beginPath();
        g.arc(cx, cy, r1, a0, a1);
        g.arc(cx, cy, r0, a1, a0, true);
        g.closePath();
        g.fillStyle = c > 0 ? `rgba(46, 125, 50, ${0.25 + 0.75 * c})` : "#f1f3f5";
        g.fill();
        g.strokeStyle = "#fff";
        g.stroke();
      }
    }
    g.fillStyle = "#333";
    g.font = "10px sans-serif";
    (v.elevations_deg || []).forEach((e, i) => g.fillText(`${Math.round(e)}°`, cx + 2, cy - R * (i + 0.6) / nv));
  }
  cv.dataset.filled = String(filled);
  const rate = (typeof v.images_per_s === "number") ? `, ${v.images_per_s.toFixed(1)} images/s` : "";
  const objs = v.objects ? `, object ${Math.min(v.objects_done + 1, v.objects)}/${v.objects}` : "";
  $("collection-text").textContent =
    `${v.label || "collection"}: ${v.kept} kept / ${v.frames} seen frames, coverage ${(100 * (v.coverage || 0)).toFixed(0)} %` +
    `${rate}${objs}${v.stopped ? " (" + v.stopped + ")" : ""}`;
  const box = $("collection-labels");
  box.replaceChildren();
  for (const [label, c] of Object.entries(v.labels || {})) {
    box.appendChild(el("div", `${label}: ${c.kept} kept, ${(100 * c.coverage).toFixed(0)} %`));
  }
}

// ---------------------------------------------------------------- plan, steps, fixing
function showPlan() {
  const p = state.plan, s = state.steps, f = state.fixing;
  if (p) {
    $("plan-product").textContent = p.product;
    $("plan-stamp").textContent = hms(p.received_s);
    $("plan-count").textContent = `(#${p.count}, planned in ${fmt(p.timing_s.total, 2)} s)`;
    $("plan-fitness").textContent =
      `${p.feasible ? "feasible" : "INFEASIBLE"}; A ${fmt(p.fitness.A, 1)}, C ${fmt(p.fitness.C, 1)}, max CSTD ${p.max_cstd}`;
    showPareto(p.pareto || []);
  }
  const byPart = {};
  if (s) for (const st of s.steps) byPart[st.part] = st;
  const jig = {};
  if (f) for (const st of f.steps) jig[st.added_part || st.fixed_part] = `${st.fixed_part} ${st.posture}`;
  $("steps-phase").textContent = s ? `run: ${s.product}, ${s.phase}, plan ${s.plan}; ` +
    `${s.counts.ok} ok, ${s.counts.failed} failed, ${s.counts.running} running, ${s.counts.pending} pending` : "";
  const body = $("plan-steps").tBodies[0];
  body.replaceChildren();
  const seq = (s && s.steps.length) ? s.steps.map((st) => ({ part: st.part, direction: st.direction, cstd: null }))
    : (p ? p.steps : []);
  if (p && s && p.product === s.product) {
    const cstd = {};
    for (const ps of p.steps) cstd[ps.part] = ps.cstd;
    for (const q of seq) if (q.cstd === null) q.cstd = cstd[q.part] ?? null;
  }
  seq.forEach((ps, i) => {
    const st = byPart[ps.part];
    const how = st && st.method ? st.method + (st.shortcuts && st.shortcuts.length ? ` (${st.shortcuts.join(", ")})` : "") : "";
    const err = st && st.position_error_mm !== null && st.position_error_mm !== undefined
      ? `${fmt(st.position_error_mm, 2)} mm, ${fmt(st.angle_error_deg, 2)}°` : "";
    body.appendChild(row([String(i + 1), ps.part, ps.direction || "", ps.cstd ?? "", jig[ps.part] || "",
      badge(st ? st.state : "pending", st ? st.state : "pending"), how, err]));
  });
}

function showPareto(front) {
  const cv = $("pareto"), g = cv.getContext("2d"), W = cv.width, H = cv.height, m = 30;
  g.clearRect(0, 0, W, H);
  const pts = front.filter((q) => typeof q.A === "number" && typeof q.C === "number");
  g.strokeStyle = "#999";
  g.strokeRect(m, 6, W - m - 6, H - m - 6);
  g.fillStyle = "#333";
  g.font = "10px sans-serif";
  g.fillText("A", W / 2, H - 6);
  g.fillText("C", 4, H / 2);
  if (!pts.length) return;
  const ax = pts.map((q) => q.A), cy = pts.map((q) => q.C);
  const [a0, a1] = [Math.min(...ax), Math.max(...ax)], [c0, c1] = [Math.min(...cy), Math.max(...cy)];
  const X = (a) => m + 6 + (W - m - 18) * (a1 > a0 ? (a - a0) / (a1 - a0) : 0.5);
  const Y = (c) => H - m - 6 - (H - m - 18) * (c1 > c0 ? (c - c0) / (c1 - c0) : 0.5);
  g.fillText(fmt(a0, 1), m, H - m + 12);
  g.fillText(fmt(a1, 1), W - 30, H - m + 12);
  g.fillText(fmt(c1, 1), 2, 14);
  for (const q of pts) {
    g.beginPath();
    g.arc(X(q.A), Y(q.C), 4, 0, 2 * Math.PI);
    g.strokeStyle = q.feasible ? "#1565c0" : "#c62828";
    if (q.chosen) { g.fillStyle = "#1565c0"; g.fill(); }
    g.stroke();
  }
}

// ---------------------------------------------------------------- nodes
function showNodes(v) {
  const body = $("nodes").tBodies[0];
  body.replaceChildren();
  for (const n of v.nodes) {
    const diag = el("td");
    if (n.level) diag.appendChild(el("span", n.level, "badge " + n.level));
    diag.appendChild(el("span", " " + (n.message || "")));
    body.appendChild(row([n.name, badge(n.state, n.state.replace(" ", "-")), diag, String(n.faults),
      n.recoveries.length ? n.recoveries.map((r) => r.toFixed(1) + " s").join(", ") : ""]));
  }
  const box = $("statuses");
  box.replaceChildren();
  for (const s of v.statuses) {
    const d = el("div");
    d.appendChild(el("span", s.level, "badge " + s.level));
    d.appendChild(el("span", ` ${s.name}: ${s.message}`));
    box.appendChild(d);
  }
}

// ---------------------------------------------------------------- controls
function showControl(c) {
  const sel = $("product");
  const have = Array.from(sel.options).map((o) => o.value).join("\n");
  if (have !== c.products.join("\n")) {
    sel.replaceChildren();
    for (const p of c.products) { const o = el("option", p); o.value = p; sel.appendChild(o); }
  }
  $("replan").title = c.busy ? c.busy : "ask the sequence planner to replan";
  $("swap").title = c.busy ? c.busy : "swap in the selected product, then replan";
  if (c.in_flight) setMsg(`${c.in_flight} …`, false);
}

function setMsg(text, refused) {
  const m = $("control-msg");
  m.textContent = text;
  m.className = refused ? "refused" : "";
}

function send(op, extra) {
  if (!ws || ws.readyState !== WebSocket.OPEN) { setMsg("refused: not connected to the dashboard", true); return; }
  ws.send(JSON.stringify(Object.assign({ op, id: nextId++ }, extra || {})));
}

// ---------------------------------------------------------------- wiring
function apply(sections) {
  for (const [k, v] of Object.entries(sections)) {
    if (k.startsWith("camera/")) showCamera(v);
    else if (k === "collection") showCollection(v);
    else if (k === "plan") { state.plan = v; showPlan(); }
    else if (k === "steps") { state.steps = v; showPlan(); }
    else if (k === "fixing") { state.fixing = v; showPlan(); }
    else if (k === "nodes") showNodes(v);
    else if (k === "control") { state.control = v; showControl(v); }
  }
}

function connect() {
  const url = (location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws" +
    (token ? "?token=" + encodeURIComponent(token) : "");
  ws = new WebSocket(url);
  ws.onopen = () => { $("conn").textContent = "live"; $("conn").className = "badge ok"; };
  ws.onclose = () => {
    $("conn").textContent = "disconnected: retrying"; $("conn").className = "badge error";
    setTimeout(connect, 1000);
  };
  ws.onmessage = (ev) => {
    let m;
    try { m = JSON.parse(ev.data); } catch (e) { return; }
    if (m.type === "update") apply(m.sections);
    else if (m.type === "control") setMsg(m.message, !m.ok);
  };
}

document.addEventListener("DOMContentLoaded", () => {
  $("replan").addEventListener("click", () => { setMsg("replan: asking the planner …", false); send("replan"); });
  $("swap").addEventListener("click", () => {
    setMsg(`swap to ${$("product").value}: asking …`, false);
    send("product", { product: $("product").value });
  });
  setInterval(() => { $("clock").textContent = hms(Date.now() / 1000).slice(0, 8); }, 1000);  // hh:mm:ss
  connect();
});
