/* curator dashboard: browsing one selection (on the selections page, under its manifest): its scenes in
 * selection order with their scores (GET /v1/selections/{id}/scenes), the behaviour mix of its scenes'
 * agents against the pool it was chosen from (GET /v1/selections/{id}/summary), and the export of the
 * training manifest (GET /v1/selections/{id}/export?format=csv|jsonl|parquet).
 * Uses the helpers of app.js.
 */
"use strict";

const SCENES_PER_PAGE = 20;
const browse = { id: null, run: null, tokens: [null], page: 0 };

async function browseSelection(m) {
  const card = $("#sel-browse");
  card.hidden = false;
  if (browse.id !== m.id) {
    Object.assign(browse, { id: m.id, run: m.scoring_run_id, tokens: [null], page: 0 });
    $("#sel-dedup-status").textContent = "";
  }
  $("#sel-browse-h").textContent = `Selection #${m.id}: its scenes`;
  await shards();  // their names in the scene list
  const [summary] = await Promise.all([api(`/v1/selections/${m.id}/summary`), showSelectedScenes(0)]);
  if (browse.id !== m.id) return;
  showSelectionSummary(summary);
}

function showSelectionSummary(s) {
  const p = clear($("#sel-browse-summary"));
  if (s.pool_scenarios === null) {
    p.append(`${fmtNum(s.selected_scenarios)} scenarios; no scoring run recorded, so no pool to compare with.`);
  } else {
    const share = s.pool_scenarios ? s.selected_scenarios / s.pool_scenarios : 0;
    p.append(el("strong", { id: "sel-browse-count", text: fmtNum(s.selected_scenarios) }), " of a pool of ",
             el("strong", { id: "sel-browse-pool", text: fmtNum(s.pool_scenarios) }),
             ` scenarios (${fmtPct(share)}) of run ${s.run}, by ${s.strategy}; ${fmtNum(s.selected_agents)} of ` +
             `${fmtNum(s.pool_agents)} agents. Scenes are scored by the ${s.agg} of ${s.score_field} over their agents.`);
  }
  $("#sel-scenes-score").textContent = s.score_field ? `${s.agg} ${s.score_field}` : "Score";
  const rows = s.behaviours.slice().sort((a, b) => (b.lift || 0) - (a.lift || 0)).map((b) => {
    const cls = b.lift === null ? "" : b.lift >= 1.25 ? "up" : b.lift <= 0.8 ? "down" : "";
    return el("tr", { dataset: { behaviour: b.behaviour } }, td(b.behaviour || "(none)"), tdNum(b.pool),
              el("td", { class: "num", text: fmtPct(b.share_pool) }), tdNum(b.selected),
              el("td", { class: "num", text: fmtPct(b.share_selected) }),
              el("td", { class: "num lift " + cls, text: b.lift === null ? "–" : "×" + b.lift.toFixed(2) }));
  });
  rowsOrEmpty($("#sel-mix tbody"), rows, 6, "No scored agents to compare.");
}

async function showSelectedScenes(n) {
  const id = browse.id;
  const token = browse.tokens[n];
  const page = await api(`/v1/selections/${id}/scenes?limit=${SCENES_PER_PAGE}` +
                         (token ? "&page_token=" + encodeURIComponent(token) : ""));
  if (browse.id !== id) return;
  browse.page = n;
  browse.tokens[n + 1] = page.next_page_token;
  const shardById = new Map((state.cache.shards || []).map((s) => [s.id, s]));
  const rows = page.items.map((it) => {
    const sh = shardById.get(it.shard_id);
    const link = browse.run === null ? it.scenario_id
      : el("a", { href: `#/scene/${encodeURIComponent(it.scenario_id)}?run=${browse.run}`, class: "scene-link",
                  "aria-label": `Open scenario ${it.scenario_id} (selection rank ${it.rank})` }, it.scenario_id);
    return el("tr", {}, el("td", { class: "num", text: String(it.rank) }), td(link), tdNum(it.score), tdNum(it.agents),
              td(sh ? shardLabel(sh) : it.shard_id === null ? "–" : String(it.shard_id)), td(it.source || "–"));
  });
  rowsOrEmpty($("#sel-scenes tbody"), rows, 6, "This selection has no scenes.");
  const first = n * SCENES_PER_PAGE + 1;
  $("#sel-scenes-page").textContent = page.items.length
    ? `${first}–${first + page.items.length - 1} of ${fmtNum(page.count)}` : "";
  $("#sel-scenes-prev").disabled = n === 0;
  $("#sel-scenes-next").disabled = !page.next_page_token;
}

async function exportSelection(format) {
  const id = browse.id;
  if (!id) return;
  try {
    const res = await api(`/v1/selections/${id}/export?format=${format}`, { raw: true });
    saveBlob(await res.blob(), `selection-${id}.${format}`);
  } catch (e) { fail(e); }
}

/** A copy of the selection without its near-duplicates (POST /v1/scoring-runs/{run}/duplicates/selections). */
async function dedupSelection() {
  const id = browse.id;
  const out = $("#sel-dedup-status");
  if (!id || browse.run === null) { out.textContent = "This selection has no scoring run to compare scenes in."; return; }
  out.textContent = "Looking for near-duplicates…";
  try {
    const r = await api(`/v1/scoring-runs/${browse.run}/duplicates/selections`, { method: "POST", body: { selection_id: id } });
    clear(out).append(`${r.dropped} near-duplicates dropped: `,
                      el("a", { href: `#/selections/${r.selection_id}`, text: `selection #${r.selection_id}` }),
                      ` (${fmtNum(r.count)} scenes)` + (r.created ? "." : ", which already existed."));
    await listSelections();
  } catch (e) {
    out.textContent = "";
    if (!(e instanceof ApiError && e.status === 401)) out.textContent = "Not deduplicated: " + (e.problem.detail || e.message);
  }
}

function initBrowse() {
  $("#sel-dedup").addEventListener("click", () => dedupSelection());
  $("#sel-scenes-prev").addEventListener("click", () => showSelectedScenes(browse.page - 1).catch(fail));
  $("#sel-scenes-next").addEventListener("click", () => showSelectedScenes(browse.page + 1).catch(fail));
  for (const b of document.querySelectorAll("#sel-browse button[data-format]")) {
    b.addEventListener("click", () => exportSelection(b.dataset.format));
  }
}

document.addEventListener("DOMContentLoaded", initBrowse);
