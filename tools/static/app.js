// remmerg viewer page: renders the state the server pushes (Server-Sent Events).
// The first state is embedded in the page, so it shows at once (and headless
// screenshots see it); later states arrive on /events.
"use strict";

const $ = (id) => document.getElementById(id);
const esc = (s) => String(s ?? "").replace(/[&<>"']/g,
  (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" }[c]));
const num = (v, d = 2) => (typeof v === "number" && isFinite(v) ? v.toFixed(d) : "?");
const deg = (r) => (typeof r === "number" ? (r * 180 / Math.PI).toFixed(1) + "°" : "?");
const tf = (o) => `(${num(o.x)}, ${num(o.y)}, ${deg(o.yaw)})`;
let colours = {};

function ago(t) {
  if (!t) return "";
  const s = Math.max(0, Date.now() / 1000 - t);
  if (s < 60) return `${s.toFixed(0)} s ago`;
  if (s < 3600) return `${(s / 60).toFixed(0)} min ago`;
  return `${(s / 3600).toFixed(1)} h ago`;
}

function dotTag(id, extra = "") {
  return `<span class="tag ${extra}"><i style="background:${colours[id] || "#888"}"></i>${esc(id)}</span>`;
}

function markerSvg(w, h, markers, k, thumb) {
  if (!markers || !markers.length) return "";
  // sizes in screen pixels, whatever the picture's zoom k (image px -> screen px)
  const s = (thumb ? 11 : 14) / k;
  const fs = (13 / k).toFixed(2);
  const arrows = markers.map((m) =>
    `<g transform="translate(${m.x.toFixed(1)} ${m.y.toFixed(1)})">` +
    `<path transform="rotate(${m.heading.toFixed(1)}) scale(${(s / 10).toFixed(3)})" d="M10 0 L-7 -7 L-3 0 L-7 7 Z" ` +
    `fill="${m.colour}" stroke="#fff" stroke-width="1.6"/>` +
    (thumb ? "" : `<text x="${(s * 0.9).toFixed(1)}" y="${(-s * 0.6).toFixed(1)}" font-size="${fs}" ` +
      `stroke-width="${(3 / k).toFixed(2)}" class="lbl" fill="${m.colour}">${esc(m.robot)}</text>`) +
    `<title>${esc(m.robot)}</title></g>`).join("");
  return `<svg viewBox="0 0 ${w} ${h}" preserveAspectRatio="none" aria-hidden="true">${arrows}</svg>`;
}

function figure(img, w, h, markers, opts = {}) {
  if (!img) return `<div class="wrapfig"><p class="empty">no map data yet</p></div>`;
  // small maps are enlarged (cells stay crisp: image-rendering pixelated) to fill the card
  const box = opts.thumb ? [190, 184] : [opts.maxw || 780, 760];
  const k = Math.max(opts.thumb ? 0 : 1, Math.min(box[0] / w, box[1] / h, 8));
  const style = `style="width:${opts.thumb ? "" : "min(100%, "}${(w * k).toFixed(0)}px${opts.thumb ? "" : ")"}"`;
  return `<div class="wrapfig"><div class="figure" ${style}>` +
    `<img src="/img/${esc(img)}" width="${w}" height="${h}" alt="map">` +
    markerSvg(w, h, markers, k, !!opts.thumb) + `</div></div>`;
}

function renderHeader(st) {
  $("fleet").textContent = `fleet ${st.fleet}`;
  const t = st.tree;
  const info = $("treeinfo");
  if (!t) {
    info.textContent = "waiting for the merger's tree…";
  } else {
    info.innerHTML = `tree <b id="tree-version" data-version="${esc(t.version)}">v${esc(t.version)}</b>` +
      ` · epoch <b>${esc(t.epoch)}</b> · merger <span class="mono">${esc(t.merger_id)}</span>` +
      ` · ${esc(t.n_hypotheses)} hypotheses · ${esc(st.n_rejected)} rejected` +
      (t.largest != null ? ` · largest ${esc(t.largest)} maps` : "") +
      (t.attempts != null ? ` · ${esc(t.attempts)} attempts` : "");
  }
  const bad = $("malformed");
  bad.classList.toggle("hidden", !st.n_malformed);
  bad.textContent = `${st.n_malformed} malformed`;
  bad.dataset.count = st.n_malformed;
  bad.title = st.last_malformed || "";
  const miss = $("missing-note");
  miss.classList.toggle("hidden", !st.missing.length);
  miss.textContent = st.missing.length ? `waiting for ${st.missing.length} local map(s): ${st.missing.join(", ")}` : "";
}

let lastImages = {};  // root id -> picture name shown last: a changed root pulses once

function renderRoots(st) {
  $("roots-count").textContent = st.roots.length ? `(${st.roots.length} root${st.roots.length > 1 ? "s" : ""})` : "";
  if (!st.roots.length) { $("roots").innerHTML = `<p class="empty">${st.tree ? "The tree has no roots." : "No tree yet."}</p>`; return; }
  $("roots").innerHTML = st.roots.map((r) => {
    const members = r.maps.map((m) => dotTag(m, r.missing.includes(m) ? "missing" : "")).join("");
    const size = r.cells ? `${r.cells[1]}×${r.cells[0]} cells · ${num(r.resolution, 3)} m/cell` : "";
    const note = r.error ? `<div class="note">render failed: ${esc(r.error)}</div>` :
      (!r.complete ? `<div class="note">partial: waiting for ${r.missing.map(esc).join(", ")}; shown without it until it arrives</div>` : "");
    const changed = lastImages[r.id] !== undefined && lastImages[r.id] !== r.image ? "changed" : "";
    const fresh = lastImages[r.id] === undefined && Object.keys(lastImages).length ? "changed" : "";
    return `<article class="card root ${r.complete ? "" : "partial"} ${changed || fresh}" data-root="${esc(r.id)}" data-complete="${r.complete}" data-image="${esc(r.image || "")}">` +
      `<div class="head"><span class="title">${r.maps.length > 1 ? "Global map" : "Unmerged map"} · <span class="mono">${esc(r.id)}</span></span>` +
      `<span class="meta">${r.maps.length} local map${r.maps.length > 1 ? "s" : ""}${size ? " · " + size : ""}</span>` +
      `<span class="members">${members}</span></div>` +
      figure(r.image, r.width, r.height, r.robots, { maxw: r.maps.length > 1 ? null : 520 }) + note + `</article>`;
  }).join("");
  lastImages = Object.fromEntries(st.roots.map((r) => [r.id, r.image]));
}

function renderRobots(st) {
  $("robots-count").textContent = st.robots.length ? `(${st.robots.length})` : "";
  if (!st.robots.length) { $("robots").innerHTML = `<p class="empty">No local maps yet.</p>`; return; }
  $("robots").innerHTML = st.robots.map((r) => {
    const alive = r.alive == null ? "off" : (r.alive ? "" : "dead");
    const aliveText = r.alive == null ? "liveliness unknown" : (r.alive ? "alive" : "gone");
    const facts = r.version == null ? `<span class="warn">map not received yet</span>` :
      `${ver(r.version)}${r.tree_version != null && r.tree_version !== r.version ? ` (tree used ${ver(r.tree_version)})` : ""}` +
      ` · ${r.cells[1]}×${r.cells[0]} · ${esc(r.known)} known` +
      (r.pose ? `<br>pose ${tf(r.pose)}` : "") + `<br>received ${ago(r.received)}`;
    return `<article class="card robot" data-robot="${esc(r.id)}" data-version="${esc(r.version ?? "")}">` +
      `<div class="head"><span class="title"><i class="dot ${alive}" title="${aliveText}"></i> ${esc(r.id)}</span>` +
      `<span class="meta">${aliveText}</span></div>` +
      figure(r.image, r.width, r.height, r.marker ? [{ ...r.marker, colour: r.colour, robot: r.id }] : [], { thumb: true }) +
      `<div class="facts">${facts}</div></article>`;
  }).join("");
}

function nodeHtml(n) {
  const colour = n.kind === "map" ? `<i style="background:${colours[n.id] || "#888"}"></i>` : "";
  const label = n.kind === "map" ? `${colour}<span>${esc(n.id)}</span>` :
    `<span class="mono">${esc(n.id)}</span><span class="score">${num(n.score, 3)}</span>` +
    `<span class="tf">${tf(n)}</span>` +
    (n.merger ? `<span class="merger" title="local merger that proposed it">${esc(n.merger)}</span>` : "");
  const kids = n.children && n.children.length ? `<ul>${n.children.map(nodeHtml).join("")}</ul>` : "";
  return `<li data-node="${esc(n.id)}" data-kind="${n.kind}"><span class="node ${n.kind}">${label}</span>${kids}</li>`;
}

function renderForest(st) {
  $("forest").innerHTML = st.forest.length ? `<ul>${st.forest.map(nodeHtml).join("")}</ul>` : `<p class="empty">—</p>`;
}

function renderRejected(st) {
  $("rejected-count").textContent = st.n_rejected ? `(${st.n_rejected})` : "";
  if (!st.rejected.length) { $("rejected").innerHTML = `<p class="empty">none</p>`; return; }
  // score 0: EvaLIM found too few common known cells under that transform (young or
  // far-apart maps): kept, since the engine keeps it, but dimmed and explained
  const why = (r) => r.no_overlap ? "no overlap under this transform"
    : (r.note || r.reason || (r.kind ? `${r.kind}, no reason given` : "no reason given"));
  // red only when the score itself failed; a high score was refused for a reason (a
  // rival, a thin or degenerate overlap, a later deletion), which the row below says
  const failed = (r) => typeof r.threshold === "number" ? r.score < r.threshold : r.score < 0.95;
  const zero = st.n_rejected_no_overlap ? `<p class="empty">${esc(st.n_rejected_no_overlap)} of score 0 (no overlap), dimmed</p>` : "";
  // each entry takes two rows: its numbers, then its reason across the panel's whole
  // width, so the reason stays readable however narrow the side column is
  $("rejected").innerHTML = zero + `<table class="rej"><tr><th>left</th><th>right</th><th>transform</th><th>score</th></tr>` +
    st.rejected.map((r) => {
      const cls = r.no_overlap ? ' class="zero"' : "";
      return `<tr data-rejected="${esc(r.left)}|${esc(r.right)}"${cls}><td class="id">${esc(r.left)}</td><td class="id">${esc(r.right)}</td>` +
        `<td class="mono">${tf(r)}</td><td class="score${failed(r) ? "" : " high"}">${num(r.score, 3)}</td></tr>` +
        `<tr class="why${r.no_overlap ? " zero" : ""}" title="${esc((r.kind ? r.kind + ": " : "") + (r.reason || ""))}"><td colspan="4">${esc(why(r))}</td></tr>`;
    }).join("") + `</table>`;
}

function renderApart(st) {
  // for every two roots that stay apart, the closest placement the rule refused
  // between their maps in the log held (the reason says why: a rival, a thin overlap...)
  const rows = st.apart || [];
  $("apart-count").textContent = rows.length ? `(${rows.length})` : "";
  if (!rows.length) { $("apart").innerHTML = `<p class="empty">none</p>`; return; }
  $("apart").innerHTML = `<table class="rej"><tr><th>root</th><th>root</th><th>closest</th></tr>` +
    rows.map((r) => `<tr data-apart="${esc(r.left)}|${esc(r.right)}"><td class="id">${esc(r.left)}</td>` +
      `<td class="id">${esc(r.right)}</td><td class="score high">${num(r.score, 3)}</td></tr>` +
      `<tr class="why" title="${esc(r.reason)}"><td colspan="3">${esc(r.note || r.reason)}</td></tr>`).join("") +
    `</table>`;
}

function eventText(e) {
  // the merger's events carry a one-line "text"; drop its "[ 12] kind" prefix (shown apart)
  if (typeof e.text === "string" && e.text) return e.text.replace(/^\[\s*\d+\]\s*\S+\s*/, "");
  return Object.entries(e).filter(([k]) => !["kind", "type", "event", "t", "time", "stamp", "iteration"].includes(k))
    .map(([k, v]) => `${k}=${typeof v === "number" ? +v.toFixed(3) : (typeof v === "object" ? JSON.stringify(v) : v)}`).join(" ");
}

function renderLog(st) {
  if (!st.log.length) { $("log").innerHTML = `<li class="empty">no events yet</li>`; return; }
  $("log").innerHTML = st.log.slice(0, 40).map((e) => {
    const kind = e.kind || e.type || e.event || "event";
    const it = e.iteration != null ? `<span class="it">#${esc(e.iteration)}</span>` : "";
    return `<li>${it}<span class="kind ${esc(String(kind).toLowerCase())}">${esc(kind)}</span> ` +
      `<span class="mono">${esc(eventText(e))}</span></li>`;
  }).join("");
}

function ver(v) {
  // robots may version by wall-clock milliseconds: show the tail, the full value on hover
  const s = String(v);
  return s.length > 7 ? `<span title="${esc(s)}">v…${esc(s.slice(-5))}</span>` : `v${esc(s)}`;
}

function renderAlive(st) {
  if (!st.alive.length) { $("alive").innerHTML = `<li class="empty">no liveliness tokens seen</li>`; return; }
  $("alive").innerHTML = st.alive.map((a) =>
    `<li data-alive="${esc(a.role)}/${esc(a.id)}" data-up="${a.alive}"><i class="dot ${a.alive ? "" : "dead"}"></i>` +
    `${esc(a.role)} <b>${esc(a.id)}</b> <span class="muted">${a.alive ? "" : "gone " + ago(a.since)}</span></li>`).join("");
}

function render(st) {
  colours = {};
  for (const r of st.robots) colours[r.id] = r.colour;
  renderHeader(st); renderRoots(st); renderRobots(st); renderForest(st);
  renderApart(st); renderRejected(st); renderLog(st); renderAlive(st);
  document.body.dataset.revision = st.revision;
  $("foot").textContent = `page revision ${st.revision}` + (st.errors.length ? ` · ${st.errors.join("; ")}` : "");
}

function connect() {
  // ?limit=N on the page's URL is passed on: the stream ends after N states
  const limit = new URLSearchParams(location.search).get("limit");
  const es = new EventSource("/events" + (limit ? `?limit=${encodeURIComponent(limit)}` : ""));
  es.onopen = () => $("conn").className = "dot";
  es.onerror = () => $("conn").className = "dot off";
  es.onmessage = (ev) => {
    try {
      render(JSON.parse(ev.data));
      // how many pushed states this page has shown (tests read it from the DOM)
      document.body.dataset.updates = +(document.body.dataset.updates || 0) + 1;
    } catch (e) { console.error(e); }
  };
}

try {
  const initial = JSON.parse($("initial-state").textContent);
  if (initial && initial.revision != null) render(initial);
} catch (e) { console.error(e); }
connect();
