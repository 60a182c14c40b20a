// carf review: the page. Plain JavaScript, no library (it works offline); every mark is POSTed at once and
// the server answers with the episode and the queue as they are on disk, which the page then draws.
"use strict";

const S = {
  state: null,      // /api/state: queue, counts, agreement, author, colours
  ep: null,         // /api/episode: the open episode
  cursor: 0,        // the step under the cursor
  sel: null,        // [start, end) selected steps, or null
  drag: null,       // the step a drag started at
  busy: false,
};
const $ = (id) => document.getElementById(id);
const PAD = { left: 64, right: 16 };
const LANES = [  // y, height of each band of the timeline (CSS pixels)
  ["g", 8, 178], ["gripper", 200, 44], ["scorer", 262, 22], ["person", 292, 22],
];
const lane = (name) => LANES.find((l) => l[0] === name);

function color(cls) { return (S.state && S.state.colors[cls]) || "#777"; }
function fmt(x, d = 3) { return x === null || x === undefined ? "–" : Number(x).toFixed(d); }
function esc(s) { return String(s ?? "").replace(/[&<>"]/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;" }[c])); }

function say(text, kind = "ok") {
  const el = $("status");
  el.textContent = text;
  el.className = "status " + kind;
}

async function api(path, body) {
  const opts = body === undefined ? {} : {
    method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) };
  const r = await fetch(path, opts);
  const out = await r.json();
  if (!r.ok) throw new Error(out.error || r.statusText);
  return out;
}

// ---- the timeline: step <-> x -------------------------------------------------------------------
const canvas = $("timeline");
function width() { return canvas.clientWidth; }
function stepX(step) {
  const n = S.ep ? S.ep.num_steps : 1;
  return PAD.left + (step / n) * (width() - PAD.left - PAD.right);
}
function xStep(x) {
  const n = S.ep.num_steps;
  const s = Math.floor(((x - PAD.left) / (width() - PAD.left - PAD.right)) * n);
  return Math.max(0, Math.min(n - 1, s));
}

function drawTimeline() {
  const dpr = window.devicePixelRatio || 1;
  const w = canvas.clientWidth, h = canvas.clientHeight;
  canvas.width = w * dpr; canvas.height = h * dpr;
  const c = canvas.getContext("2d");
  c.setTransform(dpr, 0, 0, dpr, 0, 0);
  c.clearRect(0, 0, w, h);
  const ep = S.ep;
  if (!ep) return;
  const n = ep.num_steps, x0 = stepX(0), x1 = stepX(n), sw = (x1 - x0) / n;
  c.font = "11px system-ui, sans-serif";
  c.textBaseline = "middle";

  // g against tau1 / tau2
  const [, gy, gh] = lane("g");
  const vals = ep.g.concat([ep.tau1, ep.tau2]);
  let lo = Math.min(...vals), hi = Math.max(...vals);
  const padg = (hi - lo) * 0.08 || 0.05; lo -= padg; hi += padg;
  const yOf = (v) => gy + gh - ((v - lo) / (hi - lo)) * gh;
  c.fillStyle = "#1e2126"; c.fillRect(x0, gy, x1 - x0, gh);
  c.fillStyle = "#9aa0aa"; c.textAlign = "right";
  c.fillText("g", 14, gy + 10);
  for (const v of [hi - padg, 0, lo + padg]) { c.fillText(fmt(v, 2), x0 - 6, yOf(v)); }
  c.setLineDash([6, 4]); c.lineWidth = 1.2;
  for (const [v, cls, name] of [[ep.tau1, "progressive", "τ1"], [ep.tau2, "failure_critical", "τ2"]]) {
    c.strokeStyle = color(cls); c.beginPath(); c.moveTo(x0, yOf(v)); c.lineTo(x1, yOf(v)); c.stroke();
    c.fillStyle = color(cls); c.textAlign = "left"; c.fillText(`${name} ${fmt(v, 3)}`, x1 - 70, yOf(v) - 8);
  }
  c.setLineDash([]);
  c.lineWidth = 2;
  for (let i = 0; i + 1 < ep.g.length; i++) {
    const xa = stepX(ep.chunk_step[i]) + sw / 2, xb = stepX(ep.chunk_step[i + 1]) + sw / 2;
    c.strokeStyle = color(ep.scorer[i]);
    c.beginPath(); c.moveTo(xa, yOf(ep.g[i])); c.lineTo(xb, yOf(ep.g[i + 1])); c.stroke();
  }

  // gripper, 0 open .. 1 closed
  const [, ry, rh] = lane("gripper");
  c.fillStyle = "#1e2126"; c.fillRect(x0, ry, x1 - x0, rh);
  c.fillStyle = "#9aa0aa"; c.textAlign = "right"; c.fillText("gripper", x0 - 6, ry + rh / 2);
  if (ep.gripper) {
    c.strokeStyle = color("gripper"); c.lineWidth = 1.5; c.beginPath();
    ep.gripper.forEach((v, i) => {
      if (v === null) return;
      const x = stepX(i) + sw / 2, y = ry + rh - 3 - v * (rh - 6);
      i === 0 ? c.moveTo(x, y) : c.lineTo(x, y);
    });
    c.stroke();
  } else { c.textAlign = "left"; c.fillText("(no gripper signal)", x0 + 6, ry + rh / 2); }

  // class lanes: the scorer's, the person's
  const [, sy, sh] = lane("scorer"), [, py, ph] = lane("person");
  c.textAlign = "right"; c.fillStyle = "#9aa0aa";
  c.fillText("scorer", x0 - 6, sy + sh / 2); c.fillText("person", x0 - 6, py + ph / 2);
  ep.scorer.forEach((cls, i) => { c.fillStyle = color(cls); c.fillRect(stepX(ep.chunk_step[i]), sy, sw + 0.5, sh); });
  c.fillStyle = "#1e2126"; c.fillRect(x0, py, x1 - x0, ph);
  ep.person.forEach((cls, i) => {
    if (cls === null) return;
    c.fillStyle = color(cls); c.fillRect(stepX(ep.chunk_step[i]), py, sw + 0.5, ph);
  });
  if (!ep.annotations.length && ep.status !== "accepted") {
    c.fillStyle = "#6b717c"; c.textAlign = "left";
    c.fillText("no marks yet: drag over the timeline, then 1 2 3", x0 + 6, py + ph / 2);
  }
  if (ep.status === "accepted") {
    c.fillStyle = "rgba(127, 209, 139, 0.9)"; c.textAlign = "left";
    c.fillText("accepted as the scorer left it", x0 + 6, py + ph / 2);
  }

  // subtask boundaries, the recorded failure
  const top = gy, bottom = py + ph;
  c.setLineDash([3, 3]); c.strokeStyle = color("gripper"); c.lineWidth = 1;
  for (const s of ep.subtask_starts) {
    if (s === 0) continue;
    c.beginPath(); c.moveTo(stepX(s), top); c.lineTo(stepX(s), bottom); c.stroke();
  }
  c.setLineDash([]);
  if (ep.failure_step !== null && ep.failure_step !== undefined) {
    const x = stepX(ep.failure_step) + sw / 2;
    c.strokeStyle = color("failure"); c.lineWidth = 2;
    c.beginPath(); c.moveTo(x, top); c.lineTo(x, bottom); c.stroke();
    c.fillStyle = color("failure"); c.textAlign = "left"; c.fillText(`failure ${ep.failure_step}`, x + 4, gy + 10);
  }

  // the selection and the cursor
  if (S.sel) {
    const [a, b] = S.sel;
    c.fillStyle = "rgba(74, 163, 255, 0.22)"; c.fillRect(stepX(a), top, stepX(b) - stepX(a), bottom - top);
    c.strokeStyle = "#4aa3ff"; c.lineWidth = 1; c.strokeRect(stepX(a), top, stepX(b) - stepX(a), bottom - top);
  }
  const cx = stepX(S.cursor) + sw / 2;
  c.strokeStyle = "#ffffff"; c.lineWidth = 1.5;
  c.beginPath(); c.moveTo(cx, top - 4); c.lineTo(cx, bottom + 4); c.stroke();

  // step axis
  c.fillStyle = "#9aa0aa"; c.textAlign = "center";
  const every = Math.max(1, Math.pow(10, Math.floor(Math.log10(n / 4))));
  const tick = n / every > 12 ? every * 5 : n / every > 6 ? every * 2 : every;
  for (let s = 0; s <= n; s += tick) { c.fillText(String(s), stepX(s), h - 8); }
  c.textAlign = "right"; c.fillText("step", x0 - 6, h - 8);
}

// ---- the end-effector path (top view) ----------------------------------------------------------
function drawPath() {
  const cv = $("path"), c = cv.getContext("2d"), ep = S.ep;
  c.clearRect(0, 0, cv.width, cv.height);
  if (!ep || !ep.ee) {
    $("path-box").style.display = "none";
    return;
  }
  $("path-box").style.display = "";
  const pts = ep.ee.map((p, i) => [p, i]).filter(([p]) => p !== null);
  const xs = pts.map(([p]) => p[0]), ys = pts.map(([p]) => p[1]);
  const lo = [Math.min(...xs), Math.min(...ys)], hi = [Math.max(...xs), Math.max(...ys)];
  const span = Math.max(hi[0] - lo[0], hi[1] - lo[1]) || 1, m = 14;
  const X = (p) => m + ((p[0] - lo[0]) / span) * (cv.width - 2 * m);
  const Y = (p) => cv.height - m - ((p[1] - lo[1]) / span) * (cv.height - 2 * m);
  const clsAt = stepClass();
  c.lineWidth = 2.5;
  for (let k = 0; k + 1 < pts.length; k++) {
    const [p, i] = pts[k], [q] = pts[k + 1];
    c.strokeStyle = color(clsAt(i)); c.beginPath(); c.moveTo(X(p), Y(p)); c.lineTo(X(q), Y(q)); c.stroke();
  }
  if (ep.failure_step !== null && ep.ee[ep.failure_step]) {
    const f = ep.ee[ep.failure_step];
    c.strokeStyle = color("failure"); c.lineWidth = 2; c.beginPath(); c.arc(X(f), Y(f), 7, 0, 2 * Math.PI); c.stroke();
  }
  const cur = ep.ee[S.cursor];
  if (cur) { c.fillStyle = "#fff"; c.beginPath(); c.arc(X(cur), Y(cur), 5, 0, 2 * Math.PI); c.fill(); }
}

// the class of each step: the person's where they marked it, else the scorer's (chunks start at steps)
function stepClass() {
  const ep = S.ep;
  return (step) => {
    let i = 0, lo = 0, hi = ep.chunk_step.length - 1;
    while (lo <= hi) { const mid = (lo + hi) >> 1; if (ep.chunk_step[mid] <= step) { i = mid; lo = mid + 1; } else hi = mid - 1; }
    return ep.person[i] || ep.scorer[i];
  };
}
function chunkAt(step) {
  const ep = S.ep;
  let i = -1;
  for (let k = 0; k < ep.chunk_step.length && ep.chunk_step[k] <= step; k++) i = k;
  return i;
}

// ---- cameras -----------------------------------------------------------------------------------
function frameStep(steps, step) {  // the last frame at or before the step (else the first)
  let best = steps[0];
  for (const s of steps) { if (s <= step) best = s; else break; }
  return best;
}
function frameURL(cam, step) {
  return `/api/frame?camera=${encodeURIComponent(cam)}&episode=${encodeURIComponent(S.ep.episode_id)}&step=${step}`;
}
function buildCameras() {
  const box = $("cameras");
  box.innerHTML = "";
  const cams = Object.keys(S.ep.frames);
  if (!cams.length) { box.innerHTML = '<div class="muted">(no camera frames)</div>'; return; }
  for (const cam of cams) {
    const fig = document.createElement("figure");
    fig.innerHTML = `<img data-camera="${esc(cam)}" alt="${esc(cam)}"><figcaption>${esc(cam)} · <span></span></figcaption>`;
    box.appendChild(fig);
    for (const s of S.ep.frames[cam]) { new Image().src = frameURL(cam, s); }  // fetched once, then cached
  }
}
function drawCameras() {
  for (const img of document.querySelectorAll("#cameras img")) {
    const cam = img.dataset.camera, s = frameStep(S.ep.frames[cam], S.cursor);
    const url = frameURL(cam, s);
    if (img.getAttribute("src") !== url) img.setAttribute("src", url);
    img.nextElementSibling.querySelector("span").textContent = `frame of step ${s}`;
  }
}

// ---- panels ------------------------------------------------------------------------------------
function drawInfo() {
  const ep = S.ep, i = chunkAt(S.cursor);
  const row = (k, v) => `<tr><td>${k}</td><td>${v}</td></tr>`;
  const sw = (cls) => cls ? `<span class="swatch" style="background:${color(cls)}"></span>${esc(cls)}` : "–";
  $("info").innerHTML = `<table>
    ${row("episode", `<b>${esc(ep.episode_id)}</b> <span class="badge ${ep.status}">${ep.status}</span>`)}
    ${row("task", esc(ep.task ?? "–"))}
    ${row("steps", `${ep.num_steps} (chunks of H = ${ep.horizon})`)}
    ${row("failure", ep.failure_step === null ? "not recorded" : `step ${ep.failure_step}${ep.failure_mode ? " · " + esc(ep.failure_mode) : ""}`)}
    ${row("cursor", `step <b id="cursor-step">${S.cursor}</b>`)}
    ${row("g", i >= 0 ? fmt(ep.g[i], 4) : "–")}
    ${row("scorer", i >= 0 ? sw(ep.scorer[i]) : "–")}
    ${row("person", i >= 0 ? sw(ep.person[i]) : "–")}
    ${row("selection", S.sel ? `<b id="selection">${S.sel[0]}:${S.sel[1]}</b> (steps ${S.sel[0]}..${S.sel[1] - 1})` : '<span class="muted">none: drag over the timeline</span>')}
    ${row("thresholds", `τ1 ${fmt(ep.tau1)}, τ2 ${fmt(ep.tau2)}`)}
  </table>`;
}

function drawAnnotations() {
  const body = document.querySelector("#annotations tbody");
  body.innerHTML = S.ep.annotations.length ? "" : '<tr><td colspan="7" class="muted">no marks of a person in this episode yet</td></tr>';
  for (const a of S.ep.annotations.slice().reverse()) {
    const tr = document.createElement("tr");
    tr.innerHTML = `<td>${a.id}</td><td>${a.start}:${a.end}</td><td><span class="swatch" style="background:${color(a.class)}"></span>${esc(a.class)}</td>
      <td>${esc(a.author)}</td><td>${esc(a.time.replace("T", " ").slice(0, 19))}</td><td>${esc(a.note ?? "")}</td><td><button data-remove="${a.id}">remove</button></td>`;
    body.appendChild(tr);
  }
}

function drawHeader() {
  const st = S.state, c = st.counts, a = st.agreement;
  $("dataset").textContent = st.dataset.split("/").filter(Boolean).slice(-2).join("/");
  $("dataset").title = st.dataset;
  $("counts").innerHTML = `<b>${c.reviewed}</b> of ${c.failed} failed episodes reviewed (${c.corrected} corrected, ${c.accepted} accepted as is)`;
  $("kappa").innerHTML = a.chunks
    ? `person vs scorer: Cohen's κ <b id="kappa-value">${fmt(a.kappa, 2)}</b>${a.kappa === null ? " (both use one class only)" : ""}, agreement ${fmt(a.agreement, 2)} over ${a.chunks} chunks in ${a.episodes} episode(s)`
    : '<span class="muted">person vs scorer: no annotated chunks yet</span>';
  $("author").textContent = `marking as ${st.author}` + (st.score_stale ? " · the next carf score applies the marks" : "");
  const q = $("queue");
  q.innerHTML = "";
  for (const e of st.queue) {
    const li = document.createElement("li");
    li.dataset.episode = e.episode_id;
    if (S.ep && e.episode_id === S.ep.episode_id) li.className = "current";
    li.innerHTML = `<div class="line"><span class="eid">${esc(e.episode_id)}</span><span class="badge ${e.status}">${e.status}</span></div>
      <div class="why" title="priority ${e.priority}: chunks whose g is near τ1 or τ2 + chunks whose class contradicts the recorded failure step">${e.near} chunks near τ1/τ2 · ${e.against} against the failure</div>`;
    q.appendChild(li);
  }
}

function drawAll() {
  drawHeader();
  if (!S.ep) return;
  drawTimeline(); drawPath(); drawCameras(); drawInfo(); drawAnnotations();
}

// ---- actions -----------------------------------------------------------------------------------
async function openEpisode(episodeId) {
  const ep = await api(`/api/episode?id=${encodeURIComponent(episodeId)}`);
  S.ep = ep; S.sel = null;
  S.cursor = ep.failure_step !== null && ep.failure_step < ep.num_steps ? ep.failure_step : 0;
  buildCameras();
  drawAll();
  history.replaceState(null, "", `#${encodeURIComponent(episodeId)}`);
}

async function write(path, body, done) {
  if (S.busy) return;
  S.busy = true;
  try {
    const out = await api(path, body);
    S.ep = out.episode; S.state = out.state;
    drawAll();
    say(done);
  } catch (e) {
    say(e.message, "error");  // the server's one line; nothing was written
  } finally { S.busy = false; }
}

function mark(cls) {
  if (!S.sel) { say("select steps first: drag over the timeline, or [ and ] at the cursor", "error"); return; }
  const [start, end] = S.sel, note = $("note").value.trim();
  write("/api/annotate", { episode: S.ep.episode_id, start, end, class: cls, note: note || null },
    `saved: steps ${start}:${end} of ${S.ep.episode_id} are ${cls}`).then(() => { $("note").value = ""; });
}

function removeAt(step) {
  const hit = S.ep.annotations.filter((a) => a.start <= step && step < a.end).sort((a, b) => b.id - a.id)[0];
  if (!hit) { say(`no mark of a person covers step ${step}`, "error"); return; }
  write("/api/remove", { id: hit.id }, `removed #${hit.id} (${hit.start}:${hit.end} ${hit.class})`);
}

function neighbour(delta) {
  const ids = S.state.queue.map((e) => e.episode_id), cur = ids.indexOf(S.ep.episode_id);
  if (delta > 0) {  // the next one no one has looked at, else the next in the queue
    const open = S.state.queue.find((e) => e.status === "open" && e.episode_id !== S.ep.episode_id);
    return open ? open.episode_id : ids[(cur + 1) % ids.length];
  }
  return ids[(cur - 1 + ids.length) % ids.length];
}

function moveCursor(step) {
  S.cursor = Math.max(0, Math.min(S.ep.num_steps - 1, step));
  drawTimeline(); drawPath(); drawCameras(); drawInfo();
}

function key(k, shift) {
  if (!S.ep) return false;
  const n = S.ep.num_steps;
  switch (k) {
    case "ArrowRight": moveCursor(S.cursor + (shift ? 10 : 1)); break;
    case "ArrowLeft": moveCursor(S.cursor - (shift ? 10 : 1)); break;
    case "Home": moveCursor(0); break;
    case "End": moveCursor(n - 1); break;
    case "[": case "s": S.sel = [S.cursor, S.sel && S.sel[1] > S.cursor ? S.sel[1] : S.cursor + 1]; drawAll(); break;
    case "]": case "e": S.sel = [S.sel && S.sel[0] <= S.cursor ? S.sel[0] : S.cursor, S.cursor + 1]; drawAll(); break;
    case "1": case "p": mark("progressive"); break;
    case "2": case "f": mark("failure_critical"); break;
    case "3": case "i": mark("indeterminate"); break;
    case "a": write("/api/accept", { episode: S.ep.episode_id }, `accepted ${S.ep.episode_id} as the scorer left it (n: the next open episode)`); break;
    case "u": write("/api/reopen", { episode: S.ep.episode_id }, `reopened ${S.ep.episode_id}`); break;
    case "n": openEpisode(neighbour(1)).catch((e) => say(e.message, "error")); break;
    case "b": openEpisode(neighbour(-1)).catch((e) => say(e.message, "error")); break;
    case "x": case "Delete": removeAt(S.cursor); break;
    case "Escape": S.sel = null; drawAll(); break;
    default: return false;
  }
  return true;
}

document.addEventListener("keydown", (ev) => {
  if (ev.target.tagName === "INPUT" || ev.ctrlKey || ev.metaKey || ev.altKey) return;
  const k = ev.key.length === 1 ? ev.key.toLowerCase() : ev.key;
  if (key(k, ev.shiftKey)) ev.preventDefault();
});
$("actions").addEventListener("click", (ev) => {
  const b = ev.target.closest("button[data-key]");
  if (b) key(b.dataset.key, false);
});
$("annotations").addEventListener("click", (ev) => {
  const b = ev.target.closest("button[data-remove]");
  if (b) {
    const a = S.ep.annotations.find((x) => x.id === Number(b.dataset.remove));
    write("/api/remove", { id: a.id }, `removed #${a.id} (${a.start}:${a.end} ${a.class})`);
  }
});
$("queue").addEventListener("click", (ev) => {
  const li = ev.target.closest("li[data-episode]");
  if (li) openEpisode(li.dataset.episode).catch((e) => say(e.message, "error"));
});
canvas.addEventListener("mousedown", (ev) => {
  if (!S.ep) return;
  const s = xStep(ev.offsetX);
  S.drag = s; S.sel = null;
  canvas.focus();
  moveCursor(s);
});
canvas.addEventListener("mousemove", (ev) => {
  if (S.drag === null || !S.ep) return;
  const s = xStep(ev.offsetX);
  S.sel = s === S.drag ? null : [Math.min(S.drag, s), Math.max(S.drag, s) + 1];
  moveCursor(s);
});
window.addEventListener("mouseup", () => { S.drag = null; });
window.addEventListener("resize", () => { if (S.ep) drawTimeline(); });

// for tests and benchmarks: where a step is on screen, and when the first episode was drawn
window.carfReview = {
  stepX: (step) => canvas.getBoundingClientRect().left + stepX(step) + 1,
  laneY: (name) => { const l = lane(name); return canvas.getBoundingClientRect().top + l[1] + l[2] / 2; },
  get cursor() { return S.cursor; },
  get selection() { return S.sel; },
  get episode() { return S.ep && S.ep.episode_id; },
};

(async function start() {
  try {
    S.state = await api("/api/state");
    for (const cls of S.state.classes) document.documentElement.style.setProperty(`--${cls}`, color(cls));
    const want = decodeURIComponent(location.hash.slice(1));
    const first = S.state.queue.find((e) => e.episode_id === want) || S.state.queue[0];
    await openEpisode(first.episode_id);
    say(`${S.state.queue.length} failed episodes; the queue puts the ones no one has looked at first`);
    window.carfFirstPaint = performance.now();
    document.body.dataset.ready = "1";
  } catch (e) { say(e.message, "error"); }
})();
