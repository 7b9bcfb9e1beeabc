"""The report of a run: Table II and the paired differences as Markdown, plain-language findings
computed from the numbers, the learning-curve and behaviour-mix plots, and the files
``results.json``, ``table.md``, ``report.md`` and the PNGs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from curator.experiment.config import METRIC_LABELS, STRATEGY_NAMES, TABLE_METRICS, ExperimentConfig
from curator.experiment.report_sections import (efficiency_lines, fmt_ci, group_lines, group_paired_lines,
                                                location_mix_lines, summary_markdown, temperature_lines,
                                                validation_per_seed_lines)
from curator.experiment.results import lr_halved_epoch, row_specs
from curator.experiment.statistics import paired_ci
from curator.plots import pyplot
from curator.select import CANDIDATE_FACTOR
from storage.uri import atomic_write_bytes, atomic_write_json


# ---------------------------------------------------------------------------------------------
# tables
# ---------------------------------------------------------------------------------------------
def _fmt(ms: dict, digits: int = 3) -> str:
    if ms.get("mean") is None:
        return "n/a"
    return f"{ms['mean']:.{digits}f} ± {ms['std']:.{digits}f}"


def _table_head(first: str) -> list[str]:
    cols = TABLE_METRICS
    return [f"| {first} | " + " | ".join(METRIC_LABELS.get(c, c) for c in cols) + " |", "|" + "---|" * (len(cols) + 1)]


def table_markdown(results: dict) -> str:
    """Table II: every row's test metrics, mean ± std over seeds."""
    lines = _table_head("row")
    for label in results["row_order"]:
        ms = results["rows"][label]["metrics"]
        lines.append(f"| {label} | " + " | ".join(_fmt(ms[c]) for c in TABLE_METRICS) + " |")
    return "\n".join(lines) + "\n"


def paired_markdown(results: dict, ref: str = "vs Random") -> str:
    """Every row minus the reference row ``ref`` ("vs Random", "vs Base"): mean [95 % t interval]."""
    block = results["paired"].get(ref)
    if not block:
        return ""
    lines = _table_head(f"row − {ref[3:]}")
    for label in results["row_order"]:
        if label in block:
            lines.append(f"| {label} | " + " | ".join(fmt_ci(block[label][c]) for c in TABLE_METRICS) + " |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------
# findings
# ---------------------------------------------------------------------------------------------
def _verdict(c: dict) -> str:
    if c.get("ci_low") is None:
        return "one seed: no interval"
    if c["ci_high"] < 0:
        return "lower (better), the 95 % CI excludes 0"
    if c["ci_low"] > 0:
        return "higher (worse), the 95 % CI excludes 0"
    return "not distinguishable (the 95 % CI contains 0)"


def _vs_random(results: dict) -> list[str]:
    vr = results["paired"].get("vs Random", {})
    out = []
    for label in results["row_order"]:
        if label in vr and not label.startswith("Base"):
            c = vr[label]["minADE"]
            out.append(f"{label} vs Random, minADE: {fmt_ci(c)} m — {_verdict(c)}; minFDE: "
                       f"{fmt_ci(vr[label]['minFDE'])} m — {_verdict(vr[label]['minFDE'])}.")
    return out


def _headline_row(results: dict, strategy: str) -> str | None:
    """The label of ``strategy``'s row at the headline budget (what Base and Full are paired at)."""
    cfg = ExperimentConfig.from_dict(results["config"])
    if strategy not in cfg.strategies:
        return None
    return next(s["label"] for s in row_specs(cfg) if s["strategy"] == strategy and s["budget"] == cfg.headline_budget)


def _vs_full(results: dict) -> list[str]:
    """Uncertainty against each Full row, and the value of data: each Full row against the Base."""
    out = []
    full_labels = [lb for lb in results["row_order"] if lb.startswith("Full")]
    unc = _headline_row(results, "uncertainty")
    if unc and full_labels:
        for fl in full_labels:
            c = paired_ci(results["rows"][unc]["metrics"]["minADE"]["values"],
                          results["rows"][fl]["metrics"]["minADE"]["values"])
            out.append(f"{unc} vs {fl}, minADE: {fmt_ci(c)} m — {_verdict(c)}.")
    vb = results["paired"].get("vs Base", {})
    for fl in full_labels:
        if fl in vb:
            c = vb[fl]["minADE"]
            if c.get("ci_high") is None:
                tail = ""
            elif c["ci_high"] < 0:
                tail = " More labelled data helps, so which scenarios are added can matter."
            else:
                tail = (" With these seeds even the whole pool's gain over the Base is not resolved, so a difference "
                        "between two choices of a smaller added budget (a smaller effect) cannot be resolved either.")
            times = 1.0 / results["config"]["seed_fraction"]
            out.append(f"Value of data: {fl} vs Base ({times:.2g}x the labelled data), minADE {fmt_ci(c)} m — "
                       f"{_verdict(c)}." + tail)
    return out


def _investigation_findings(results: dict) -> list[str]:
    cfg, inv = results["config"], results["investigation"]
    out = []
    rho = inv["spearman_u_minADE_agent"]["mean"]
    rho_s = inv["spearman_u_minADE_scenario"]["mean"]
    if rho is not None:
        strength = "strong" if rho >= 0.6 else "moderate" if rho >= 0.35 else "weak"
        out.append(f"U vs error on the pool (Base model): Spearman {rho:.2f} per agent, "
                   f"{rho_s:.2f} per scenario ({cfg['agg']}) — a {strength} rank correlation.")
    for key, name in (("spearman_u_top_minADE_agent", "u_top (the U strategies' ranking signal)"),
                      ("spearman_novelty_minADE_agent", "novelty")):
        v = (inv.get(key) or {}).get("mean")
        if v is not None:
            out.append(f"{name} vs error on the pool: Spearman {v:.2f} per agent.")
    nl = inv.get("new_location")
    if nl:
        parts = [f"{f} {_fmt(a['agent'], 2)} per agent, {_fmt(a['scenario'], 2)} per scenario"
                 for f, a in nl["auroc"].items()]
        out.append(f"Telling the pool's scenes from locations the seed split never saw ({', '.join(nl['locations'])}) "
                   f"from the rest, AUROC: " + "; ".join(parts) + f" (scenario score: {cfg['agg']} over its scored "
                   f"agents; {_fmt(nl['agents_per_scenario']['new'], 1)} of them per new-location scene, "
                   f"{_fmt(nl['agents_per_scenario']['seen'], 1)} per other scene).")
    for s in cfg["strategies"]:
        p = inv["picks"].get(s, {})
        bits = []
        if p.get("pool_minADE_ratio", {}).get("mean") is not None:
            bits.append(f"pool error of its picks x{p['pool_minADE_ratio']['mean']:.2f} the pool mean")
        if s != "error" and p.get("overlap_with_error_picks", {}).get("mean") is not None:
            bits.append(f"{100 * p['overlap_with_error_picks']['mean']:.0f} % shared with the error picks "
                        f"(random: {100 * inv['random_overlap_expectation']['mean']:.0f} %)")
        if s != "random" and p.get("latent_nn_dist_vs_random", {}).get("mean") is not None:
            bits.append(f"latent nearest-neighbour distance x{p['latent_nn_dist_vs_random']['mean']:.2f} of random's, "
                        f"{100 * p['near_duplicate_share']['mean']:.0f} % near-duplicates (NN < half random's median)")
        if bits:
            out.append(f"{STRATEGY_NAMES[s]} picks: " + "; ".join(bits) + ".")
    return out


def _behaviour_findings(results: dict) -> list[str]:
    bm = results.get("behaviour_mix")
    if not bm:
        return []
    return [f"{STRATEGY_NAMES[s]}: non-lane-keeping agents x{d['non_lane_keeping_lift']:.2f} their pool "
            f"share; rare scenes {100 * (d['rare_scenario_share'] or 0):.0f} % "
            f"(pool {100 * (bm['pool_rare_scenario_share'] or 0):.0f} %)."
            for s, d in bm["selections"].items() if d.get("non_lane_keeping_lift") is not None]


def findings(results: dict) -> list[str]:
    """Plain-language findings computed from the numbers (no hand-written claims)."""
    return _vs_random(results) + _vs_full(results) + _investigation_findings(results) + _behaviour_findings(results)


# ---------------------------------------------------------------------------------------------
# plots
# ---------------------------------------------------------------------------------------------
FROM_NOTHING = ("base", "full-scratch")  # the trainings that do not continue from the Base


def plot_validation_curves(curves: list[tuple[str, str, dict[str, list[dict]]]], path: Path,
                           title: str) -> Path:
    """Validation minFDE per epoch: ``curves`` is ``[(label, model name, {seed: history rows})]`` in
    legend order; a row continued from the Base is drawn after that seed's Base epochs."""
    plt = pyplot()
    colours = plt.get_cmap("tab20")
    fig, ax = plt.subplots(figsize=(9, 4.6))
    base = {seed: len(rows) for _, name, per_seed in curves if name == "base"
            for seed, rows in per_seed.items()}
    for k, (label, name, per_seed) in enumerate(curves):
        for j, (seed, rows) in enumerate(sorted(per_seed.items())):
            offset = 0 if name in FROM_NOTHING else base.get(seed, 0)
            ax.plot([offset + r["epoch"] + 1 for r in rows], [r.get("val_minFDE", np.nan) for r in rows],
                    color=colours(k % 20), alpha=0.8, lw=1.6 if j == 0 else 0.8, marker="o",
                    ms=3 if j == 0 else 2, label=label if j == 0 else None)
            halved = lr_halved_epoch(rows)  # where the plateau schedule first halved the rate
            if halved is not None:
                at = next(r for r in rows if r["epoch"] == halved)
                ax.plot([offset + halved + 1], [at.get("val_minFDE", np.nan)], marker="v", ms=9, mfc="none",
                        mec=colours(k % 20), mew=1.5, ls="none")
    ax.plot([], [], marker="v", ms=9, mfc="none", mec="0.3", ls="none", label="first epoch at half the rate")
    ax.set_xlabel("epoch (continuations start after the Base)")
    ax.set_ylabel("validation minFDE (m)")
    ax.set_title(title)
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _plot_training_curves(results: dict, path: Path) -> Path:
    """Validation minFDE per epoch of every training of every seed."""
    hist = results["_histories"]
    names = [(lb, results["rows"][lb]["model"]) for lb in results["row_order"]]
    curves = [(lb, name, {seed: h[name] for seed, h in hist.items()}) for lb, name in names]
    return plot_validation_curves(curves, path, "Training curves (every seed; thick: first seed)")


def _plot_learning_curves(results: dict, path: Path) -> Path:
    """Test minADE against the added share of the pool (the learning curve, Base at 0) and against
    the labelled set's bytes (error per stored byte); Full rows as horizontal lines."""
    plt = pyplot()
    rows, colours = results["rows"], plt.get_cmap("tab10")
    base = rows[results["row_order"][0]]
    epb = results.get("error_per_byte") or {}
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.6))
    strategies = list(dict.fromkeys(r["strategy"] for r in rows.values() if r.get("strategy")))
    for k, strat in enumerate(strategies):
        labels = [lb for lb in results["row_order"] if rows[lb].get("strategy") == strat]
        xs = [0.0] + [100 * rows[lb]["budget"] for lb in labels]
        ys = [base["metrics"]["minADE"]["mean"]] + [rows[lb]["metrics"]["minADE"]["mean"] for lb in labels]
        es = [base["metrics"]["minADE"]["std"]] + [rows[lb]["metrics"]["minADE"]["std"] for lb in labels]
        axes[0].errorbar(xs, ys, yerr=es, marker="o", capsize=3, color=colours(k % 10), label=STRATEGY_NAMES[strat])
        if epb:
            axes[1].plot([epb[lb]["labelled_MB"] for lb in [results["row_order"][0]] + labels],
                         ys, marker="o", color=colours(k % 10), label=STRATEGY_NAMES[strat])
    for j, lb in enumerate(lb for lb in results["row_order"] if rows[lb]["model"].startswith("full")):
        for ax in axes:
            ax.axhline(rows[lb]["metrics"]["minADE"]["mean"], color="k", ls="--" if j == 0 else ":", lw=1, label=lb)
    axes[0].set_xlabel("added share of the pool (%)")
    axes[0].set_title("Learning curve (mean ± std over seeds)")
    axes[1].set_xlabel("labelled set on disk (MB)")
    axes[1].set_title("Error per stored byte")
    for ax in axes:
        ax.set_ylabel("test minADE (m)")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _plot_behaviour_mix(results: dict, path: Path) -> Path | None:
    bm = results.get("behaviour_mix")
    if not bm:
        return None
    plt = pyplot()
    names = sorted(bm["pool"], key=lambda b: -bm["pool"][b])
    strats = list(bm["selections"])
    fig, ax = plt.subplots(figsize=(12, 4.6))
    w = 0.8 / max(len(strats), 1)
    x = np.arange(len(names))
    colours = plt.get_cmap("tab10")
    for k, s in enumerate(strats):
        lift = [bm["selections"][s]["lift"].get(b) or 0.0 for b in names]
        ax.bar(x + (k - (len(strats) - 1) / 2) * w, lift, w, label=STRATEGY_NAMES[s], color=colours((k + 1) % 10))
    ax.axhline(1.0, color="k", lw=1, ls="--")
    ax.set_xticks(x)
    ax.set_xticklabels([f"{b}\n(pool {100 * bm['pool'][b]:.1f}%)" for b in names], fontsize=8)
    ax.set_ylabel("share in selection / share in pool")
    ax.set_title("Behaviour mix of each selection against the unlabelled pool (scored agents, mean over seeds)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------------------------
# report.md
# ---------------------------------------------------------------------------------------------
def _diverse_lines(results: dict) -> list[str]:
    """What Uncertainty-diverse chose from at each budget: the top CANDIDATE_FACTOR x budget by U, or,
    where that exceeds the unlabelled pool, the whole pool (diversity sampling, not top-U)."""
    cfg, sp = results["config"], results["splits"]
    if "uncertainty-diverse" not in cfg["strategies"] or not sp.get("n_adds"):
        return []
    unlabelled = sp["n_pool"] - sp["n_seed"]
    parts = []
    for key, n in sp["n_adds"].items():
        cand = min(unlabelled, CANDIDATE_FACTOR * n)
        what = "the whole unlabelled pool" if cand == unlabelled else f"the top {cand} by U"
        parts.append(f"+{100 * float(key):g}%: {what} ({cand} of {unlabelled})")
    return [f"Uncertainty-diverse orders k-center cells of the latent space round-robin among its candidates, "
            f"the top {CANDIDATE_FACTOR}x the budget by U: {'; '.join(parts)}. Where the candidates are the whole "
            "pool it is diversity sampling rather than top-U."]


def _header_lines(results: dict, table: str) -> list[str]:
    """Provenance, the setup, Table II, the paired differences and the findings."""
    cfg, sp = results["config"], results["splits"]
    budgets = cfg.get("budgets") or [cfg["add_fraction"]]
    adds = ", ".join(f"+{100 * b:g}% = {n}" for b, n in zip(budgets, (sp.get("n_adds") or {"": sp["n_add"]}).values()))
    scenario = ("i.i.d. (seed split drawn from the whole pool)" if cfg.get("scenario", "iid") == "iid" else
                f"shift (seed split drawn only from {', '.join(cfg['seed_locations'])})")
    interim = results.get("interim")
    warning = ([f"**Interim report: {len(results['seeds'])} of the {len(interim['seeds_planned'])} planned seeds "
                f"(missing {interim['seeds_missing']}). Not the protocol's result; intervals are wider than "
                f"the finished run's.**", ""] if interim else [])
    return [
        "# Importance-sampling experiment",
        "",
        *warning,
        f"Produced {results['date']} from commit `{results['git_commit']}`; seeds {results['seeds']}; "
        f"scenario {scenario}; training pool {sp['n_pool']} scenarios (seed split {sp['n_seed']}, "
        f"added per strategy: {adds}), validation {sp['n_val']}, "
        f"test {results['test_agents']} agents ({', '.join(map(str, sp['test']))}).",
        f"Model: {cfg['head']} HiVT {json.dumps(cfg['model'])}, epoch cap {cfg['epochs']} (continuations "
        f"{cfg['finetune_epochs'] or cfg['epochs']}), {cfg.get('schedule', 'cosine')} schedule (plateau patience "
        f"{cfg.get('plateau_patience')}), early stopping patience {cfg['patience']} (min delta "
        f"{cfg.get('min_delta')}), batch {cfg['batch_size']}, lr {cfg['lr']:g}; features "
        f"{json.dumps(cfg['features'])}; selection by per-scenario {cfg['agg']} U.",
        *_diverse_lines(results),
        "",
        "## Every row against Random (paired over seeds; Base and Full against Random at the headline budget)",
        "",
        summary_markdown(results),
        "## Table II (test set, mean ± std over seeds)",
        "",
        table,
        results["table_note"],
        "R-AUC: area under the Shifts rejection curve of the row's own U_agent (lower is better).",
        "",
        "## Paired difference against Random (mean over seeds [95 % t interval]; negative = better)",
        "",
        paired_markdown(results, "vs Random"),
        "## Paired difference against the Base",
        "",
        paired_markdown(results, "vs Base"),
        "## Findings",
        "",
        *[f"- {f}" for f in results["findings"]],
        "",
    ]


def _behaviour_lines(results: dict) -> list[str]:
    bm = results.get("behaviour_mix")
    if not bm:
        return []
    names = sorted(bm["pool"], key=lambda b: -bm["pool"][b])
    lines = ["## Behaviour mix of the selections (scored agents; lift = share in selection / share in pool)",
             "", "| behaviour | pool share | " + " | ".join(STRATEGY_NAMES[s] for s in bm["selections"]) + " |",
             "|" + "---|" * (len(bm["selections"]) + 2)]
    for b in names:
        cells = []
        for s in bm["selections"]:
            sh = bm["selections"][s]["share"][b]
            lf = bm["selections"][s]["lift"][b]
            cells.append(f"{100 * sh:.1f}% (x{lf:.2f})" if lf is not None else f"{100 * sh:.1f}%")
        lines.append(f"| {b} | {100 * bm['pool'][b]:.1f}% | " + " | ".join(cells) + " |")
    return lines + ["", "![behaviour mix](behaviour_mix.png)", ""]


def _investigation_lines(results: dict) -> list[str]:
    """The investigation table, the correlations, the learning curves and the list of files."""
    inv = results["investigation"]
    lines = ["## Investigation (pool scored by each seed's Base)", "",
             "| strategy | pool error of picks / pool mean | shared with error picks | latent NN distance / random's "
             "| near-duplicate share |", "|---|---|---|---|---|"]
    for s in results["config"]["strategies"]:
        p = inv["picks"][s]
        lines.append(f"| {STRATEGY_NAMES[s]} | {_fmt(p['pool_minADE_ratio'], 2)} | "
                     f"{_fmt(p['overlap_with_error_picks'], 2)} | {_fmt(p['latent_nn_dist_vs_random'], 2)} | "
                     f"{_fmt(p['near_duplicate_share'], 2)} |")
    return lines + [
        "", f"Spearman(U_agent, minADE) over pool agents: {_fmt(inv['spearman_u_minADE_agent'], 2)}; per scenario: "
            f"{_fmt(inv['spearman_u_minADE_scenario'], 2)}; Spearman(U_agent, minFDE) per agent: "
            f"{_fmt(inv['spearman_u_minFDE_agent'], 2)}; Spearman(u_top, minADE) per agent (what the U strategies "
            f"rank by): {_fmt(inv.get('spearman_u_top_minADE_agent') or {}, 2)}; Spearman(novelty, minADE) per "
            f"agent: {_fmt(inv.get('spearman_novelty_minADE_agent') or {}, 2)}. Random overlap expectation with the "
            f"error picks: "
            f"{_fmt(inv['random_overlap_expectation'], 2)}.",
        "", *_new_location_lines(inv.get("new_location"), results["config"]["agg"]),
        "![learning curves](learning_curves.png)", "", "![training curves](training_curves.png)", "",
        "## Files", "",
        "- `results.json`: every number above, per seed (metrics, scoring run, selection hashes, epochs run).",
        "- `seed-<s>/selections/<strategy>.json`: the selection manifests (also in the catalogue).",
        "- `seed-<s>/models/<row>/`: checkpoints and histories; `seed-<s>/eval/`: the evaluation suite's report.",
        f"- catalogue `{results['catalogue']}`, score store `{results['scores']}`.", ""]


def _new_location_lines(nl: dict | None, agg: str) -> list[str]:
    """Shift scenario: how well the Base's signals tell the pool's new-location scenes from the rest."""
    if not nl:
        return []
    lines = [f"New locations in the pool ({', '.join(nl['locations'])}; "
             f"{100 * (nl['agent_share']['mean'] or 0):.0f} % of its scored agents): AUROC of each signal for "
             f"telling them from the rest (0.5 = no better than chance).", "",
             f"| signal | per agent | per scenario ({agg}) |", "|---|---|---|"]
    lines += [f"| {f} | {_fmt(a['agent'], 2)} | {_fmt(a['scenario'], 2)} |" for f, a in nl["auroc"].items()]
    aps = nl["agents_per_scenario"]
    return lines + ["", f"Scored agents per scenario: {_fmt(aps['new'], 1)} in new-location scenes, "
                        f"{_fmt(aps['seen'], 1)} in the others (a per-scenario max over more agents is larger).", ""]


def write_report(out: Path, results: dict) -> dict:
    """results.json, table.md, report.md and the PNGs into ``out``."""
    out = Path(out)
    plots = [_plot_learning_curves(results, out / "learning_curves.png").name,
             _plot_training_curves(results, out / "training_curves.png").name]
    bp = _plot_behaviour_mix(results, out / "behaviour_mix.png")
    if bp is not None:
        plots.append(bp.name)
    results.pop("_histories", None)
    results["plots"] = plots
    results["findings"] = findings(results)
    atomic_write_json(out / "results.json", results)
    table = table_markdown(results)
    atomic_write_bytes(out / "table.md", table.encode())
    lines = (_header_lines(results, table) + validation_per_seed_lines(results) + efficiency_lines(results)
             + temperature_lines(results)
             + group_lines(results) + group_paired_lines(results) + location_mix_lines(results)
             + _behaviour_lines(results) + _investigation_lines(results))
    atomic_write_bytes(out / "report.md", "\n".join(lines).encode())
    return results


__all__ = ["findings", "paired_markdown", "summary_markdown", "table_markdown", "write_report"]
