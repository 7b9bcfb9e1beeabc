/* curator dashboard: the models page (#/models[/<id>]): the registry, the lineage tree (parent_id), one
 * model's stages and events, promote / archive / rollback (shown to admin keys only; the reason is
 * recorded), and the models' metrics side by side. Uses the helpers of app.js.
 */
"use strict";

const models = { list: [], open: null, compare: new Set(), admin: null };

/** Whether the signed-in key is an admin key (GET /v1/keys answers admins only); asked once a session. */
async function isAdmin() {
  if (state.cache.admin === undefined) {
    try { await api("/v1/keys"); state.cache.admin = true; } catch (e) {
      if (e instanceof ApiError && e.status === 403) state.cache.admin = false;
      else throw e;
    }
  }
  return state.cache.admin;
}

async function pageModels(openId) {
  const [list, admin] = await Promise.all([listAll("/v1/models"), isAdmin()]);
  models.list = list;
  models.admin = admin;
  $("#models-scope").textContent = admin
    ? "Signed in with an admin key: you can promote, archive and roll back models."
    : "Promote, archive and roll back need an admin key; this key can browse.";
  const prod = list.find((m) => m.stage === "production");
  if (!models.compare.size && prod) models.compare.add(prod.id);
  fillRegistry(list);
  drawLineage(list);
  const id = openId || (models.open && list.some((m) => m.id === models.open) ? models.open : null);
  if (id) await openModel(id);
  else $("#model-detail").hidden = true;
  drawGate();
}

function fillRegistry(list) {
  rowsOrEmpty($("#models-table tbody"), list.slice().reverse().map((m) => el("tr",
    { dataset: { model: m.id }, class: m.id === models.open ? "selected" : "" },
    td(el("input", { type: "checkbox", "aria-label": `Compare model ${m.id}`, checked: models.compare.has(m.id),
                     onchange: (ev) => { if (ev.target.checked) models.compare.add(m.id); else models.compare.delete(m.id);
                                         drawGate(); } })),
    td(el("a", { href: `#/models/${m.id}`, text: `#${m.id}`, "aria-label": `Open model ${m.id}` })),
    td(m.head), td(statusBadge(m.stage)), td(m.parent_id === null ? "–" : `#${m.parent_id}`),
    td(m.training_selection_id === null ? "–" : el("a", { href: `#/selections/${m.training_selection_id}`,
                                                          text: `selection ${m.training_selection_id}` })),
    td(fmtTime(m.created_at)))), 7, "No models registered yet (train one, or POST /v1/models/reference).");
}

/** The warm-start tree: roots are models without a (known) parent; children sorted by id. */
function drawLineage(list) {
  const ids = new Set(list.map((m) => m.id));
  const kids = new Map();
  for (const m of list) {
    const p = m.parent_id !== null && ids.has(m.parent_id) ? m.parent_id : null;
    if (!kids.has(p)) kids.set(p, []);
    kids.get(p).push(m);
  }
  const node = (m, depth) => {
    const li = el("li", { dataset: { model: m.id } },
      el("a", { href: `#/models/${m.id}`, text: `model #${m.id}`, class: m.id === models.open ? "current" : "" }), " ",
      statusBadge(m.stage), el("span", { class: "muted", text: ` ${m.head}` +
        (m.training_selection_id !== null ? ` · trained on selection ${m.training_selection_id}` : "") }));
    const children = (kids.get(m.id) || []).sort((a, b) => a.id - b.id);
    if (children.length && depth < 50) li.append(el("ul", {}, children.map((c) => node(c, depth + 1))));
    return li;
  };
  const roots = (kids.get(null) || []).sort((a, b) => a.id - b.id);
  const tree = clear($("#lineage-tree"));
  if (!roots.length) tree.append(el("li", { class: "muted", text: "No models yet." }));
  else tree.append(...roots.map((r) => node(r, 0)));
}

async function openModel(id) {
  const [m, events] = await Promise.all([api(`/v1/models/${id}`), api(`/v1/models/${id}/events`)]);
  models.open = id;
  for (const tr of document.querySelectorAll("#models-table tbody tr")) {
    tr.classList.toggle("selected", Number(tr.dataset.model) === id);
  }
  const card = $("#model-detail");
  card.hidden = false;
  $("#model-h").textContent = `Model #${m.id}`;
  clear($("#model-stage")).append(statusBadge(m.stage));
  $("#model-head").textContent = m.head;
  $("#model-uri").textContent = m.uri;
  const lin = clear($("#model-lineage"));
  if (!m.lineage.length) lin.append("a root model (trained from scratch)");
  m.lineage.forEach((p, i) => {
    if (i) lin.append(" ← ");
    lin.append(el("a", { href: `#/models/${p.id}`, text: `#${p.id}` }), ` (${p.stage})`);
  });
  if (m.lineage.length) lin.prepend(`#${m.id} ← `);
  const sel = clear($("#model-selection"));
  if (m.training_selection) {
    const s = m.training_selection;
    sel.append(el("a", { href: `#/selections/${s.id}`, text: `selection ${s.id}` }),
               ` · ${s.strategy} · ${fmtNum(s.count)} scenarios`);
  } else sel.append("the whole training corpus");
  rowsOrEmpty($("#model-events tbody"), events.items.map((e) => el("tr", {},
    td(fmtTime(e.created_at)), td(e.from_stage || "–"), td(statusBadge(e.to_stage)),
    el("td", { class: "wrap", text: e.reason }), td(e.actor || "–"))), 5, "No stage changes yet.");
  $("#model-admin").hidden = !models.admin;
  $("#promote").disabled = m.stage === "production";
  $("#archive-model").disabled = m.stage === "archived";
  $("#rollback").disabled = !models.list.some((x) => x.stage === "production");
  drawLineage(models.list);
}

/** numeric leaves of a metrics object, as "best.minFDE" -> value */
function flatMetrics(obj, prefix = "", out = {}) {
  for (const [k, v] of Object.entries(obj || {})) {
    const key = prefix ? `${prefix}.${k}` : k;
    if (typeof v === "number" && Number.isFinite(v)) out[key] = v;
    else if (v && typeof v === "object" && !Array.isArray(v)) flatMetrics(v, key, out);
  }
  return out;
}

/** Metrics with the same decimals down a column (JSON's 1.0 arrives as the integer 1). */
function fmtMetric(v) { return Math.abs(v) >= 1e4 ? fmtNum(Math.round(v)) : v.toFixed(3); }

function drawGate() {
  const chosen = models.list.filter((m) => models.compare.has(m.id))
    .sort((a, b) => (b.stage === "production") - (a.stage === "production") || a.id - b.id);
  const head = clear($("#gate-table thead tr"));
  const body = $("#gate-table tbody");
  if (!chosen.length) {
    rowsOrEmpty(body, [], 1, "Tick models in the registry to compare their metrics.");
    return;
  }
  const flat = chosen.map((m) => flatMetrics(m.metrics));
  const keys = [...new Set(flat.flatMap((f) => Object.keys(f)))].sort();
  head.append(el("th", { scope: "col", text: "Metric" }),
              ...chosen.map((m) => el("th", { scope: "col", class: "num" }, `#${m.id} `, statusBadge(m.stage))));
  const rows = keys.map((k) => el("tr", { dataset: { metric: k } }, el("th", { scope: "row", text: k }),
    ...flat.map((f, i) => {
      const v = f[k];
      const ref = flat[0][k];
      const diff = i > 0 && v !== undefined && ref !== undefined ? v - ref : null;
      return el("td", { class: "num" }, v === undefined ? "–" : fmtMetric(v),
                diff === null ? "" : el("span", { class: "delta", text: ` (${diff >= 0 ? "+" : ""}${fmtMetric(diff)})` }));
    })));
  rowsOrEmpty(body, rows, chosen.length + 1, "These models recorded no metrics.");
}

async function changeStage(action) {
  const form = $("#stage-form");
  const reason = $("#stage-reason").value.trim();
  clearFormErrors(form);
  if (!reason) { markInvalid($("#stage-reason"), "Say why: the reason is recorded with the change."); $("#stage-reason").focus(); return; }
  const id = models.open;
  const path = action === "rollback" ? "/v1/models/rollback" : `/v1/models/${id}/${action}`;
  try {
    const m = await api(path, { method: "POST", body: { reason } });
    $("#stage-reason").value = "";
    $("#stage-status").textContent = action === "rollback" ? `Rolled back: model #${m.id} is in production again.`
      : `Model #${m.id} is now ${m.stage}.`;
    await pageModels(action === "rollback" ? m.id : id);
  } catch (e) { formError(form, e, { reason: "#stage-reason" }); }
}

function initModels() {
  $("#stage-form").addEventListener("submit", (ev) => { ev.preventDefault(); changeStage("promote"); });
  $("#archive-model").addEventListener("click", () => changeStage("archive"));
  $("#rollback").addEventListener("click", () => changeStage("rollback"));
}

document.addEventListener("DOMContentLoaded", initModels);
