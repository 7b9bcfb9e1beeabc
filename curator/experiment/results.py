"""The results of a run (the content of ``results.json``): every row's metrics as mean +- std over
seeds, paired differences against Random and the Base, the investigation averaged over seeds, and
the per-seed numbers."""

from __future__ import annotations

from collections.abc import Callable
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from curator.experiment.config import METRICS, STRATEGY_NAMES, ExperimentConfig
from curator.experiment.efficiency import error_per_byte, label_efficiency, labelled_total, random_at_equal_agents
from curator.experiment.groups import GROUP_KINDS
from curator.experiment.investigation import SIGNALS
from curator.experiment.locations import scenario_index
from curator.experiment.seed_records import train_ids
from curator.experiment.statistics import mean_std, paired_ci
from curator.steps import git_commit
from storage.uri import json_safe

_PICK_KEYS = ("pool_minADE_ratio", "overlap_with_error_picks", "latent_nn_dist_vs_random", "near_duplicate_share")


def _pct(f: float) -> str:
    return f"{round(100 * f, 6):g}%"


def row_specs(cfg: ExperimentConfig) -> list[dict]:
    """Every row in table order: model name, label, strategy (None: Base / Full) and added fraction."""
    rows = [{"model": "base", "label": f"Base ({_pct(cfg.seed_fraction)})", "strategy": None, "budget": 0.0}]
    for b in cfg.budget_fractions:
        for s in cfg.strategies:
            rows.append({"model": cfg.row_name(s, b), "label": f"{STRATEGY_NAMES[s]} {_pct(cfg.seed_fraction + b)}",
                         "strategy": s, "budget": b})
    for m in cfg.full:
        rows.append({"model": f"full-{m}", "label": f"Full 100% ({'scratch' if m == 'scratch' else 'from Base'})",
                     "strategy": None, "budget": 1.0 - cfg.seed_fraction})
    return rows


def row_labels(cfg: ExperimentConfig) -> list[tuple[str, str]]:
    """(model name, table label) in table order."""
    return [(r["model"], r["label"]) for r in row_specs(cfg)]


def _random_partner(cfg: ExperimentConfig, spec: dict) -> str:
    """The Random row a row is paired with: Random at the same budget; Base and Full: at the headline budget."""
    return cfg.row_name("random", spec["budget"] if spec["strategy"] else cfg.headline_budget)


def _paired(cfg: ExperimentConfig, specs: list[dict], per_seed: list[dict]) -> dict[str, dict]:
    """Paired differences of every row against Random (when run) and the Base, per metric."""
    paired: dict[str, dict] = {}
    for ref in ("random", "base"):
        if ref == "random" and "random" not in cfg.strategies:
            continue
        block = {}
        for spec in specs:
            partner = _random_partner(cfg, spec) if ref == "random" else "base"
            if spec["model"] == partner or (ref == "random" and spec["strategy"] == "random"):
                continue
            block[spec["label"]] = {m: paired_ci([r["metrics"][spec["model"]][m] for r in per_seed],
                                                 [r["metrics"][partner][m] for r in per_seed]) for m in METRICS}
            block[spec["label"]]["against"] = partner
        paired[f"vs {'Random' if ref == 'random' else 'Base'}"] = block
    return paired


def _group_paired(cfg: ExperimentConfig, specs: list[dict], per_seed: list[dict]) -> dict[str, dict]:
    """Per group kind, row and group: test minADE paired against the row's Random partner (exploratory:
    the protocol's comparisons are the whole-test-set ones in :func:`_paired`)."""
    if "random" not in cfg.strategies:
        return {}

    def minade(r: dict, model: str, kind: str, g: str):
        return r.get("groups", {}).get(model, {}).get(kind, {}).get(g, {}).get("minADE")

    out: dict[str, dict] = {}
    for kind in GROUP_KINDS:
        block = {}
        for spec in specs:
            partner = _random_partner(cfg, spec)
            if spec["model"] == partner or spec["strategy"] == "random" or not spec["strategy"] and \
                    not spec["model"].startswith("full"):
                continue
            groups = sorted({g for r in per_seed for g in r.get("groups", {}).get(spec["model"], {}).get(kind, {})})
            pairs = {g: [(minade(r, spec["model"], kind, g), minade(r, partner, kind, g)) for r in per_seed]
                     for g in groups}
            block[spec["label"]] = {g: paired_ci([a for a, b in v if a is not None and b is not None],
                                                 [b for a, b in v if a is not None and b is not None])
                                    for g, v in pairs.items()}
        if any(block.values()):
            out[kind] = block
    return out


def kept_epoch(history: list[dict] | None) -> dict | None:
    """The epoch row of a training's history with the lowest validation minFDE: the kept epoch (the
    recipes monitor minFDE); None without validation figures."""
    rows = [e for e in history or [] if e.get("val_minFDE") is not None]
    return min(rows, key=lambda e: e["val_minFDE"]) if rows else None


def _best_val_minFDE(history: list[dict] | None) -> float | None:
    kept = kept_epoch(history)
    return None if kept is None else kept["val_minFDE"]


def lr_halved_epoch(history: list[dict] | None) -> int | None:
    """The first epoch trained at half the first epoch's learning rate or less (None: never). On the
    driving data a row whose plateau schedule halves early tends to stop before the second drop of its
    validation curve, so the report shows it beside the kept figure."""
    rows = [e for e in history or [] if e.get("lr") is not None]
    return next((e["epoch"] for e in rows if e["lr"] <= rows[0]["lr"] / 2), None) if rows else None


def _training_summary(name: str, per_seed: list[dict]) -> dict:
    """Epochs run, what stopped the row's training and its kept validation minFDE in every seed (capped
    rows are counted; the per-seed minFDE shows trainings that stopped in another regime than the rest)."""
    ts = [r.get("trainings", {}).get(name, {}) for r in per_seed]
    stops = [t.get("stopped_by") for t in ts]
    best = [_best_val_minFDE(r.get("histories", {}).get(name)) for r in per_seed]
    return {"epochs_run": [t.get("epochs_run") for t in ts], "stopped_by": stops,
            "best_val_minFDE": mean_std(best), "best_val_minFDE_per_seed": best,
            "lr_halved_epoch_per_seed": [lr_halved_epoch(r.get("histories", {}).get(name)) for r in per_seed],
            "capped": sum(1 for x in stops if x == "epoch cap"),
            "schedule_end": sum(1 for x in stops if x == "schedule end"),  # a cosine schedule ran to its end
            "shared": sum(1 for t in ts if t.get("shared_from")),  # taken from the other scenario's run
            "mode_temperature": mean_std(t.get("mode_temperature") for t in ts)}


def _group_summary(name: str, per_seed: list[dict]) -> dict:
    """Per group kind and group: test minADE / minFDE mean +- std over the seeds that have it."""
    out: dict[str, dict] = {}
    for kind in GROUP_KINDS:
        groups = sorted({g for r in per_seed for g in r.get("groups", {}).get(name, {}).get(kind, {})})
        out[kind] = {g: {m: mean_std([r["groups"][name][kind].get(g, {}).get(m) for r in per_seed])
                         for m in ("minADE", "minFDE", "agents")} for g in groups}
    return out


def _efficiency(cfg: ExperimentConfig, specs: list[dict], rows: dict, per_seed: list[dict]) -> dict:
    """Label efficiency per strategy and error per stored byte per row (:mod:`.efficiency`)."""
    index = scenario_index(cfg.data)
    sizes = {sid: v["size_bytes"] for sid, v in index.items()}
    scored = {sid: v["num_scored"] for sid, v in index.items()}
    by_label = {}
    for spec in specs:
        ids = [train_ids(r, spec["model"]) for r in per_seed]
        by_label[spec["label"]] = {"bytes": [labelled_total(i, sizes) for i in ids],
                                   "agents": [labelled_total(i, scored) for i in ids],
                                   "scenarios": [len(i) for i in ids],
                                   "minADE": rows[spec["label"]]["metrics"]["minADE"]["values"]}
    base_label = specs[0]["label"]
    full = next((s for s in specs if s["model"] == "full-base"), None)
    eff = None
    if full is not None:
        curves = {s: [(sp["budget"], rows[sp["label"]]["metrics"]["minADE"]["mean"]) for sp in specs
                      if sp["strategy"] == s] for s in cfg.strategies}
        eff = label_efficiency(rows[base_label]["metrics"]["minADE"]["mean"], curves,
                               rows[full["label"]]["metrics"]["minADE"]["mean"], cfg.seed_fraction)
    equal = None
    if "random" in cfg.strategies:
        curve = [base_label] + [sp["label"] for sp in specs if sp["strategy"] == "random"] + (
            [full["label"]] if full is not None else [])
        ranked = [sp["label"] for sp in specs if sp["strategy"] not in (None, "random")]
        equal = random_at_equal_agents(by_label, curve, ranked)
    return {"label_efficiency": eff, "error_per_byte": error_per_byte(by_label, base_label),
            "at_equal_agents": equal}


def _investigation_summary(cfg: ExperimentConfig, inv: list[dict]) -> dict[str, Any]:
    def avg(path: Callable[[dict], Any]) -> dict:
        vals = []
        for i in inv:
            try:
                v = path(i)
            except (KeyError, TypeError):
                v = None
            if v is not None:
                vals.append(v)
        return mean_std(vals)

    return {
        "spearman_u_minADE_agent": avg(lambda i: i["spearman_agent"]["minADE"]),
        "spearman_u_minADE_scenario": avg(lambda i: i["spearman_scenario"]["minADE"]),
        "spearman_u_minFDE_agent": avg(lambda i: i["spearman_agent"]["minFDE"]),
        "spearman_u_top_minADE_agent": avg(lambda i: i["spearman_u_top_agent"]["minADE"]),
        "spearman_novelty_minADE_agent": avg(lambda i: i["spearman_novelty_agent"]["minADE"]),
        "picks": {s: {k: avg(lambda i, s=s, k=k: i["picks"][s][k]) for k in _PICK_KEYS} for s in cfg.strategies},
        "random_overlap_expectation": avg(lambda i: i["random_overlap_expectation"]),
        "new_location": _new_location_summary([i["new_location"] for i in inv if i.get("new_location")]),
    }


def _new_location_summary(per_seed: list[dict]) -> dict | None:
    """Mean over the seeds of :func:`~curator.experiment.investigation.new_location_detection`."""
    if not per_seed:
        return None
    fields = [f for f in SIGNALS if any(f in n["auroc"] for n in per_seed)]
    return {"locations": per_seed[0]["locations"],
            "agent_share": mean_std(n["agent_share"] for n in per_seed),
            "agents_per_scenario": {k: mean_std(n["agents_per_scenario"][k] for n in per_seed) for k in ("new", "seen")},
            "auroc": {f: {lvl: mean_std(n["auroc"][f][lvl] for n in per_seed if f in n["auroc"])
                          for lvl in ("agent", "scenario")} for f in fields}}


def _behaviour_summary(cfg: ExperimentConfig, inv: list[dict]) -> dict | None:
    """The behaviour mix of the pool and of each selection, mean over the seeds that have one."""
    mixes = [i["behaviour_mix"] for i in inv if i["behaviour_mix"]]
    if not mixes:
        return None

    def mean(values) -> float | None:
        return mean_std(values)["mean"]

    names = sorted(mixes[0]["pool"]["share"])
    behaviour = {"pool": {b: mean([m["pool"]["share"].get(b, 0.0) for m in mixes]) for b in names},
                 "pool_rare_scenario_share": mean([m["pool"].get("rare_scenario_share") for m in mixes]),
                 "selections": {}}
    for s in cfg.strategies:
        behaviour["selections"][s] = {
            "share": {b: mean([m[s]["share"].get(b, 0.0) for m in mixes]) for b in names},
            "lift": {b: mean([m[s]["lift"].get(b) for m in mixes]) for b in names},
            "non_lane_keeping_lift": mean([m[s]["non_lane_keeping_lift"] for m in mixes]),
            "rare_scenario_share": mean([m[s].get("rare_scenario_share") for m in mixes])}
    return behaviour


def _location_summary(cfg: ExperimentConfig, inv: list[dict]) -> dict | None:
    """Location shares of the pool, the seed split and each selection, mean over seeds."""
    mixes = [i["location_mix"] for i in inv if i.get("location_mix")]
    if not mixes:
        return None
    names = sorted(mixes[0]["pool"])

    def avg(get) -> dict[str, float]:
        return {n: mean_std([get(m).get(n, 0.0) for m in mixes])["mean"] for n in names}

    return {"pool": avg(lambda m: m["pool"]), "seed_split": avg(lambda m: m["seed_split"]),
            "selections": {s: avg(lambda m, s=s: m["selections"][s]) for s in cfg.strategies}}


def _per_seed(per_seed: list[dict], inv: list[dict]) -> dict[str, dict]:
    return {str(r["seed"]): {"metrics": r["metrics"], "groups": r.get("groups"), "trainings": r.get("trainings"),
                             "scoring_run": r["run_id"],
                             "selections": {s: {"content_sha256": m["content_sha256"], "selection_id": m["selection_id"],
                                                "count": len(m["scenario_ids"])} for s, m in r["manifests"].items()},
                             "epochs_run": {n: len(h) for n, h in r["histories"].items()},
                             "investigation": inv[k]}
            for k, r in enumerate(per_seed)}


def build_results(cfg: ExperimentConfig, sp: dict, per_seed: list[dict], inv: list[dict], test_agents: int,
                  catalogue: str, scores_root: Path, elapsed_s: float) -> dict:
    """``per_seed``: the runner's result of every seed; ``inv``: their investigations (same order).
    The returned dict also holds ``_histories`` (for the plots; :func:`write_report` drops it)."""
    specs = row_specs(cfg)
    rows = {sp["label"]: {"model": sp["model"], "strategy": sp["strategy"], "budget": sp["budget"],
                          "labelled_fraction": cfg.seed_fraction + sp["budget"],
                          "metrics": {m: mean_std([r["metrics"][sp["model"]].get(m) for r in per_seed])
                                      for m in METRICS},
                          "training": _training_summary(sp["model"], per_seed),
                          "groups": _group_summary(sp["model"], per_seed)}
            for sp in specs}
    res = {
        "experiment": "importance-sampling",
        "date": datetime.now(timezone.utc).strftime("%Y-%m-%d"),
        "git_commit": git_commit(),
        "config": cfg.to_dict(),
        "splits": {k: sp[k] for k in ("n_pool", "n_seed", "n_add", "n_adds")} | {"n_val": len(sp["val"]),
                                                                        "n_test": len(sp["test"]) or None,
                                                                        "test": sp["test_paths"]},
        "test_agents": test_agents,
        "seeds": [r["seed"] for r in per_seed],
        "row_order": [s["label"] for s in specs],
        "rows": rows,
        "paired": _paired(cfg, specs, per_seed),
        "paired_groups": _group_paired(cfg, specs, per_seed),
        **_efficiency(cfg, specs, rows, per_seed),
        "per_seed": _per_seed(per_seed, inv),
        "investigation": _investigation_summary(cfg, inv),
        "behaviour_mix": _behaviour_summary(cfg, inv),
        "location_mix": _location_summary(cfg, inv),
        "catalogue": catalogue,
        "scores": str(scores_root),
        "elapsed_s_this_invocation": round(elapsed_s, 1),
        "table_note": "Full 100% is reported twice: trained from scratch and continued from the Base, both with "
                      "the same epoch budget as the other rows.",
    }
    res = json_safe(res)
    res["_histories"] = {str(r["seed"]): r["histories"] for r in per_seed}
    return res


__all__ = ["build_results", "json_safe", "row_labels", "row_specs"]
