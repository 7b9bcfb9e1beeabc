/* curator dashboard: the jobs page (#/jobs[/<id>]): the list with live progress (polled every POLL_MS),
 * cancel, one job's detail (its one-line failure reason, log tail, result) and its report files
 * (Markdown tables and PNGs, rendered safely). Uses the helpers of app.js.
 */
"use strict";

// ---------------------------------------------------------------------------------------------------
// jobs
// ---------------------------------------------------------------------------------------------------
function stopPolling() {
  if (state.poll) clearTimeout(state.poll);
  state.poll = null;
}

async function pageJobs(jobId) {
  state.jobId = jobId;
  $("#job-detail").hidden = !jobId;
  state.reportFor = null;
  await pollJobs();
}

async function pollJobs() {
  stopPolling();
  const gen = (state.pollGen = (state.pollGen || 0) + 1);
  try {
    await refreshJobs();
  } catch (e) {
    if (e instanceof ApiError && e.status === 401) return;
    fail(e);
  }
  if (gen === state.pollGen && !$("#page-jobs").hidden && apiKey()) state.poll = setTimeout(pollJobs, POLL_MS);
}

function progressCell(j) {
  const pct = Math.round(100 * (j.progress || 0));
  const id = `job-progress-${j.id}`;
  return el("td", { class: "progress-col" },
    el("div", { class: "progress-line" },
      el("progress", { id, max: "100", value: String(pct), "aria-label": `Job ${j.id} progress` }),
      el("span", { class: "pct", dataset: { testid: "progress-text" }, text: pct + " %" })));
}

async function refreshJobs() {
  const status = $("#jobs-status").value;
  // the list and the open job in one round, so both show the same moment
  const [page, detail] = await Promise.all([api("/v1/jobs?limit=50" + (status ? "&status=" + status : "")),
                                            state.jobId ? api(`/v1/jobs/${state.jobId}`) : null]);
  const tbody = $("#jobs-table tbody");
  rowsOrEmpty(tbody, page.items.map((j) => {
    const live = j.status === "queued" || j.status === "running";
    return el("tr", { dataset: { job: j.id, status: j.status }, class: j.id === state.jobId ? "selected" : "" },
      td(el("a", { href: `#/jobs/${j.id}`, text: `#${j.id}`, "aria-label": `Details of job ${j.id}` })),
      td(j.kind), td(statusBadge(j.status + (j.cancel_requested && live ? " (cancelling)" : ""))), progressCell(j),
      td(el("span", { class: "message", title: j.error || j.message || "",
                      text: j.error ? "failed: " + oneLine(j.error) : j.message || "" })),
      td(fmtTime(j.created_at)),
      td(live ? el("button", { type: "button", class: "danger small", text: "Cancel", disabled: j.cancel_requested,
                               "aria-label": `Cancel job ${j.id}`, onclick: (ev) => cancelJob(j.id, ev.target) }) : ""));
  }), 7, "No jobs.");
  $("#jobs-updated").textContent = "Updated " + new Date().toLocaleTimeString("en-GB");
  if (detail) await showJobDetail(detail);
}

/** A job error as one line: the API gives one; an older job's traceback shows its last line (the exception). */
function oneLine(text) {
  const lines = String(text || "").split(/\r?\n/).map((l) => l.trim()).filter(Boolean);
  if (!lines.length) return "";
  return lines[0].startsWith("Traceback") ? lines[lines.length - 1] : lines[0];
}

async function cancelJob(id, button) {
  button.disabled = true;
  try {
    await api(`/v1/jobs/${id}/cancel`, { method: "POST" });
    await pollJobs();
  } catch (e) {
    if (!(e instanceof ApiError && e.status === 401)) fail(e);
    button.disabled = false;
  }
}

async function showJobDetail(j) {
  $("#job-detail").hidden = false;
  $("#job-h").textContent = `Job #${j.id} · ${j.kind}`;
  clear($("#job-status")).append(statusBadge(j.status));
  const pct = Math.round(100 * (j.progress || 0));
  clear($("#job-progress")).append(el("progress", { max: "100", value: String(pct), "aria-label": "Progress" }),
                                   " " + pct + " %");
  $("#job-message").textContent = j.message || "–";
  $("#job-attempts").textContent = `${j.attempts} of ${j.max_attempts}`;
  $("#job-times").textContent = `${fmtTime(j.started_at)} / ${fmtTime(j.finished_at)}`;
  const err = $("#job-error");
  err.hidden = !j.error;
  err.textContent = j.error ? (j.status === "failed" ? "Failed: " : "Error: ") + oneLine(j.error) : "";
  const log = $("#job-log");
  const atBottom = log.scrollTop + log.clientHeight >= log.scrollHeight - 4;
  log.textContent = j.log_tail || "(empty)";
  if (atBottom) log.scrollTop = log.scrollHeight;
  $("#job-result").textContent = j.result ? JSON.stringify(j.result, null, 2)
    : { failed: "No result: the job failed (the reason is above).", cancelled: "No result: the job was cancelled.",
        succeeded: "The job returned no result." }[j.status] || "(none yet)";
  await showRunStatus(j);
  if (j.result && j.result.report_dir && state.reportFor !== j.id) {
    state.reportFor = j.id;
    await showReport(j.id);
  } else if (!(j.result && j.result.report_dir)) {
    $("#job-report").hidden = true;
  }
}

const RUN_STATUS_MS = 10000;

/** An experiment job's run, seed by seed: each row done (epochs, kept validation minFDE), in flight or
 * waiting (GET /v1/experiments/{id}/status; 409 before the run has started: nothing to show yet). */
async function showRunStatus(j) {
  const section = $("#job-run");
  if (j.kind !== "importance-sampling") { section.hidden = true; return; }
  // the run changes once an epoch: read it every RUN_STATUS_MS, and at once for another job or a new status
  const key = `${j.id}:${j.status}`;
  if (state.runStatusKey === key && Date.now() - state.runStatusAt < RUN_STATUS_MS) return;
  state.runStatusKey = key;
  state.runStatusAt = Date.now();
  let st;
  try {
    st = await api(`/v1/experiments/${j.id}/status`);
  } catch (e) {
    if (e instanceof ApiError && e.status === 409) { section.hidden = true; return; }
    throw e;
  }
  section.hidden = false;
  const t = st.trainings;
  const left = st.left && t["in flight"] + t.waiting > 0
    ? `; about ${fmtNum(st.left.wall_hours, 1)} h to go (rough: each row as its finished peers took)` : "";
  $("#job-run-summary").textContent = `${t.done} trainings done, ${t["in flight"]} in flight, ${t.waiting} waiting` +
    `${left} (cells: epochs · kept validation minFDE; test figures are in the report)`;
  const cell = (r) => {
    const text = r.state === "waiting" ? "–"
      : `${r.state === "in flight" ? "▶ " : ""}${r.epochs ?? "?"} ep` + (r.val_minFDE == null ? "" : ` · ${fmtNum(r.val_minFDE)}`);
    return el("td", { class: "num", dataset: { state: r.state }, title: r.state, text });
  };
  const table = el("table", { class: "report-table", id: "job-run-table" },
    el("thead", {}, el("tr", {}, el("th", { scope: "col", text: "row" }),
                       st.seeds.map((p) => el("th", { scope: "col", text: `seed ${p.seed}` })))),
    el("tbody", {}, st.seeds[0].rows.map((r, i) => el("tr", { dataset: { row: r.row } },
      el("th", { scope: "row", text: r.row }), st.seeds.map((p) => cell(p.rows[i]))))));
  clear($("#job-run-body")).append(el("div", { class: "table-wrap", tabindex: "0", role: "region",
                                               "aria-label": "Run status" }, table));
}

async function reportFigure(jobId, name, caption) {
  const url = await artifactBlobUrl(jobId, name);
  return el("figure", { class: "report-figure" },
    el("a", { href: url, target: "_blank", rel: "noopener", title: `Open ${name} at full size` },
       el("img", { src: url, alt: caption })),
    el("figcaption", { text: caption }));
}

async function artifactBlobUrl(jobId, name) {
  const res = await api(`/v1/jobs/${jobId}/artifacts/${encodeURIComponent(name)}`, { raw: true });
  return URL.createObjectURL(await res.blob());
}

async function showReport(jobId) {
  const list = await api(`/v1/jobs/${jobId}/artifacts`);
  const section = $("#job-report");
  const files = clear($("#report-files"));
  const body = clear($("#report-body"));
  section.hidden = false;
  if (!list.items.length) {
    body.append(el("p", { class: "muted", text: "The job's report directory has no files to show." }));
    return;
  }
  const byName = new Map(list.items.map((a) => [a.name, a]));
  for (const a of list.items) {
    files.append(el("li", {}, el("button", {
      type: "button", class: "link", text: `${a.name} (${fmtBytes(a.bytes)})`,
      "aria-label": `Download ${a.name}`,
      onclick: async () => {
        try { saveBlob(await (await api(a.url, { raw: true })).blob(), a.name); } catch (e) { fail(e); }
      } })));
  }
  const mdName = byName.has("report.md") ? "report.md" : byName.has("table.md") ? "table.md" : null;
  const shown = new Set();
  if (mdName) {
    const text = await (await api(byName.get(mdName).url, { raw: true })).text();
    await renderMarkdown(text, body, jobId, byName, shown);
  }
  const pngs = list.items.filter((a) => a.name.endsWith(".png") && !shown.has(a.name));
  for (const a of pngs) {
    body.append(await reportFigure(jobId, a.name, a.name));
  }
}

/** A small, safe Markdown subset (headings, paragraphs, lists, tables, images, `code`, **bold**). */
async function renderMarkdown(text, root, jobId, byName, shown) {
  const lines = text.split(/\r?\n/);
  let i = 0;
  const inline = (s) => {
    const out = [];
    const re = /(`[^`]+`|\*\*[^*]+\*\*|\[[^\]]+\]\([^)\s]+\))/g;
    let last = 0, m;
    while ((m = re.exec(s))) {
      if (m.index > last) out.push(s.slice(last, m.index));
      const t = m[0];
      if (t.startsWith("`")) out.push(el("code", { text: t.slice(1, -1) }));
      else if (t.startsWith("[")) out.push(el("span", { class: "ref", text: t.slice(1, t.indexOf("](")) }));
      else out.push(el("strong", { text: t.slice(2, -2) }));
      last = m.index + t.length;
    }
    if (last < s.length) out.push(s.slice(last));
    return out;
  };
  const cells = (line) => line.trim().replace(/^\|/, "").replace(/\|$/, "").split("|").map((c) => c.trim());
  while (i < lines.length) {
    const line = lines[i];
    if (!line.trim()) { i++; continue; }
    const hm = /^(#{1,6})\s+(.*)$/.exec(line);
    const im = /^!\[([^\]]*)\]\(([^)\s]+)\)\s*$/.exec(line.trim());
    if (hm) {
      const level = Math.min(6, hm[1].length + 3);  // the report sits under an h3
      root.append(el("h" + Math.min(level, 6), {}, inline(hm[2])));
      i++;
    } else if (im) {
      const name = im[2];
      if (byName.has(name) && name.endsWith(".png")) {
        shown.add(name);
        root.append(await reportFigure(jobId, name, im[1] || name));
      }
      i++;
    } else if (line.trim().startsWith("|")) {
      const block = [];
      while (i < lines.length && lines[i].trim().startsWith("|")) block.push(lines[i++]);
      const head = cells(block[0]);
      const rest = block.slice(1).filter((l) => !/^\|?\s*:?-{2,}/.test(l.trim().replace(/^\|/, "")));
      const table = el("table", { class: "report-table" },
        el("thead", {}, el("tr", {}, head.map((c) => el("th", { scope: "col" }, inline(c))))),
        el("tbody", {}, rest.map((l) => el("tr", {}, cells(l).map((c) => el("td", {}, inline(c)))))));
      root.append(el("div", { class: "table-wrap", tabindex: "0", role: "region", "aria-label": "Report table" },
                     table));
    } else if (/^\s*[-*]\s+/.test(line)) {
      const ul = el("ul");
      while (i < lines.length && /^\s*[-*]\s+/.test(lines[i])) {
        ul.append(el("li", {}, inline(lines[i].replace(/^\s*[-*]\s+/, ""))));
        i++;
      }
      root.append(ul);
    } else {
      const para = [];
      while (i < lines.length && lines[i].trim() && !/^(#|\||!\[|\s*[-*]\s)/.test(lines[i])) para.push(lines[i++]);
      if (!para.length) { para.push(lines[i++]); }
      root.append(el("p", {}, inline(para.join(" "))));
    }
  }
}
