"""The results of a run (the content of ``results.json``): every row's metrics as mean +- std over
seeds, paired differences against Random and the Base, the investigation averaged over seeds, and
the per-seed numbers."""

from __future__ import annotations

import subprocess
from collections.abc import Callable
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from curator.experiment.config import METRICS, STRATEGY_NAMES, ExperimentConfig
from curator.experiment.statistics import mean_std, paired_ci
from storage.uri import json_safe

_PICK_KEYS = ("pool_minADE_ratio", "overlap_with_error_picks", "latent_nn_dist_vs_random", "near_duplicate_share")
_REPO = Path(__file__).resolve().parents[2]


def _git_commit() -> str | None:
    try:
        r = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=_REPO, capture_output=True, text=True,
                           timeout=10)
        return r.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def row_labels(cfg: ExperimentConfig) -> list[tuple[str, str]]:
    """(model name, table label) in table order."""
    def pct(f: float) -> str:
        return f"{100 * f:g}%"

    rows = [("base", f"Base ({pct(cfg.seed_fraction)})")]
    for s in cfg.strategies:
        rows.append((s, f"{STRATEGY_NAMES[s]} {pct(cfg.seed_fraction + cfg.add_fraction)}"))
    for m in cfg.full:
        rows.append((f"full-{m}", f"Full 100% ({'scratch' if m == 'scratch' else 'from Base'})"))
    return rows


def _paired(cfg: ExperimentConfig, labels: list[tuple[str, str]], per_seed: list[dict]) -> dict[str, dict]:
    """Paired differences of every row against Random (when run) and the Base, per metric."""
    paired: dict[str, dict] = {}
    for ref_name, ref_label in (("random", "Random"), ("base", "Base")):
        if ref_name not in cfg.strategies and ref_name != "base":
            continue
        block = {}
        for name, label in labels:
            if name == ref_name:
                continue
            block[label] = {m: paired_ci([r["metrics"][name][m] for r in per_seed],
                                         [r["metrics"][ref_name][m] for r in per_seed]) for m in METRICS}
        paired[f"vs {ref_label}"] = block
    return paired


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
        "picks": {s: {k: avg(lambda i, s=s, k=k: i["picks"][s][k]) for k in _PICK_KEYS} for s in cfg.strategies},
        "random_overlap_expectation": avg(lambda i: i["random_overlap_expectation"]),
    }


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


def _per_seed(per_seed: list[dict], inv: list[dict]) -> dict[str, dict]:
    return {str(r["seed"]): {"metrics": r["metrics"], "scoring_run": r["run_id"],
                             "selections": {s: {"content_sha256": m.content_sha256, "selection_id": m.selection_id,
                                                "count": len(m.scenario_ids)} for s, m in r["manifests"].items()},
                             "epochs_run": {n: len(h) for n, h in r["histories"].items()},
                             "investigation": inv[k]}
            for k, r in enumerate(per_seed)}


def build_results(cfg: ExperimentConfig, sp: dict, per_seed: list[dict], inv: list[dict], test_agents: int,
                  catalogue: str, scores_root: Path, elapsed_s: float) -> dict:
    """``per_seed``: the runner's result of every seed; ``inv``: their investigations (same order).
    The returned dict also holds ``_histories`` (for the plots; :func:`write_report` drops it)."""
    labels = row_labels(cfg)
    rows = {label: {"model": name, "metrics": {m: mean_std([r["metrics"][name].get(m) for r in per_seed])
                                               for m in METRICS}}
            for name, label in labels}
    res = {
        "experiment": "importance-sampling",
        "date": datetime.now(timezone.utc).strftime("%Y-%m-%d"),
        "git_commit": _git_commit(),
        "config": cfg.to_dict(),
        "splits": {k: sp[k] for k in ("n_pool", "n_seed", "n_add")} | {"n_val": len(sp["val"]),
                                                                        "n_test": len(sp["test"]) or None,
                                                                        "test": sp["test_paths"]},
        "test_agents": test_agents,
        "seeds": [r["seed"] for r in per_seed],
        "row_order": [label for _, label in labels],
        "rows": rows,
        "paired": _paired(cfg, labels, per_seed),
        "per_seed": _per_seed(per_seed, inv),
        "investigation": _investigation_summary(cfg, inv),
        "behaviour_mix": _behaviour_summary(cfg, inv),
        "catalogue": catalogue,
        "scores": str(scores_root),
        "elapsed_s_this_invocation": round(elapsed_s, 1),
        "table_note": "Full 100% is reported twice: trained from scratch and continued from the Base, both with "
                      "the same epoch budget as the other rows.",
    }
    res = json_safe(res)
    res["_histories"] = {str(r["seed"]): r["histories"] for r in per_seed}
    return res


__all__ = ["build_results", "json_safe", "row_labels"]
