/* curator dashboard: plain JavaScript over the public /v1 API (no build step, no framework).
 *
 * The API key is asked for once per browser session and kept in sessionStorage; every request sends it
 * as "Authorization: Bearer <key>". Pages are hash routes: #/catalogue, #/ranking, #/scene/<id>?run=
 * (scene.js), #/embeddings (embeddings.js), #/selections[/<id>] (one selection: browse.js), #/models[/<id>]
 * (models.js), #/jobs[/<id>] (jobs.js); this file has the helpers, the API client, routing and the other
 * pages. All text goes in through textContent (never innerHTML).
 */
"use strict";

const KEY_STORE = "curator.apiKey";
const POLL_MS = 1000;

// ---------------------------------------------------------------------------------------------------
// small helpers
// ---------------------------------------------------------------------------------------------------
const $ = (sel, root = document) => root.querySelector(sel);

function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === null || v === undefined || v === false) continue;
    if (k === "class") e.className = v;
    else if (k === "text") e.textContent = v;
    else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else if (k === "dataset") Object.assign(e.dataset, v);
    else e.setAttribute(k, v === true ? "" : String(v));
  }
  for (const c of children.flat()) {
    if (c === null || c === undefined || c === false) continue;
    e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return e;
}

const SVG_NS = "http://www.w3.org/2000/svg";
function svg(tag, attrs = {}, ...children) {
  const e = document.createElementNS(SVG_NS, tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, String(v));
  for (const c of children) e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return e;
}

function fmtNum(v, digits = 3) {
  if (v === null || v === undefined || Number.isNaN(v)) return "–";
  if (typeof v !== "number") return String(v);
  if (Number.isInteger(v)) return v.toLocaleString("en-US");
  return v.toFixed(digits);
}

function fmtBytes(n) {
  if (n === null || n === undefined) return "–";
  const units = ["B", "KB", "MB", "GB", "TB"];
  let i = 0;
  let v = Number(n);
  while (v >= 1000 && i < units.length - 1) { v /= 1000; i++; }
  return (i === 0 ? String(v) : v.toFixed(v < 10 ? 2 : 1)) + " " + units[i];
}

function fmtPct(v, digits = 1) {
  return v === null || v === undefined ? "–" : (100 * v).toFixed(digits) + " %";
}

function fmtTime(iso) {
  if (!iso) return "–";
  const d = new Date(iso);
  if (Number.isNaN(d.getTime())) return iso;
  const p = (n) => String(n).padStart(2, "0");
  return `${d.getFullYear()}-${p(d.getMonth() + 1)}-${p(d.getDate())} ${p(d.getHours())}:${p(d.getMinutes())}:` +
    p(d.getSeconds());
}

function statusBadge(status) {
  return el("span", { class: "badge badge-" + String(status || "unknown"), text: status || "unknown" });
}

function clear(node) { while (node.firstChild) node.removeChild(node.firstChild); return node; }

function rowsOrEmpty(tbody, rows, cols, emptyText) {
  clear(tbody);
  if (!rows.length) tbody.append(el("tr", {}, el("td", { colspan: cols, class: "empty", text: emptyText })));
  else tbody.append(...rows);
}

function td(content, cls) { return el("td", cls ? { class: cls } : {}, content); }
function tdNum(v, digits) { return el("td", { class: "num" }, fmtNum(v, digits)); }

function saveBlob(blob, filename) {
  const url = URL.createObjectURL(blob);
  const a = el("a", { href: url, download: filename, class: "visually-hidden" });
  document.body.append(a);
  a.click();
  setTimeout(() => { a.remove(); URL.revokeObjectURL(url); }, 1000);
}

// ---------------------------------------------------------------------------------------------------
// the API client
// ---------------------------------------------------------------------------------------------------
class ApiError extends Error {
  constructor(status, problem) {
    const detail = (problem && (problem.detail || problem.title)) || "request failed";
    super(`${detail} (HTTP ${status})`);
    this.status = status;
    this.problem = problem || {};
  }
}

function apiKey() { return sessionStorage.getItem(KEY_STORE); }

async function api(path, { method = "GET", body, raw = false, key, accept } = {}) {
  const headers = { Authorization: "Bearer " + (key !== undefined ? key : apiKey() || "") };
  if (body !== undefined) headers["Content-Type"] = "application/json";
  if (accept) headers.Accept = accept;
  let res;
  try {
    res = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body),
                              cache: "no-store" });
  } catch (e) {
    throw new ApiError(0, { detail: "cannot reach the server: " + e.message });
  }
  if (!res.ok) {
    let problem;
    try { problem = await res.json(); } catch (e) { problem = { detail: res.statusText }; }
    const err = new ApiError(res.status, problem);
    if (res.status === 401 && key === undefined) signedOut(err.message);
    throw err;
  }
  return raw ? res : res.json();
}

/** Every page of a cursor-paginated listing (capped). */
async function listAll(path, cap = 2000) {
  const out = [];
  let token = null;
  do {
    const sep = path.includes("?") ? "&" : "?";
    const page = await api(path + sep + "limit=100" + (token ? "&page_token=" + encodeURIComponent(token) : ""));
    out.push(...page.items);
    token = page.next_page_token;
  } while (token && out.length < cap);
  return out;
}

// ---------------------------------------------------------------------------------------------------
// alerts and session
// ---------------------------------------------------------------------------------------------------
function showAlert(message, kind = "error") {
  const box = $("#alert");
  box.className = "alert alert-" + kind;
  $("#alert-text").textContent = message;
  box.hidden = false;
}
function hideAlert() { $("#alert").hidden = true; }

function fail(e) {
  console.error(e);
  showAlert(e instanceof ApiError ? e.message : String(e && e.message ? e.message : e));
}

// ---------------------------------------------------------------------------------------------------
// errors at the field they concern (problem+json `field`, or a validation error's `loc`)
// ---------------------------------------------------------------------------------------------------
/** [{field, msg}] a problem points at: its `field`, and each validation error's location (body.budget ->
 * "budget", body.filters.behaviour -> "filters.behaviour"). */
function problemFields(e) {
  const p = (e && e.problem) || {};
  const out = [];
  if (p.field) out.push({ field: String(p.field), msg: p.detail || e.message });
  for (const x of p.errors || []) {
    const loc = (x.loc || []).map(String).filter((k) => !["body", "query", "path"].includes(k) && !/^\d+$/.test(k));
    if (loc.length && !out.some((o) => o.field === loc.join("."))) out.push({ field: loc.join("."), msg: x.msg });
  }
  return out;
}

function markInvalid(input, message) {
  input.setAttribute("aria-invalid", "true");
  const id = input.id + "-error";
  let p = document.getElementById(id);
  if (!p) {
    p = el("p", { id, class: "field-error", role: "alert" });
    input.insertAdjacentElement("afterend", p);
  }
  p.textContent = message;
  p.hidden = false;
  const desc = (input.getAttribute("aria-describedby") || "").split(/\s+/).filter(Boolean);
  if (!desc.includes(id)) input.setAttribute("aria-describedby", [...desc, id].join(" "));
}

function clearFormErrors(form) {
  for (const i of form.querySelectorAll("[aria-invalid=true]")) i.removeAttribute("aria-invalid");
  for (const p of form.querySelectorAll(".field-error, .form-error")) { p.hidden = true; p.textContent = ""; }
}

/** Show ``e`` in ``form``: at each input its problem names (``fields``: API field -> input selector), else
 * as one line at the top of the form. Never the page banner; a 401 has already signed the user out. */
function formError(form, e, fields = {}) {
  clearFormErrors(form);
  if (e instanceof ApiError && e.status === 401) return;
  let first = null;
  for (const h of e instanceof ApiError ? problemFields(e) : []) {
    const key = Object.keys(fields).find((k) => h.field === k || h.field.startsWith(k + ".") || h.field.endsWith("." + k));
    const input = key && $(fields[key]);
    if (!input) continue;
    markInvalid(input, h.msg.replace(/^\S+ \[[^\]]*\]: /, "").replace(/^[a-z_.]+: /i, ""));  // "budget [budget]: "
    first = first || input;
  }
  if (first) { first.focus(); return; }
  let box = form.querySelector(".form-error");
  if (!box) { box = el("p", { class: "form-error error", role: "alert" }); form.prepend(box); }
  box.textContent = e instanceof ApiError ? (e.problem.detail || e.message) : String(e && e.message ? e.message : e);
  box.hidden = false;
}

function signedOut(message) {
  sessionStorage.removeItem(KEY_STORE);
  stopPolling();
  state.cache = {};
  showPage("login");
  const err = $("#login-error");
  if (message) { err.textContent = "Signed out: " + message; err.hidden = false; }
}

async function signIn(ev) {
  ev.preventDefault();
  const input = $("#api-key");
  const err = $("#login-error");
  const key = input.value.trim();
  err.hidden = true;
  if (!key) {
    err.textContent = "Enter an API key.";
    err.hidden = false;
    input.setAttribute("aria-invalid", "true");
    input.focus();
    return;
  }
  $("#login-submit").disabled = true;
  try {
    await api("/v1/shards?limit=1", { key });  // any read endpoint checks the key
    sessionStorage.setItem(KEY_STORE, key);
    input.value = "";
    input.removeAttribute("aria-invalid");
    hideAlert();
    if (!location.hash || location.hash === "#/login") location.hash = "#/catalogue";
    else route();
  } catch (e) {
    err.textContent = e.status === 401
      ? "That API key was not accepted: " + (e.problem.detail || "invalid or revoked") + "."
      : "Sign-in failed: " + e.message;
    err.hidden = false;
    input.setAttribute("aria-invalid", "true");
    input.focus();
  } finally {
    $("#login-submit").disabled = false;
  }
}

// ---------------------------------------------------------------------------------------------------
// routing
// ---------------------------------------------------------------------------------------------------
const state = { cache: {}, poll: null, rank: null, manifest: null, jobId: null, runsLoaded: false };
const PAGES = ["login", "catalogue", "ranking", "scene", "embeddings", "selections", "models", "jobs"];

function showPage(name) {
  for (const p of PAGES) $("#page-" + p).hidden = p !== name;
  const signedIn = name !== "login";
  $("#nav").hidden = !signedIn;
  $("#session").hidden = !signedIn;
  const navName = name === "scene" ? "ranking" : name;
  for (const a of document.querySelectorAll("#nav a")) {
    if (a.dataset.page === navName) a.setAttribute("aria-current", "page");
    else a.removeAttribute("aria-current");
  }
  const title = { login: "Sign in", catalogue: "Catalogue", ranking: "Ranked scenarios", scene: "Scenario",
                  embeddings: "Embeddings", selections: "Selections", models: "Models", jobs: "Jobs" }[name];
  document.title = title + " · curator dashboard";
  if (name === "login") $("#api-key").focus();
}

function parseHash() {
  const h = location.hash.replace(/^#\/?/, "");
  const [path, query = ""] = h.split("?");
  const parts = path.split("/").filter(Boolean).map(decodeURIComponent);
  return { parts, params: new URLSearchParams(query) };
}

async function route() {
  stopPolling();
  hideAlert();
  if (!apiKey()) { showPage("login"); return; }
  const { parts, params } = parseHash();
  const page = parts[0] || "catalogue";
  try {
    if (page === "ranking") { showPage("ranking"); await pageRanking(params); }
    else if (page === "scene" && parts[1]) { showPage("scene"); await pageScene(parts[1], params); }
    else if (page === "selections") { showPage("selections"); await pageSelections(params, parts[1]); }
    else if (page === "embeddings") { showPage("embeddings"); await pageEmbeddings(params); }
    else if (page === "models") { showPage("models"); await pageModels(parts[1] ? Number(parts[1]) : null); }
    else if (page === "jobs") { showPage("jobs"); await pageJobs(parts[1] ? Number(parts[1]) : null); }
    else { showPage("catalogue"); await pageCatalogue(); }
  } catch (e) {
    if (!(e instanceof ApiError && e.status === 401)) fail(e);
  }
}

// ---------------------------------------------------------------------------------------------------
// shared data
// ---------------------------------------------------------------------------------------------------
async function shards(refresh = false) {
  if (refresh || !state.cache.shards) state.cache.shards = await listAll("/v1/shards");
  return state.cache.shards;
}

async function runs(refresh = true) {
  if (refresh || !state.cache.runs) state.cache.runs = await listAll("/v1/scoring-runs");
  return state.cache.runs;
}

/** The end of a long URI ("…/zara1-test/"): where shards differ. */
function shortUri(u, max = 44) { return u.length <= max ? u : "…" + u.slice(u.length - max + 1); }

/** A shard's name made unique among the registered shards: the shortest tail of its URI's path that no
 * other shard shares ("zara1-test/shard-00000" when three corpora each have a "shard-00000"). */
function shardLabel(s, all = state.cache.shards || []) {
  const parts = (u) => String(u || "").replace(/^[a-z0-9]+:\/\//i, "").replace(/\.tracks\.parquet$/, "")
    .split("/").filter(Boolean);
  const mine = parts(s.uri);
  const others = all.filter((o) => o.id !== s.id).map((o) => parts(o.uri));
  for (let n = 1; n <= mine.length; n++) {
    const tail = mine.slice(-n).join("/");
    if (!others.some((p) => p.slice(-n).join("/") === tail)) return n === 1 ? s.name : tail;
  }
  return `${s.name} (#${s.id})`;
}

function fillRunSelect(select, runList, selected) {
  const keep = selected || select.value;
  clear(select);
  const usable = runList.slice().reverse();  // newest first
  if (!usable.length) select.append(el("option", { value: "", text: "no scoring runs yet" }));
  for (const r of usable) {
    select.append(el("option", { value: r.id, text: `run ${r.id} · model ${r.model_id} · ${r.status}` +
                                                    ` · ${fmtNum(r.rows)} rows` }));
  }
  if (keep && [...select.options].some((o) => o.value === String(keep))) select.value = String(keep);
  else {
    const done = usable.find((r) => r.status === "succeeded" && r.rows > 0) || usable[0];
    if (done) select.value = String(done.id);
  }
}

function fillSelect(select, values, allLabel, selected) {
  const keep = selected !== undefined ? selected : select.value;
  clear(select);
  select.append(el("option", { value: "", text: allLabel }));
  for (const v of values) select.append(el("option", { value: v.value, text: v.label }));
  if ([...select.options].some((o) => o.value === String(keep))) select.value = String(keep);
}

async function behaviours(run) {
  const k = "beh-" + run;
  if (!state.cache[k]) {
    const mix = await api(`/v1/scoring-runs/${run}/behaviour-mix?top_fraction=1`);
    state.cache[k] = mix.behaviours.map((b) => b.behaviour).filter((b) => b !== "");
  }
  return state.cache[k];
}

// ---------------------------------------------------------------------------------------------------
// catalogue
// ---------------------------------------------------------------------------------------------------
async function pageCatalogue() {
  const [sh, rs] = await Promise.all([shards(true), runs(true)]);
  const tbody = $("#shards-table tbody");
  rowsOrEmpty(tbody, sh.map((s) => el("tr", {},
    td(String(s.id)), td(el("span", { class: "shard-name", title: s.uri, text: shardLabel(s, sh) })),
    td(el("span", { class: "uri", title: s.uri, text: shortUri(s.uri.replace(/\/[^/]*$/, "/")) })), td(s.source),
    tdNum(s.scenario_count), tdNum(s.agent_count), tdNum(s.scored_agent_count),
    el("td", { class: "num", text: fmtBytes(s.bytes) }), td(fmtTime(s.registered_at)))), 9,
  "No shards registered yet (POST /v1/shards).");
  const tot = sh.reduce((a, s) => ({ n: a.n + s.scenario_count, ag: a.ag + s.agent_count, b: a.b + s.bytes }),
                        { n: 0, ag: 0, b: 0 });
  $("#shards-summary").textContent = `${sh.length} shards · ${fmtNum(tot.n)} scenarios · ${fmtNum(tot.ag)} agents` +
    ` · ${fmtBytes(tot.b)}`;

  const rbody = $("#runs-table tbody");
  rowsOrEmpty(rbody, rs.slice().reverse().map((r) => el("tr", {},
    td(String(r.id)), td("model " + r.model_id), td(statusBadge(r.status)),
    el("td", { class: "num", text: `${r.shards_done} / ${r.shard_count}` }), tdNum(r.shards_failed),
    tdNum(r.rows), td(fmtTime(r.created_at)), td(fmtTime(r.finished_at)),
    td(el("button", { type: "button", class: "secondary small", text: "Histogram",
                      "aria-label": `Show the histogram and enrichment of run ${r.id}`,
                      onclick: () => { $("#hist-run").value = String(r.id); updateRunCharts(); } })))), 9,
  "No scoring runs yet.");

  fillRunSelect($("#hist-run"), rs);
  await updateRunCharts();
}

async function updateRunCharts() {
  const run = $("#hist-run").value;
  if (!run) {
    clear($("#histogram")).append(el("p", { class: "muted", text: "No scoring run to plot." }));
    return;
  }
  await Promise.all([drawHistogram(run, $("#hist-field").value), drawMix(run)]);
}

async function drawHistogram(run, field) {
  const fig = clear($("#histogram"));
  fig.append(el("p", { class: "muted", text: "Loading…" }));
  const h = await api(`/v1/scoring-runs/${run}/histogram?field=${encodeURIComponent(field)}&bins=30`);
  clear(fig);
  if (!h.agents) {
    fig.append(el("p", { class: "muted", text: `Run ${run} has no ${field} values yet.` }));
    return;
  }
  const W = 560, H = 260, L = 52, R = 12, T = 12, B = 44;
  const maxC = Math.max(...h.counts);
  const bw = (W - L - R) / h.counts.length;
  const y = (c) => T + (H - T - B) * (1 - c / maxC);
  const label = `Histogram of ${field} over ${h.agents} scored agents of run ${run}, from ${fmtNum(h.min)} ` +
    `to ${fmtNum(h.max)}; the fullest bin holds ${maxC} agents.`;
  const chart = svg("svg", { viewBox: `0 0 ${W} ${H}`, role: "img", "aria-labelledby": "hist-title",
                             class: "histogram", preserveAspectRatio: "xMidYMid meet" });
  chart.append(svg("title", { id: "hist-title" }, label));
  // y grid + ticks
  for (const f of [0, 0.5, 1]) {
    const c = Math.round(maxC * f);
    chart.append(svg("line", { x1: L, x2: W - R, y1: y(c), y2: y(c), class: "grid" }));
    chart.append(svg("text", { x: L - 6, y: y(c) + 4, "text-anchor": "end", class: "tick" }, String(c)));
  }
  h.counts.forEach((c, i) => {
    const rect = svg("rect", { x: L + i * bw + 1, y: y(c), width: Math.max(bw - 2, 1), height: H - B - y(c),
                               class: "bar" });
    rect.append(svg("title", {}, `${fmtNum(h.edges[i])} – ${fmtNum(h.edges[i + 1])}: ${c} agents`));
    chart.append(rect);
  });
  chart.append(svg("line", { x1: L, x2: W - R, y1: H - B, y2: H - B, class: "axis" }));
  const ticks = [0, Math.floor(h.counts.length / 2), h.counts.length];
  for (const i of ticks) {
    chart.append(svg("text", { x: L + i * bw, y: H - B + 16, "text-anchor": "middle", class: "tick" },
                     fmtNum(h.edges[i], 2)));
  }
  chart.append(svg("text", { x: (L + W - R) / 2, y: H - 6, "text-anchor": "middle", class: "axis-label" },
                   field === "u_agent" ? "U_agent" : field));
  chart.append(svg("text", { x: 12, y: (T + H - B) / 2, "text-anchor": "middle", class: "axis-label",
                             transform: `rotate(-90 12 ${(T + H - B) / 2})` }, "agents"));
  fig.append(chart, el("figcaption", { class: "muted", text: `${fmtNum(h.agents)} scored agents` +
    (h.missing ? ` (${fmtNum(h.missing)} without a value)` : "") + ` · run ${run}` }));
}

async function drawMix(run) {
  const pct = Number($("#mix-top").value);
  const tbody = $("#mix-table tbody");
  clearFormErrors($("#mix-form"));
  if (!(pct > 0 && pct <= 100)) { markInvalid($("#mix-top"), "The top fraction must be between 0 and 100 %."); return; }
  const mix = await api(`/v1/scoring-runs/${run}/behaviour-mix?top_fraction=${pct / 100}`);
  $("#mix-summary").textContent = `Top ${pct} % = ${fmtNum(mix.top_agents)} of ${fmtNum(mix.agents)} scored ` +
    `agents of run ${run}, ranked by U_agent. Lift = top share / pool share.`;
  const rows = mix.behaviours.slice().sort((a, b) => (b.lift || 0) - (a.lift || 0)).map((b) => {
    const lift = b.lift === null ? "–" : "×" + b.lift.toFixed(2);
    const cls = b.lift === null ? "" : b.lift >= 1.25 ? "up" : b.lift <= 0.8 ? "down" : "";
    return el("tr", {}, td(b.behaviour || "(none)"), tdNum(b.all), el("td", { class: "num", text: fmtPct(b.share_all) }),
              tdNum(b.top), el("td", { class: "num", text: fmtPct(b.share_top) }),
              el("td", { class: "num lift " + cls, text: lift }));
  });
  rowsOrEmpty(tbody, rows, 6, "No scored agents.");
}

// ---------------------------------------------------------------------------------------------------
// ranking: scenes ordered by their max U_agent = first appearance in the agent ranking (desc)
// ---------------------------------------------------------------------------------------------------
const RANK_FIELDS = { range: "#rank-umin", ranges: "#rank-umin", u_agent: "#rank-umin", agent_type: "#rank-type",
                      has_map: "#rank-map", tag: "#rank-tag", view: "#rank-view", shard: "#rank-shard",
                      behaviour: "#rank-behaviour", run: "#rank-run" };

async function pageRanking(params) {
  const [sh, rs] = await Promise.all([shards(), runs(!state.runsLoaded)]);
  state.runsLoaded = true;
  fillRunSelect($("#rank-run"), rs, params.get("run"));
  fillSelect($("#rank-shard"), sh.map((s) => ({ value: s.id, label: `${s.id} · ${shardLabel(s, sh)}` })), "All shards",
             params.get("shard") || "");
  const sources = [...new Set(sh.map((s) => s.source))].sort();
  fillSelect($("#rank-source"), sources.map((s) => ({ value: s, label: s })), "All sources",
             params.get("source") || "");
  const run = $("#rank-run").value;
  if (run) {
    const beh = await behaviours(run);
    fillSelect($("#rank-behaviour"), beh.map((b) => ({ value: b, label: b })), "All behaviours",
               params.get("behaviour") || "");
  }
  if (params.get("size")) $("#rank-size").value = params.get("size");
  await fillTagsAndViews(params);
  const key = JSON.stringify(rankQuery());
  if (!state.rank || state.rank.key !== key) resetRanking();
  await showRankPage(state.rank.page);
}

/** The tag and saved-view choices (the curation-views API; left empty on a server without it). */
async function fillTagsAndViews(params) {
  const [tags, views] = await Promise.all([listAll("/v1/tags").catch(() => []), listAll("/v1/views").catch(() => [])]);
  state.cache.views = views;
  fillSelect($("#rank-tag"), tags.map((t) => ({ value: t.name, label: `${t.name} (${t.count})` })), "Any scenes",
             params.get("tag") || undefined);
  fillSelect($("#rank-view"), views.map((v) => ({ value: v.id, label: v.name })), "None", params.get("view") || undefined);
}

function rankQuery() {
  return { run: $("#rank-run").value, shard: $("#rank-shard").value, behaviour: $("#rank-behaviour").value,
           source: $("#rank-source").value, size: Number($("#rank-size").value), umin: $("#rank-umin").value.trim(),
           umax: $("#rank-umax").value.trim(), agentType: $("#rank-type").value, hasMap: $("#rank-map").value,
           tag: $("#rank-tag").value, view: $("#rank-view").value };
}

/** The ranking's filters as a saved view's body (ViewFilters + tag). */
function rankViewBody(name) {
  const q = rankQuery();
  const f = {};
  if (q.shard) f.shard = [Number(q.shard)];
  if (q.source) f.source = [q.source];
  if (q.behaviour) f.behaviour = [q.behaviour];
  if (q.agentType) f.agent_type = [q.agentType];
  if (q.hasMap) f.has_map = q.hasMap === "true";
  if (q.umin || q.umax) {
    f.ranges = { u_agent: {} };
    if (q.umin) f.ranges.u_agent.min = Number(q.umin);
    if (q.umax) f.ranges.u_agent.max = Number(q.umax);
  }
  const body = { name, filters: f };
  if (q.tag) body.tag = q.tag;
  return body;
}

async function saveView(ev) {
  ev.preventDefault();
  const form = $("#view-form");
  const name = $("#view-name").value.trim();
  clearFormErrors(form);
  if (!name) { markInvalid($("#view-name"), "Name the view."); $("#view-name").focus(); return; }
  try {
    const v = await api("/v1/views", { method: "POST", body: rankViewBody(name) });
    $("#view-status").textContent = `Saved view “${v.name}” (#${v.id}).`;
    $("#view-name").value = "";
    await fillTagsAndViews(new URLSearchParams({ view: String(v.id), tag: $("#rank-tag").value }));
    $("#rank-view").value = "";
  } catch (e) { formError(form, e, { name: "#view-name", ranges: "#rank-umin", tag: "#rank-tag" }); }
}

function resetRanking() {
  const q = rankQuery();
  // the source filter maps to the shards of that source (agent rows carry a shard id, shards a source)
  let shardIds = q.shard ? [Number(q.shard)] : null;
  if (q.source) {
    const ofSource = (state.cache.shards || []).filter((s) => s.source === q.source).map((s) => s.id);
    shardIds = shardIds ? shardIds.filter((id) => ofSource.includes(id)) : ofSource;
  }
  state.rank = { key: JSON.stringify(q), q, shardIds, pages: [], page: 0, token: null, done: false,
                 seen: new Set(), buffer: [] };
}

function rankUrl(token) {
  const r = state.rank;
  const p = new URLSearchParams({ run: r.q.run, order: "desc", field: "u_agent", limit: "200" });
  for (const id of r.shardIds || []) p.append("shard", id);
  if (r.q.behaviour) p.append("behaviour", r.q.behaviour);
  if (r.q.umin || r.q.umax) p.append("range", `u_agent:${r.q.umin}:${r.q.umax}`);
  if (r.q.agentType) p.append("agent_type", r.q.agentType);
  if (r.q.hasMap) p.append("has_map", r.q.hasMap);
  if (r.q.tag) p.append("tag", r.q.tag);
  if (r.q.view) p.append("view", r.q.view);
  if (token) p.set("page_token", token);
  return "/v1/scores?" + p.toString();
}

async function fillRankPage(n) {
  const r = state.rank;
  while (r.pages.length <= n) {
    if (r.shardIds && r.shardIds.length === 0) { r.done = true; }
    while (r.buffer.length < r.q.size && !r.done) {
      const page = await api(rankUrl(r.token));
      for (const a of page.items) {
        if (r.seen.has(a.scenario_id)) continue;
        r.seen.add(a.scenario_id);
        r.buffer.push(a);
      }
      r.token = page.next_page_token;
      if (!r.token) r.done = true;
    }
    if (!r.buffer.length) break;
    r.pages.push(r.buffer.splice(0, r.q.size));
  }
}

async function showRankPage(n) {
  const r = state.rank;
  const tbody = $("#rank-table tbody");
  if (!r.q.run) {
    rowsOrEmpty(tbody, [], 10, "No scoring run yet: score some shards first.");
    $("#rank-status").textContent = "";
    return;
  }
  $("#rank-status").textContent = "Loading…";
  await fillRankPage(n);
  n = Math.max(0, Math.min(n, r.pages.length - 1));
  r.page = n;
  const shardById = new Map((state.cache.shards || []).map((s) => [s.id, s]));
  const rows = (r.pages[n] || []).map((a, i) => {
    const rank = n * r.q.size + i + 1;
    const sh = shardById.get(a.shard_id);
    const href = `#/scene/${encodeURIComponent(a.scenario_id)}?run=${r.q.run}`;
    return el("tr", {},
      el("td", { class: "num", text: String(rank) }),
      td(el("a", { href, class: "scene-link", dataset: { scenario: a.scenario_id },
                   "aria-label": `Open scenario ${a.scenario_id} (rank ${rank})` }, a.scenario_id)),
      tdNum(a.u_agent), td(`${a.track_id}${a.focal ? " (focal)" : ""}`), td(a.behaviour || "–"),
      tdNum(a.aleatoric), tdNum(a.epistemic), tdNum(a.u_cls),
      td(sh ? `${sh.id} · ${shardLabel(sh)}` : String(a.shard_id)), td(sh ? sh.source : "–"));
  });
  rowsOrEmpty(tbody, rows, 10, "No scored scenarios match these filters.");
  const more = n + 1 < r.pages.length || r.buffer.length > 0 || !r.done;
  $("#rank-prev").disabled = n === 0;
  $("#rank-next").disabled = !more;
  $("#rank-page").textContent = rows.length ? `Page ${n + 1}` + (r.done && !more ? " (last)" : "") : "";
  $("#rank-status").textContent = rows.length
    ? `Scenarios ${n * r.q.size + 1}–${n * r.q.size + rows.length} of run ${r.q.run}` : "";
}

// ---------------------------------------------------------------------------------------------------
// selections
// ---------------------------------------------------------------------------------------------------
const BUDGET_LABELS = { count: ["Number of scenarios", "e.g. 500"], fraction: ["Percent of the pool", "e.g. 25 (%)"],
                        bytes: ["Bytes", "e.g. 200MB, 1.5GB or 1000000"],
                        agents: ["Scored agents to label", "e.g. 1500: a scenario costs its scored agents"] };

function budgetKind() { return document.querySelector("input[name=budget-kind]:checked").value; }

function updateBudgetLabel() {
  const [label, hint] = BUDGET_LABELS[budgetKind()];
  $("#sel-budget-label").textContent = label;
  $("#sel-budget-hint").textContent = hint;
}

function budgetValue() {
  const raw = $("#sel-budget").value.trim();
  const kind = budgetKind();
  if (kind === "count") {
    if (!/^\d+$/.test(raw) || Number(raw) < 1) throw new Error("The budget must be a whole number of scenarios ≥ 1.");
    return Number(raw);
  }
  if (kind === "fraction") {
    const v = Number(raw.replace(/%$/, ""));
    if (!(v > 0 && v <= 100)) throw new Error("The budget must be a percentage in (0, 100].");
    return v + "%";
  }
  if (kind === "agents") {
    if (!/^\d+$/.test(raw) || Number(raw) < 1) throw new Error("The budget must be a whole number of agents ≥ 1.");
    return `${raw} agents`;
  }
  if (!/^\d+(\.\d+)?\s*([kKmMgGtT]i?[bB]?|[bB])?$/.test(raw)) throw new Error("The budget must be a size like 200MB.");
  return raw.replace(/\s+/g, "");
}

async function pageSelections(params, openId) {
  const rs = await runs(true);
  fillRunSelect($("#sel-run"), rs, params.get("run"));
  const run = $("#sel-run").value;
  if (run) {
    const beh = await behaviours(run);
    fillSelect($("#sel-behaviour"), beh.map((b) => ({ value: b, label: b })), "Any behaviour");
  }
  const views = await listAll("/v1/views").catch(() => []);
  fillSelect($("#sel-view"), views.map((v) => ({ value: String(v.id), label: v.name })), "None: the whole run",
             params.get("view") || undefined);
  await listSelections();
  if (openId) await openSelection(Number(openId));
  else if (state.manifest) showManifest(state.manifest);
}

async function listSelections() {
  const sels = await listAll("/v1/selections");
  rowsOrEmpty($("#sel-table tbody"), sels.slice().reverse().map((s) => el("tr", {},
    td(String(s.id)), td(s.scoring_run_id === null ? "–" : String(s.scoring_run_id)), td(s.strategy),
    td(budgetText(s.budget)), tdNum(s.count), el("td", { class: "num", text: fmtBytes(s.bytes) }),
    td(el("code", { title: s.content_sha256, text: s.content_sha256.slice(0, 12) + "…" })), td(fmtTime(s.created_at)),
    td(el("button", { type: "button", class: "secondary small", text: "Open",
                      "aria-label": `Open selection ${s.id}`, onclick: () => openSelection(s.id) })))),
  9, "No selections yet.");
}

function budgetText(b) {
  if (!b) return "–";
  if (b.kind === "fraction") return fmtPct(Number(b.value), 2);
  if (b.kind === "bytes") return fmtBytes(Number(b.value));
  if (b.kind === "agents") return `${b.value} agents`;
  return `${b.value} scenarios`;
}

const SELECTION_FIELDS = { run_id: "#sel-run", run: "#sel-run", strategy: "#sel-strategy", budget: "#sel-budget",
                           seed: "#sel-seed", behaviour: "#sel-behaviour", filters: "#sel-behaviour",
                           view: "#sel-view", view_id: "#sel-view" };

async function createSelection(ev) {
  ev.preventDefault();
  const btn = $("#sel-create");
  let body;
  try {
    body = { run_id: Number($("#sel-run").value), strategy: $("#sel-strategy").value, budget: budgetValue(),
             seed: Number($("#sel-seed").value || 0) };
  } catch (e) {
    clearFormErrors($("#sel-form"));
    markInvalid($("#sel-budget"), e.message);
    $("#sel-budget").focus();
    return;
  }
  clearFormErrors($("#sel-form"));
  if (!body.run_id) { markInvalid($("#sel-run"), "Pick a scoring run first."); $("#sel-run").focus(); return; }
  const beh = $("#sel-behaviour").value;
  const view = $("#sel-view").value;
  if (view && beh) {  // a view's filters are the pool; a second filter here would be ignored silently
    markInvalid($("#sel-behaviour"), "A saved view holds its own filters: clear this or the view.");
    $("#sel-behaviour").focus();
    return;
  }
  if (beh) body.filters = { behaviour: [beh] };
  btn.disabled = true;
  btn.textContent = "Selecting…";
  try {
    const man = await api(view ? `/v1/views/${view}/selections` : "/v1/selections", { method: "POST", body });
    hideAlert();
    state.manifest = man;
    showManifest(man);
    await listSelections();
  } catch (e) {
    formError($("#sel-form"), e, SELECTION_FIELDS);
  } finally {
    btn.disabled = false;
    btn.textContent = "Create selection";
  }
}

async function openSelection(id) {
  try {
    state.manifest = await api(`/v1/selections/${id}`);
    showManifest(state.manifest);
    $("#manifest-h").focus();
  } catch (e) { fail(e); }
}

function showManifest(m) {
  $("#manifest-empty").hidden = true;
  $("#manifest").hidden = false;
  $("#manifest-id").textContent = `#${m.id}` + (m.created === false ? " (an identical selection already existed)" : "") +
    ` · run ${m.scoring_run_id} · model ${m.model_id}`;
  $("#manifest-strategy").textContent = `${m.strategy} · budget ${budgetText(m.budget)} · seed ${m.seed}`;
  const agents = m.counts && m.counts.agents_selected != null ? ` (${fmtNum(m.counts.agents_selected)} scored agents)` : "";
  $("#manifest-count").textContent = fmtNum(m.count) + agents;
  $("#manifest-bytes").textContent = m.bytes === null ? "unknown" : fmtBytes(m.bytes);
  $("#manifest-hash").textContent = m.content_sha256;
  $("#manifest-json").textContent = JSON.stringify(m, null, 2);
  $("#retrain-status").textContent = "";
  $("#manifest-h").setAttribute("tabindex", "-1");
  browseSelection(m).catch(fail);  // browse.js: its scenes, behaviour mix against the pool, export
}

async function downloadIds(format) {
  const m = state.manifest;
  if (!m) return;
  try {
    if (format === "parquet") {
      const res = await api(`/v1/selections/${m.id}/ids?format=parquet`, { raw: true });
      saveBlob(await res.blob(), `selection-${m.id}.parquet`);
    } else {
      const ids = [];
      let token = null;
      do {
        const page = await api(`/v1/selections/${m.id}/ids?limit=1000` +
                               (token ? "&page_token=" + encodeURIComponent(token) : ""));
        ids.push(...page.items);
        token = page.next_page_token;
      } while (token);
      saveBlob(new Blob([ids.join("\n") + "\n"], { type: "text/plain" }), `selection-${m.id}.txt`);
    }
  } catch (e) { fail(e); }
}

async function launchRetrain(ev) {
  ev.preventDefault();
  const m = state.manifest;
  if (!m) return;
  const epochs = Number($("#retrain-epochs").value);
  clearFormErrors($("#retrain-form"));
  if (!(epochs >= 1)) { markInvalid($("#retrain-epochs"), "Epochs must be at least 1."); return; }
  const body = { selection: m.id, epochs };
  if (m.model_id) body.init_model = m.model_id;
  try {
    const res = await api("/v1/training-jobs", { method: "POST", body });
    const st = $("#retrain-status");
    clear(st).append(`Queued ${res.job.kind} job `,
                     el("a", { href: `#/jobs/${res.job.id}`, text: `#${res.job.id}` }),
                     ` from selection ${m.id}` + (m.model_id ? ` (warm start from model ${m.model_id})` : "") + ".");
  } catch (e) { formError($("#retrain-form"), e, { epochs: "#retrain-epochs" }); }
}

// ---------------------------------------------------------------------------------------------------
// wiring
// ---------------------------------------------------------------------------------------------------
function init() {
  $("#login-form").addEventListener("submit", signIn);
  $("#logout").addEventListener("click", () => {
    sessionStorage.removeItem(KEY_STORE);
    state.cache = {};
    state.manifest = null;
    state.rank = null;
    $("#login-error").hidden = true;
    location.hash = "#/login";
    showPage("login");
  });
  $("#alert-close").addEventListener("click", hideAlert);
  $("#hist-run").addEventListener("change", () => updateRunCharts().catch(fail));
  $("#hist-field").addEventListener("change", () => drawHistogram($("#hist-run").value, $("#hist-field").value)
    .catch(fail));
  $("#mix-form").addEventListener("submit", (ev) => { ev.preventDefault(); drawMix($("#hist-run").value).catch(fail); });
  $("#rank-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    try {
      const run = $("#rank-run").value;
      if (run) {
        const beh = await behaviours(run);
        fillSelect($("#rank-behaviour"), beh.map((b) => ({ value: b, label: b })), "All behaviours");
      }
      clearFormErrors($("#rank-form"));
      resetRanking();
      await showRankPage(0);
    } catch (e) {
      $("#rank-status").textContent = "";
      rowsOrEmpty($("#rank-table tbody"), [], 10, "No results: fix the filters above.");
      $("#rank-page").textContent = "";
      $("#rank-prev").disabled = $("#rank-next").disabled = true;
      formError($("#rank-form"), e, RANK_FIELDS);
    }
  });
  $("#view-form").addEventListener("submit", saveView);
  $("#rank-prev").addEventListener("click", () => showRankPage(state.rank.page - 1).catch(fail));
  $("#rank-next").addEventListener("click", () => showRankPage(state.rank.page + 1).catch(fail));
  $("#sel-form").addEventListener("submit", createSelection);
  for (const r of document.querySelectorAll("input[name=budget-kind]")) r.addEventListener("change", updateBudgetLabel);
  $("#sel-run").addEventListener("change", async () => {
    try {
      const beh = await behaviours($("#sel-run").value);
      fillSelect($("#sel-behaviour"), beh.map((b) => ({ value: b, label: b })), "Any behaviour");
    } catch (e) { fail(e); }
  });
  $("#ids-parquet").addEventListener("click", () => downloadIds("parquet"));
  $("#ids-text").addEventListener("click", () => downloadIds("text"));
  $("#retrain-form").addEventListener("submit", launchRetrain);
  $("#jobs-status").addEventListener("change", () => pollJobs());
  window.addEventListener("hashchange", route);
  document.addEventListener("visibilitychange", () => {
    if (!document.hidden && !$("#page-jobs").hidden) pollJobs();
  });
  route();
}

document.addEventListener("DOMContentLoaded", init);
