/* curator dashboard: the scene page (#/scene/<id>?run=), an interactive SVG plot drawn here from
 * GET /v1/scenarios/{id}/scene (tracks, ground truth, modes with probabilities, per-agent U, map).
 *
 * World y points up, SVG y down: every point is drawn at (x, -y). Zoom and pan change the viewBox;
 * lines keep their pixel width (vector-effect), markers and labels are resized on every zoom.
 * Uses the helpers of app.js (el, svg, api, fmtNum, ...), loaded before this file.
 */
"use strict";

// viridis, as the PNG (curator/plots.py U_CMAP) uses: low U dark blue, high U yellow
const VIRIDIS = ["#440154", "#482878", "#3e4989", "#31688e", "#26828e", "#1f9e89", "#35b779", "#6ece58",
                 "#b5de2b", "#fde725"];
const NOT_SCORED = "#9aa3ad";
const MARK_PX = 6;     // marker radius on screen
const LABEL_PX = 11;   // mode-probability label size on screen

const scene = { data: null, info: null, view: null, fit: null, pinned: null, drag: null, id: null };

function viridis(t) {
  if (!(t >= 0)) t = 0;
  if (t > 1) t = 1;
  const f = t * (VIRIDIS.length - 1);
  const i = Math.min(Math.floor(f), VIRIDIS.length - 2);
  const mix = (a, b, w) => Math.round(a + (b - a) * w);
  const c0 = parseInt(VIRIDIS[i].slice(1), 16), c1 = parseInt(VIRIDIS[i + 1].slice(1), 16);
  const w = f - i;
  const rgb = [16, 8, 0].map((s) => mix((c0 >> s) & 255, (c1 >> s) & 255, w));
  return "#" + rgb.map((v) => v.toString(16).padStart(2, "0")).join("");
}

const flip = (pts) => pts.map(([x, y]) => [x, -y]);
const ptsAttr = (pts) => pts.map(([x, y]) => `${x},${y}`).join(" ");

// ---------------------------------------------------------------------------------------------------
// the page
// ---------------------------------------------------------------------------------------------------
async function pageScene(scenarioId, params) {
  const run = params.get("run");
  scene.id = scenarioId;
  scene.data = null;
  scene.pinned = null;
  $("#scene-h").textContent = "Scenario " + scenarioId;
  $("#scene-back").href = "#/ranking" + (run ? "?run=" + run : "");
  $("#scene-meta").textContent = "";
  $("#scene-maxu").textContent = "";
  $("#scene-error").hidden = true;
  $("#scene-body").hidden = false;
  $("#scene-agents-card").hidden = false;
  $("#scene-canvas").hidden = true;
  $("#scene-modes-card").hidden = true;
  $("#scene-similar-card").hidden = true;
  clear($("#scene-legend"));
  $("#scene-hover").textContent = "";
  const status = $("#scene-plot-status");
  status.hidden = false;
  status.textContent = "Loading the scene…";
  const q = `?run=${encodeURIComponent(run || "")}`;
  const base = `/v1/scenarios/${encodeURIComponent(scenarioId)}`;
  let info;
  try {
    await shards();  // for the shard's name in the header
    info = await api(base + q);
  } catch (e) {
    if (e instanceof ApiError && (e.status === 404 || e.status === 422)) return sceneNotFound(scenarioId, run, e);
    throw e;
  }
  scene.info = info;
  showSceneHeader(info);
  fillAgentTable(info);
  status.textContent = "Drawing the scene (runs the model on it)…";
  let data;
  try {
    data = await api(base + "/scene" + q);
  } catch (e) {
    if (scene.id !== scenarioId) return;
    status.textContent = "The scene could not be drawn: " + e.message;
    if (!(e instanceof ApiError && e.status === 401)) throw e;
    return;
  }
  if (scene.id !== scenarioId || parseHash().parts[1] !== scenarioId) return;  // navigated away meanwhile
  scene.data = data;
  status.hidden = true;
  drawScene(data);
  pinAgent(data.score_max_track || (data.agents.find((a) => a.predicted) || {}).track_id || null);
  similarScenes(scenarioId, run).catch(() => {});
}

/** An unknown scene (or run): say so where the plot would be, nothing left "loading". */
function sceneNotFound(scenarioId, run, e) {
  $("#scene-h").textContent = `Scenario ${scenarioId}: not found`;
  $("#scene-body").hidden = true;
  $("#scene-agents-card").hidden = true;
  const err = $("#scene-error");
  const field = e.problem.field;
  const detail = String(e.problem.detail || e.message).replace(/([^.!?])$/, "$1.");
  err.textContent = detail +
    (field === "run" || !run ? " Pick a scoring run on the ranking page." : " Check the scenario id or the run.");
  err.hidden = false;
}

function showSceneHeader(info) {
  const sh = (state.cache.shards || []).find((s) => s.id === info.shard_id);
  const scoredRows = info.agents.filter((a) => a.scored);
  $("#scene-meta").textContent = `Run ${info.run} · model ${info.model_id} · shard ` +
    (sh ? shardLabel(sh) : String(info.shard_id)) + (sh ? ` · ${sh.source}` : "") +
    ` · ${info.agents.length} agents with scores (${scoredRows.length} scored)`;
  const maxu = $("#scene-maxu");
  clear(maxu);
  if (info.score_max === null || !scoredRows.length) {
    maxu.append("No scored agent in this scene: nothing counts towards its max U", el("sub", {}, "agent"), ".");
    return;
  }
  const top = scoredRows.reduce((a, b) => (b.u_agent > a.u_agent ? b : a));
  const unscored = info.agents.length - scoredRows.length;
  maxu.append("Max U", el("sub", {}, "agent"), " ", el("strong", { id: "scene-maxu-value", text: fmtNum(info.score_max) }),
              ` (track ${top.track_id}) over the ${scoredRows.length} scored agents` +
              (unscored === 1 ? "; the agent marked “not scored” does not count."
               : unscored ? `; the ${unscored} agents marked “not scored” do not count.` : "."));
}

function fillAgentTable(info) {
  const tbody = $("#scene-agents tbody");
  const maxU = info.score_max;
  rowsOrEmpty(tbody, info.agents.map((a) => {
    const top = a.scored && a.u_agent === maxU;
    const tr = el("tr", { class: (top ? "hot " : "") + (a.scored ? "" : "unscored"), tabindex: "0",
                          dataset: { track: a.track_id },
                          "aria-label": `Track ${a.track_id}` + (top ? ", the scene's max U" : "") },
      el("td", { class: "num", text: String(a.agent_index) }),
      td([a.track_id, a.focal ? " (focal)" : "", a.scored ? "" : el("span", { class: "tag", text: "not scored" }),
          top ? el("span", { class: "tag tag-max", text: "max U" }) : ""]),
      td(a.behaviour || "–"), tdNum(a.u_agent), tdNum(a.aleatoric), tdNum(a.epistemic), tdNum(a.u_cls),
      tdNum(a.minADE), tdNum(a.minFDE));
    tr.addEventListener("mouseenter", () => linkTrack(a.track_id, true));
    tr.addEventListener("mouseleave", () => linkTrack(a.track_id, false));
    tr.addEventListener("focus", () => linkTrack(a.track_id, true));
    tr.addEventListener("blur", () => linkTrack(a.track_id, false));
    tr.addEventListener("click", () => pinAgent(a.track_id));
    tr.addEventListener("keydown", (ev) => { if (ev.key === "Enter" || ev.key === " ") { ev.preventDefault(); pinAgent(a.track_id); } });
    return tr;
  }), 9, "No agents.");
}

// ---------------------------------------------------------------------------------------------------
// drawing
// ---------------------------------------------------------------------------------------------------
function colourField() { return $("#scene-colour").value; }

function colourScale(data, field) {
  const vals = data.agents.filter((a) => a.scored && a.predicted && a[field] !== null && a[field] !== undefined)
    .map((a) => a[field]);
  if (!vals.length) return null;
  return { lo: Math.min(...vals), hi: Math.max(...vals), n: vals.length };
}

function agentColour(a, scale, field) {
  if (!a.scored || !scale || a[field] === null || a[field] === undefined) return NOT_SCORED;
  return viridis(scale.hi > scale.lo ? (a[field] - scale.lo) / (scale.hi - scale.lo) : 1);
}

function drawScene(data) {
  const root = $("#scene-svg");
  clear(root);
  $("#scene-canvas").hidden = false;
  const field = colourField();
  const scale = colourScale(data, field);
  root.append(svg("title", { id: "scene-svg-title" }, `Scene ${data.scenario_id}: ${data.agents.length} agents, ` +
    `${data.scored_agents} scored` + (data.score_max !== null ? `, max U_agent ${fmtNum(data.score_max)} (track ` +
    `${data.score_max_track})` : "") + `, ${data.map.lanes.length} lanes`));
  const mapG = svg("g", { class: "map", id: "scene-map" });
  for (const lane of data.map.lanes) mapG.append(svg("polyline", { points: ptsAttr(flip(lane)), class: "lane" }));
  for (const c of data.map.crossings) mapG.append(svg("polygon", { points: ptsAttr(flip(c)), class: "crossing" }));
  const ctxG = svg("g", { class: "context", id: "scene-context" });
  const trackG = svg("g", { class: "tracks", id: "scene-tracks" });
  for (const a of data.agents) {
    if (!a.predicted) {
      if (a.history.length > 1) ctxG.append(svg("polyline", { points: ptsAttr(flip(a.history)), class: "ctx" }));
      continue;
    }
    trackG.append(drawTrack(a, agentColour(a, scale, field)));
  }
  root.append(mapG, ctxG, trackG);
  applyLayerToggles();
  fitView(data);
  drawLegend(data, scale, field);
}

function drawTrack(a, colour) {
  const g = svg("g", { class: "track" + (a.scored ? "" : " unscored"), "data-track": a.track_id });
  g.append(svg("title", {}, `track ${a.track_id}` + (a.scored ? "" : " (not scored)") +
    ` · U_agent ${fmtNum(a.u_agent)}` + (a.behaviour ? ` · ${a.behaviour}` : "")));
  const hist = flip(a.history);
  const last = hist.length ? hist[hist.length - 1] : (a.modes[0] ? flip(a.modes[0].points.slice(0, 1))[0] : null);
  const pmax = Math.max(1e-9, ...a.modes.map((m) => m.probability));
  const modes = svg("g", { class: "modes" });
  a.modes.forEach((m, k) => {
    const pts = flip(m.points);
    const line = last ? [last, ...pts] : pts;
    const rel = m.probability / pmax;
    modes.append(svg("polyline", { points: ptsAttr(line), class: "mode", "data-mode": k,
                                   "stroke-opacity": (0.15 + 0.85 * rel).toFixed(3),
                                   "stroke-width": (1 + 2.5 * rel).toFixed(2) }));
    const end = pts[pts.length - 1];
    if (end) modes.append(svg("text", { x: end[0], y: end[1], class: "mode-label", "data-mode": k },
                             (100 * m.probability).toFixed(0) + " %"));
  });
  g.append(modes);
  if (a.future && a.future.length) {
    const fut = flip(a.future);
    g.append(svg("polyline", { points: ptsAttr(last ? [last, ...fut] : fut), class: "gt" }));
  }
  if (hist.length > 1) {  // a dark halo under the colour: light (high-U) colours stay visible on the map
    g.append(svg("polyline", { points: ptsAttr(hist), class: "halo" }));
    g.append(svg("polyline", { points: ptsAttr(hist), class: "hist", stroke: colour }));
  }
  // a wide invisible stroke over the whole track: easy to hover at any zoom
  const all = [...hist, ...(a.modes[0] ? flip(a.modes[0].points) : [])];
  if (all.length > 1) g.append(svg("polyline", { points: ptsAttr(all), class: "hit" }));
  if (last) g.append(svg("circle", { cx: last[0], cy: last[1], r: 1, class: "marker", fill: colour }));
  g.addEventListener("mouseenter", () => linkTrack(a.track_id, true));
  g.addEventListener("mouseleave", () => linkTrack(a.track_id, false));
  g.addEventListener("click", (ev) => { if (!scene.dragged) pinAgent(a.track_id); ev.stopPropagation(); });
  return g;
}

function drawLegend(data, scale, field) {
  const box = clear($("#scene-legend"));
  const label = { u_agent: "U_agent", u_cls: "U_cls" }[field] || field;
  if (scale) {
    const bar = el("span", { class: "colourbar", "aria-hidden": "true" });
    bar.style.background = `linear-gradient(to right, ${VIRIDIS.join(", ")})`;
    box.append(el("span", { class: "legend-item" }, `${label} of the ${scale.n} scored agents: `,
      el("span", { class: "tick", id: "scene-scale-lo", text: fmtNum(scale.lo) }), bar,
      el("span", { class: "tick", id: "scene-scale-hi", text: fmtNum(scale.hi) })));
  } else {
    box.append(el("span", { class: "legend-item muted", text: `No scored agent has ${label}.` }));
  }
  const sw = (cls) => el("span", { class: "swatch " + cls, "aria-hidden": "true" });
  box.append(el("span", { class: "legend-item" }, sw("sw-unscored"), "not scored"),
             el("span", { class: "legend-item" }, sw("sw-gt"), data.labelled ? "ground truth" : "no ground truth (unlabelled)"),
             el("span", { class: "legend-item" }, sw("sw-mode"), "predicted modes (opacity = probability)"),
             el("span", { class: "legend-item" }, sw("sw-ctx"), "other agents"));
}

function recolour() {
  const data = scene.data;
  if (!data) return;
  const field = colourField();
  const scale = colourScale(data, field);
  for (const a of data.agents) {
    if (!a.predicted) continue;
    const g = trackEl(a.track_id);
    if (!g) continue;
    const c = agentColour(a, scale, field);
    for (const n of g.querySelectorAll(".hist, .marker")) n.setAttribute(n.classList.contains("hist") ? "stroke" : "fill", c);
  }
  drawLegend(data, scale, field);
}

function applyLayerToggles() {
  const root = $("#scene-svg");
  root.classList.toggle("hide-modes", !$("#scene-show-modes").checked);
  root.classList.toggle("hide-gt", !$("#scene-show-gt").checked);
  root.classList.toggle("hide-map", !$("#scene-show-map").checked);
  root.classList.toggle("hide-context", !$("#scene-show-context").checked);
}

// ---------------------------------------------------------------------------------------------------
// linking the plot and the table
// ---------------------------------------------------------------------------------------------------
function trackEl(tid) {
  return [...document.querySelectorAll("#scene-tracks g.track")].find((g) => g.dataset.track === tid) || null;
}
function rowEl(tid) {
  return [...document.querySelectorAll("#scene-agents tbody tr")].find((r) => r.dataset.track === tid) || null;
}

function linkTrack(tid, on) {
  const g = trackEl(tid);
  const tr = rowEl(tid);
  if (on) for (const n of document.querySelectorAll("#scene-tracks g.linked, #scene-agents tr.linked")) n.classList.remove("linked");
  if (g) g.classList.toggle("linked", on);  // (not moved to the top: moving it under the pointer loses its mouseleave)
  if (tr) tr.classList.toggle("linked", on);
  const a = scene.data && scene.data.agents.find((x) => x.track_id === tid);
  $("#scene-hover").textContent = on && a ? `Track ${a.track_id}` + (a.scored ? "" : " (not scored)") +
    ` · ${a.agent_type}` + (a.behaviour ? ` · ${a.behaviour}` : "") + ` · U_agent ${fmtNum(a.u_agent)} · aleatoric ` +
    `${fmtNum(a.aleatoric)} · epistemic ${fmtNum(a.epistemic)} · minADE ${fmtNum(a.minADE)}` +
    (a.modes.length ? ` · top mode ${(100 * a.modes[0].probability).toFixed(1)} %` : "") : "";
}

function pinAgent(tid) {
  for (const n of document.querySelectorAll("#scene-tracks g.pinned, #scene-agents tr.pinned")) n.classList.remove("pinned");
  scene.pinned = tid;
  const g = tid && trackEl(tid);
  const tr = tid && rowEl(tid);
  if (g) { g.classList.add("pinned"); g.parentNode.append(g); }
  if (tr) { tr.classList.add("pinned"); tr.setAttribute("aria-current", "true"); }
  for (const r of document.querySelectorAll("#scene-agents tr[aria-current]")) if (r !== tr) r.removeAttribute("aria-current");
  const a = scene.data && tid && scene.data.agents.find((x) => x.track_id === tid);
  const card = $("#scene-modes-card");
  if (!a || !a.modes.length) { card.hidden = true; return; }
  card.hidden = false;
  $("#scene-modes-for").textContent = `Track ${a.track_id}` + (a.scored ? "" : " (not scored)") +
    `: ${a.modes.length} modes, most probable first (their labels show on the plot).`;
  const list = clear($("#scene-modes"));
  a.modes.forEach((m, k) => {
    const bar = el("span", { class: "pbar", "aria-hidden": "true" });
    bar.style.width = (100 * m.probability).toFixed(1) + "%";
    list.append(el("li", { dataset: { mode: k } }, el("span", { class: "pval", text: (100 * m.probability).toFixed(1) + " %" }),
                   el("span", { class: "ptrack" }, bar)));
  });
}

// ---------------------------------------------------------------------------------------------------
// zoom and pan (the viewBox)
// ---------------------------------------------------------------------------------------------------
function svgSize() {
  const r = $("#scene-svg").getBoundingClientRect();
  return { w: Math.max(r.width, 1), h: Math.max(r.height, 1) };
}

function fitView(data) {
  let [x0, y0, x1, y1] = data.bounds;
  [y0, y1] = [-y1, -y0];
  const pad = 0.06 * Math.max(x1 - x0, y1 - y0, 2);
  x0 -= pad; x1 += pad; y0 -= pad; y1 += pad;
  const { w, h } = svgSize();
  let vw = x1 - x0, vh = y1 - y0;
  if (vw / vh < w / h) { const nw = vh * w / h; x0 -= (nw - vw) / 2; vw = nw; } else { const nh = vw * h / w; y0 -= (nh - vh) / 2; vh = nh; }
  scene.fit = { x: x0, y: y0, w: vw, h: vh };
  setView({ ...scene.fit });
}

/** A new plot size: the same centre and zoom level, the aspect of the new size (not a reset). */
function keepViewOnResize() {
  if (!scene.data || !scene.view || $("#page-scene").hidden) return;
  const zoom = scene.fit.w / scene.view.w;
  const cx = scene.view.x + scene.view.w / 2, cy = scene.view.y + scene.view.h / 2;
  fitView(scene.data);
  const w = scene.fit.w / zoom, h = scene.fit.h / zoom;
  setView({ x: cx - w / 2, y: cy - h / 2, w, h });
}

function setView(v) {
  scene.view = v;
  const root = $("#scene-svg");
  root.setAttribute("viewBox", `${v.x} ${v.y} ${v.w} ${v.h}`);
  const upp = v.w / svgSize().w;  // world units per screen pixel
  for (const c of root.querySelectorAll("circle.marker")) c.setAttribute("r", String(MARK_PX * upp));
  for (const t of root.querySelectorAll("text.mode-label")) {
    t.setAttribute("font-size", String(LABEL_PX * upp));
    t.setAttribute("dx", String(3 * upp));
  }
  $("#scene-zoom").textContent = scene.fit ? `zoom ${Math.round(100 * scene.fit.w / v.w)} %` : "";
  root.dataset.zoom = scene.fit ? (scene.fit.w / v.w).toFixed(4) : "1";
}

function zoomAt(factor, cx, cy) {
  const v = scene.view;
  if (!v) return;
  const minW = scene.fit.w / 200, maxW = scene.fit.w * 8;
  const nw = Math.min(maxW, Math.max(minW, v.w * factor));
  const f = nw / v.w;
  const px = cx === undefined ? v.x + v.w / 2 : cx, py = cy === undefined ? v.y + v.h / 2 : cy;
  setView({ x: px - (px - v.x) * f, y: py - (py - v.y) * f, w: v.w * f, h: v.h * f });
}

function toWorld(ev) {
  const r = $("#scene-svg").getBoundingClientRect();
  const v = scene.view;
  return [v.x + (ev.clientX - r.left) / r.width * v.w, v.y + (ev.clientY - r.top) / r.height * v.h];
}

function pan(dxPx, dyPx) {
  const v = scene.view;
  if (!v) return;
  const upp = v.w / svgSize().w;
  setView({ ...v, x: v.x - dxPx * upp, y: v.y - dyPx * upp });
}

function initScene() {
  const root = $("#scene-svg");
  root.addEventListener("wheel", (ev) => {
    if (!scene.view) return;
    ev.preventDefault();
    const [x, y] = toWorld(ev);
    zoomAt(Math.exp(ev.deltaY * 0.0015), x, y);
  }, { passive: false });
  root.addEventListener("pointerdown", (ev) => {
    if (!scene.view || ev.button !== 0) return;
    scene.drag = { x: ev.clientX, y: ev.clientY, moved: 0 };
    scene.dragged = false;
  });
  root.addEventListener("pointermove", (ev) => {
    const d = scene.drag;
    if (!d) return;
    const dx = ev.clientX - d.x, dy = ev.clientY - d.y;
    d.moved += Math.abs(dx) + Math.abs(dy);
    if (d.moved > 3) {
      if (!root.hasPointerCapture(ev.pointerId)) root.setPointerCapture(ev.pointerId);
      scene.dragged = true;
      root.classList.add("panning");
      pan(dx, dy);
    }
    d.x = ev.clientX; d.y = ev.clientY;
  });
  const end = () => { scene.drag = null; root.classList.remove("panning"); };
  root.addEventListener("pointerup", end);
  root.addEventListener("pointercancel", end);
  root.addEventListener("keydown", (ev) => {
    const step = 40;
    const keys = { "+": () => zoomAt(0.7), "=": () => zoomAt(0.7), "-": () => zoomAt(1 / 0.7),
                   "0": () => setView({ ...scene.fit }), ArrowLeft: () => pan(step, 0), ArrowRight: () => pan(-step, 0),
                   ArrowUp: () => pan(0, step), ArrowDown: () => pan(0, -step) };
    if (keys[ev.key] && scene.view) { ev.preventDefault(); keys[ev.key](); }
  });
  $("#scene-zoom-in").addEventListener("click", () => zoomAt(0.7));
  $("#scene-zoom-out").addEventListener("click", () => zoomAt(1 / 0.7));
  $("#scene-zoom-reset").addEventListener("click", () => { if (scene.fit) setView({ ...scene.fit }); });
  for (const id of ["#scene-show-modes", "#scene-show-gt", "#scene-show-map", "#scene-show-context"]) {
    $(id).addEventListener("change", applyLayerToggles);
  }
  $("#scene-colour").addEventListener("change", recolour);
  $("#scene-png").addEventListener("click", downloadScenePng);
  window.addEventListener("resize", keepViewOnResize);
}

async function downloadScenePng() {
  const info = scene.info;
  if (!info) return;
  const btn = $("#scene-png");
  btn.disabled = true;
  btn.textContent = "Rendering PNG…";
  try {
    const res = await api(`/v1/scenarios/${encodeURIComponent(info.scenario_id)}?run=${info.run}&plot=png`,
                          { raw: true, accept: "image/png" });
    saveBlob(await res.blob(), `scene-${info.scenario_id}-run${info.run}.png`);
  } catch (e) { fail(e); } finally {
    btn.disabled = false;
    btn.textContent = "Download PNG (for reports)";
  }
}

// ---------------------------------------------------------------------------------------------------
// similar scenes (shown when the server has the similarity endpoint)
// ---------------------------------------------------------------------------------------------------
async function similarScenes(scenarioId, run) {
  const card = $("#scene-similar-card");
  const status = $("#scene-similar-status");
  const list = clear($("#scene-similar"));
  card.hidden = false;
  status.textContent = "Looking for scenes like this one…";
  let res;
  try {
    res = await api(`/v1/scoring-runs/${encodeURIComponent(run)}/similar?scenario_id=${encodeURIComponent(scenarioId)}&k=8`);
  } catch (e) {
    if (scene.id !== scenarioId) return;
    if (e instanceof ApiError && e.status === 404 && !e.problem.field) { card.hidden = true; return; }  // no such endpoint
    status.textContent = "No similar scenes: " + (e.problem.detail || e.message);
    return;
  }
  if (scene.id !== scenarioId) return;
  const near = res.neighbours.filter((n) => n.scenario_id !== scenarioId);
  status.textContent = near.length
    ? `Nearest by latent distance (${res.index === "exact" ? "exact search" : res.index + " index, exact distances"}):`
    : "No other scene in this run.";
  for (const n of near) {
    list.append(el("li", {},
      el("a", { href: `#/scene/${encodeURIComponent(n.scenario_id)}?run=${run}`, class: "similar-link",
                text: n.scenario_id }),
      el("span", { class: "muted", text: ` · distance ${fmtNum(n.distance)} · U ${fmtNum(n.u)}` +
        (n.behaviour ? ` · ${n.behaviour}` : "") })));
  }
}

document.addEventListener("DOMContentLoaded", initScene);
