/* curator dashboard: the embeddings page (#/embeddings?run=&method=&level=): a scatter of a run's 2-D
 * projection (GET /v1/scoring-runs/{id}/embeddings; computed by an embedding job: POST the same), coloured
 * by U, novelty, error, behaviour or source; box or lasso select -> a tag or a manual selection
 * (POST .../embeddings/lasso); a click opens the point's scene. Uses the helpers of app.js and viridis
 * from scene.js.
 */
"use strict";

const EMB_W = 800, EMB_H = 560, EMB_PAD = 16;
// categorical colours (Tableau 10): behaviour and source
const CATEGORICAL = ["#4e79a7", "#f28e2b", "#e15759", "#76b7b2", "#59a14f", "#edc948", "#b07aa1", "#ff9da7",
                     "#9c755f", "#bab0ac"];
const emb = { data: null, picked: new Set(), sx: null, sy: null, drag: null, key: null };

function embQuery() {
  return { run: $("#emb-run").value, method: $("#emb-method").value, level: $("#emb-level").value };
}

async function pageEmbeddings(params) {
  const [rs, methods] = await Promise.all([runs(true), api("/v1/embedding-methods")]);
  fillRunSelect($("#emb-run"), rs, params.get("run"));
  const keep = params.get("method") || $("#emb-method").value || "pca";
  clear($("#emb-method"));
  for (const m of methods.methods) {
    const ok = methods.available.includes(m);
    $("#emb-method").append(el("option", { value: m, disabled: !ok, text: ok ? m : `${m} (not installed)` }));
  }
  $("#emb-method").value = methods.available.includes(keep) ? keep : methods.available[0];
  if (params.get("level")) $("#emb-level").value = params.get("level");
  await showEmbedding();
}

async function showEmbedding() {
  const q = embQuery();
  const form = $("#emb-form");
  clearFormErrors(form);
  const status = $("#emb-status");
  if (!q.run) { status.textContent = "No scoring run yet: score some shards first."; return; }
  status.textContent = "Loading the projection…";
  const key = JSON.stringify(q);
  emb.key = key;
  let data;
  try {
    data = await fetchEmbedding(q);
  } catch (e) {
    if (emb.key !== key) return;
    if (e instanceof ApiError && e.status === 404 && e.problem.field === "method") {
      $("#emb-canvas").hidden = true;
      emb.data = null;
      status.textContent = `No ${q.method} projection of run ${q.run} (${q.level} points) for its current scores yet: ` +
        "compute it (an embedding job; a write key).";
      return;
    }
    formError(form, e, { run_id: "#emb-run", run: "#emb-run", method: "#emb-method", level: "#emb-level" });
    status.textContent = "";
    return;
  }
  if (emb.key !== key) return;
  emb.data = data;
  emb.picked = new Set();
  status.textContent = `${fmtNum(data.count)} ${q.level} points of run ${q.run} (${data.method}` +
    (data.total > data.count ? `, sampled from ${fmtNum(data.total)}` : "") +
    (data.explained_variance ? `; explained variance ${data.explained_variance.map((v) => fmtPct(v)).join(", ")}` : "") + ").";
  drawEmbedding();
  updatePicked();
}

async function fetchEmbedding(q) {
  const points = [];
  let token = null, first = null;
  do {
    const page = await api(`/v1/scoring-runs/${encodeURIComponent(q.run)}/embeddings?method=${q.method}&level=${q.level}` +
                           "&limit=20000" + (token ? "&page_token=" + encodeURIComponent(token) : ""));
    first = first || page;
    points.push(...page.points);
    token = page.next_page_token;
  } while (token && points.length < 200000);
  return { ...first, points };
}

async function computeEmbedding() {
  const q = embQuery();
  const form = $("#emb-form");
  const btn = $("#emb-compute");
  clearFormErrors(form);
  btn.disabled = true;
  try {
    const res = await api(`/v1/scoring-runs/${encodeURIComponent(q.run)}/embeddings`,
                          { method: "POST", body: { method: q.method, level: q.level } });
    const status = $("#emb-status");
    clear(status).append("Computing: job ", el("a", { href: `#/jobs/${res.job.id}`, text: `#${res.job.id}` }), "…");
    for (;;) {
      const j = await api(`/v1/jobs/${res.job.id}`);
      if (j.status === "succeeded") break;
      if (j.status === "failed" || j.status === "cancelled") {
        status.textContent = `The embedding job #${j.id} ${j.status}` + (j.error ? ": " + oneLine(j.error) : ".");
        return;
      }
      if ($("#page-embeddings").hidden) return;
      clear(status).append("Computing: job ", el("a", { href: `#/jobs/${j.id}`, text: `#${j.id}` }),
                           ` ${Math.round(100 * (j.progress || 0))} %…`);
      await new Promise((r) => setTimeout(r, POLL_MS));
    }
    await showEmbedding();
  } catch (e) {
    formError(form, e, { run_id: "#emb-run", method: "#emb-method", level: "#emb-level" });
  } finally {
    btn.disabled = false;
  }
}

// ---------------------------------------------------------------------------------------------------
// the scatter
// ---------------------------------------------------------------------------------------------------
function embColours(points, field) {
  if (field === "behaviour" || field === "source") {
    const cats = [...new Set(points.map((p) => p[field] || "(none)"))].sort();
    const of = new Map(cats.map((c, i) => [c, CATEGORICAL[i % CATEGORICAL.length]]));
    return { colour: (p) => of.get(p[field] || "(none)"), legend: { kind: "cat", cats, of } };
  }
  const vals = points.map((p) => p[field]).filter((v) => v !== null && v !== undefined);
  const lo = Math.min(...vals), hi = Math.max(...vals);
  return { colour: (p) => (p[field] === null || p[field] === undefined ? NOT_SCORED
                           : viridis(hi > lo ? (p[field] - lo) / (hi - lo) : 1)),
           legend: { kind: "num", lo, hi, n: vals.length, missing: points.length - vals.length } };
}

function drawEmbedding() {
  const d = emb.data;
  const root = clear($("#emb-svg"));
  $("#emb-canvas").hidden = false;
  root.setAttribute("viewBox", `0 0 ${EMB_W} ${EMB_H}`);
  const xs = d.points.map((p) => p.x), ys = d.points.map((p) => p.y);
  const [x0, x1, y0, y1] = [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)];
  emb.sx = (x) => EMB_PAD + (x1 > x0 ? (x - x0) / (x1 - x0) : 0.5) * (EMB_W - 2 * EMB_PAD);
  emb.sy = (y) => EMB_H - EMB_PAD - (y1 > y0 ? (y - y0) / (y1 - y0) : 0.5) * (EMB_H - 2 * EMB_PAD);
  const field = $("#emb-colour").value;
  const { colour, legend } = embColours(d.points, field);
  root.append(svg("title", { id: "emb-svg-title" }, `Embedding of run ${d.run}: ${d.count} ${d.level} points ` +
    `(${d.method}), coloured by ${field}`));
  root.append(svg("rect", { x: 0, y: 0, width: EMB_W, height: EMB_H, class: "emb-bg" }));
  const g = svg("g", { id: "emb-points" });
  d.points.forEach((p, i) => {
    const c = svg("circle", { cx: emb.sx(p.x).toFixed(2), cy: emb.sy(p.y).toFixed(2), r: 4.5, fill: colour(p),
                              class: "pt", "data-i": i, "data-scenario": p.scenario_id });
    c.append(svg("title", {}, `${p.scenario_id}` + (p.track_id ? ` / track ${p.track_id}` : "") +
      ` · U ${fmtNum(p.u)}` + (p.behaviour ? ` · ${p.behaviour}` : "")));
    g.append(c);
  });
  root.append(g, svg("path", { id: "emb-lasso", class: "lasso", d: "" }));
  drawEmbLegend(legend, field);
}

function drawEmbLegend(legend, field) {
  const box = clear($("#emb-legend"));
  if (legend.kind === "cat") {
    for (const c of legend.cats) {
      const sw = el("span", { class: "dot", "aria-hidden": "true" });
      sw.style.background = legend.of.get(c);
      box.append(el("span", { class: "legend-item", dataset: { cat: c } }, sw, c));
    }
    return;
  }
  if (!legend.n) { box.append(el("span", { class: "legend-item muted", text: `No point has ${field}.` })); return; }
  const bar = el("span", { class: "colourbar", "aria-hidden": "true" });
  bar.style.background = `linear-gradient(to right, ${VIRIDIS.join(", ")})`;
  box.append(el("span", { class: "legend-item" }, `${field}: `, el("span", { id: "emb-lo", text: fmtNum(legend.lo) }), bar,
                el("span", { id: "emb-hi", text: fmtNum(legend.hi) })));
  if (legend.missing) box.append(el("span", { class: "legend-item muted", text: `grey: ${legend.missing} without ${field}` }));
}

function recolourEmbedding() {
  if (!emb.data) return;
  const field = $("#emb-colour").value;
  const { colour, legend } = embColours(emb.data.points, field);
  for (const c of document.querySelectorAll("#emb-points circle")) c.setAttribute("fill", colour(emb.data.points[+c.dataset.i]));
  drawEmbLegend(legend, field);
}

// ---------------------------------------------------------------------------------------------------
// box / lasso selection
// ---------------------------------------------------------------------------------------------------
function svgPoint(ev) {
  const r = $("#emb-svg").getBoundingClientRect();
  return [(ev.clientX - r.left) / r.width * EMB_W, (ev.clientY - r.top) / r.height * EMB_H];
}

function inPolygon([x, y], poly) {
  let inside = false;
  for (let i = 0, j = poly.length - 1; i < poly.length; j = i++) {
    const [xi, yi] = poly[i], [xj, yj] = poly[j];
    if ((yi > y) !== (yj > y) && x < (xj - xi) * (y - yi) / (yj - yi) + xi) inside = !inside;
  }
  return inside;
}

function selectionShape(d) {
  if (d.tool === "lasso") return d.path;
  const [[ax, ay], [bx, by]] = [d.path[0], d.path[d.path.length - 1]];
  return [[ax, ay], [bx, ay], [bx, by], [ax, by]];
}

function finishPick(d) {
  const shape = selectionShape(d);
  const ids = new Set(d.add ? emb.picked : []);  // shift adds to the current selection
  for (const p of emb.data.points) if (inPolygon([emb.sx(p.x), emb.sy(p.y)], shape)) ids.add(p.scenario_id);
  emb.picked = ids;
  updatePicked();
}

function updatePicked() {
  for (const c of document.querySelectorAll("#emb-points circle")) c.classList.toggle("picked", emb.picked.has(c.dataset.scenario));
  const n = emb.picked.size;
  $("#emb-count").textContent = n ? `${n} scenes selected` : "";
  $("#emb-picked").textContent = n ? `${n} scenes selected (a scenario counts once, whichever of its points was picked).`
    : "Nothing selected yet.";
  $("#emb-tag-add").disabled = !n;
  $("#emb-make-sel").disabled = !n;
  const list = clear($("#emb-list"));
  const run = emb.data ? emb.data.run : "";
  for (const sid of [...emb.picked].slice(0, 30)) {
    list.append(el("li", {}, el("a", { href: `#/scene/${encodeURIComponent(sid)}?run=${run}`, text: sid })));
  }
  if (n > 30) list.append(el("li", { class: "muted", text: `… and ${n - 30} more` }));
}

async function lassoTo({ tag, selection }) {
  const form = $("#emb-tag-form");
  clearFormErrors(form);
  if (tag !== undefined && !tag) { markInvalid($("#emb-tag"), "Name the tag."); $("#emb-tag").focus(); return; }
  const body = { scenario_ids: [...emb.picked] };
  if (tag) body.tag = tag;
  if (selection) body.selection = true;
  try {
    const res = await api(`/v1/scoring-runs/${emb.data.run}/embeddings/lasso`, { method: "POST", body });
    const out = clear($("#emb-result"));
    if (res.selection_id) {
      out.append(`${res.count} scenes stored as `, el("a", { href: `#/selections/${res.selection_id}`,
                                                           text: `selection #${res.selection_id}` }), ".");
    } else {
      out.append(`${res.count} scenes added to tag “${tag}”` +
                 (res.tag && res.tag.count !== undefined ? ` (now ${res.tag.count} scenes).` : "."));
    }
  } catch (e) { formError(form, e, { tag: "#emb-tag", scenario_ids: "#emb-tag" }); }
}

/** The run's near-duplicate groups (GET .../duplicates), largest first; a click picks a group's points. */
async function findDuplicates() {
  const run = $("#emb-run").value;
  const box = $("#dup-summary");
  const list = clear($("#dup-groups"));
  if (!run) return;
  const form = $("#dup-form");
  clearFormErrors(form);
  const th = $("#dup-threshold").value.trim();
  box.textContent = "Grouping near-duplicate scenes…";
  let g;
  try {
    g = await api(`/v1/scoring-runs/${encodeURIComponent(run)}/duplicates?limit=20` +
                  (th ? "&threshold=" + encodeURIComponent(th) : ""));
  } catch (e) {
    box.textContent = "";
    formError(form, e, { threshold: "#dup-threshold" });
    return;
  }
  box.textContent = `${fmtNum(g.groups)} groups hold ${fmtNum(g.grouped_scenarios)} of ${fmtNum(g.scenarios)} scenes; ` +
    `deduplication would drop ${fmtNum(g.duplicates)} (threshold ${fmtNum(g.threshold)}, ${g.space} space` +
    (g.per_source ? ", within a source" : "") + ").";
  for (const grp of g.items) {
    list.append(el("li", { dataset: { group: grp.group } },
      el("button", { type: "button", class: "link", text: `${grp.size} scenes like ${grp.representative}`,
                     "aria-label": `Pick group ${grp.group} (${grp.size} scenes) on the plot`,
                     onclick: () => { emb.picked = new Set(grp.scenario_ids); updatePicked(); } }),
      el("span", { class: "muted", text: ` · max distance ${fmtNum(grp.max_distance)}` })));
  }
  if (!g.items.length) box.append(" No near-duplicates at this threshold.");
}

function initEmbeddings() {
  $("#dup-form").addEventListener("submit", (ev) => { ev.preventDefault(); findDuplicates().catch(fail); });
  const root = $("#emb-svg");
  $("#emb-form").addEventListener("submit", (ev) => { ev.preventDefault(); showEmbedding().catch(fail); });
  $("#emb-compute").addEventListener("click", () => computeEmbedding().catch(fail));
  $("#emb-colour").addEventListener("change", recolourEmbedding);
  for (const id of ["#emb-run", "#emb-method", "#emb-level"]) $(id).addEventListener("change", () => showEmbedding().catch(fail));
  $("#emb-clear").addEventListener("click", () => { emb.picked = new Set(); updatePicked(); });
  $("#emb-tag-form").addEventListener("submit", (ev) => { ev.preventDefault(); lassoTo({ tag: $("#emb-tag").value.trim() }); });
  $("#emb-make-sel").addEventListener("click", () => lassoTo({ selection: true }));
  root.addEventListener("pointerdown", (ev) => {
    if (!emb.data || ev.button !== 0) return;
    emb.drag = { tool: document.querySelector("input[name=emb-tool]:checked").value, path: [svgPoint(ev)],
                 add: ev.shiftKey, moved: 0, target: ev.target };
  });
  root.addEventListener("pointermove", (ev) => {
    const d = emb.drag;
    if (!d) {
      const i = ev.target.dataset && ev.target.dataset.i;
      const p = i !== undefined && emb.data ? emb.data.points[+i] : null;
      $("#emb-hover").textContent = p ? `${p.scenario_id}` + (p.track_id ? ` / track ${p.track_id}` : "") +
        ` · U ${fmtNum(p.u)} · novelty ${fmtNum(p.novelty)} · error ${fmtNum(p.error)}` +
        (p.behaviour ? ` · ${p.behaviour}` : "") + (p.source ? ` · ${p.source}` : "") + " (click to open)" : "";
      return;
    }
    const pt = svgPoint(ev);
    const last = d.path[d.path.length - 1];
    d.moved += Math.abs(pt[0] - last[0]) + Math.abs(pt[1] - last[1]);
    if (d.moved > 3 && !root.hasPointerCapture(ev.pointerId)) root.setPointerCapture(ev.pointerId);
    if (d.tool === "lasso") d.path.push(pt); else d.path = [d.path[0], pt];
    const shape = selectionShape(d);
    $("#emb-lasso").setAttribute("d", "M" + shape.map(([x, y]) => `${x.toFixed(1)},${y.toFixed(1)}`).join("L") + "Z");
  });
  root.addEventListener("pointerup", () => {
    const d = emb.drag;
    emb.drag = null;
    if (!d) return;
    $("#emb-lasso").setAttribute("d", "");
    if (d.moved > 3 && d.path.length > 1) { finishPick(d); return; }
    const i = d.target.dataset && d.target.dataset.i;  // a click on a point: its scene
    if (i !== undefined) location.hash = `#/scene/${encodeURIComponent(emb.data.points[+i].scenario_id)}?run=${emb.data.run}`;
  });
}

document.addEventListener("DOMContentLoaded", initEmbeddings);
