"""Why uncertainty does (not) help, per seed, from the pool scored by that seed's Base: the rank
correlation of U with the error, what each selection picked (the pool error of its picks, overlap
with the error oracle's picks), near-duplicates among the picks (latent nearest-neighbour distances)
the behaviour mix of each selection against the pool and, in the shift scenario, how well each signal
tells the locations the seed split never saw from the others."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from curator.experiment.config import ExperimentConfig
from curator.experiment.statistics import nn_dist
from model.signal_quality import auroc
from storage.errors import DataError
from storage.scores import ScoreStore


SIGNALS = ("u_top", "u_agent", "novelty")  # the per-agent signals a strategy can rank by


def _score_table(store: ScoreStore, run_id: int):
    """(snapshot, table of the run's score rows with the columns the investigation reads)."""
    snap = store.snapshot(run_id)
    cols = ["scenario_id", "scored", "behaviour", "u_agent", "minADE", "rarity", *SIGNALS]
    t = pq.read_table(list(snap.files))
    t = t.select([c for c in dict.fromkeys(cols) if c in t.column_names])
    return snap, t


def _column(t: pa.Table, name: str, dtype) -> np.ndarray:
    return np.asarray(t.column(name).to_numpy(zero_copy_only=False), dtype)


def _objects(t: pa.Table, name: str, missing: str | None = None) -> np.ndarray:
    values = t.column(name).to_pylist()
    return np.asarray(values if missing is None else [v or missing for v in values], dtype=object)


def behaviour_mix(t: pa.Table, selections: dict[str, list[str]]) -> dict | None:
    """Behaviour shares among the scored agents of each selection vs the whole unlabelled pool."""
    if "behaviour" not in t.column_names:
        return None
    scored = _column(t, "scored", bool)
    beh = _objects(t, "behaviour", "")[scored]
    sid = _objects(t, "scenario_id")[scored]
    if not (beh != "").any():
        return None
    names = sorted(set(beh) - {""})
    pool_counts = {b: int((beh == b).sum()) for b in names}
    n_pool = int((beh != "").sum())
    out: dict[str, Any] = {"pool": {"agents": n_pool, "share": {b: pool_counts[b] / n_pool for b in names}}}
    rare = None
    if "rarity" in t.column_names:
        r = _objects(t, "rarity", "")[scored]
        rare = {s: v == "rare" for s, v in zip(sid, r)}
        out["pool"]["rare_scenario_share"] = float(np.mean(list(rare.values()))) if rare else None
    pool_share = out["pool"]["share"]
    for strat, ids in selections.items():
        m = np.isin(sid, np.asarray(ids, dtype=object)) & (beh != "")
        n = int(m.sum())
        share = {b: (int((beh[m] == b).sum()) / n if n else 0.0) for b in names}
        lift = {b: (share[b] / pool_share[b] if pool_share[b] else None) for b in names}
        rare_pool = 1.0 - pool_share.get("lane_keeping", 0.0)
        rare_sel = 1.0 - share.get("lane_keeping", 0.0)
        out[strat] = {"agents": n, "share": share, "lift": lift, "non_lane_keeping_share": rare_sel,
                      "non_lane_keeping_lift": rare_sel / rare_pool if rare_pool else None}
        if rare is not None:
            out[strat]["rare_scenario_share"] = float(np.mean([rare.get(s, False) for s in ids])) if ids else None
    return out


def _pool_errors(t: pa.Table) -> tuple[dict[str, float], np.ndarray, int]:
    """(per-scenario pool error: max minADE over its scored agents, like the error strategy;
    U of the scored agents; number of scored agents)."""
    scored = _column(t, "scored", bool)
    sid = _objects(t, "scenario_id")[scored]
    err = _column(t, "minADE", np.float64)[scored]
    u = _column(t, "u_agent", np.float64)[scored]
    scen_err: dict[str, float] = {}
    for s, e in zip(sid, err):
        if np.isfinite(e):
            scen_err[s] = max(scen_err.get(s, -np.inf), e)
    return scen_err, u, int(scored.sum())


def _latents(store: ScoreStore, snap, agg: str, ids: list[str]) -> dict[str, np.ndarray] | None:
    """The pooled latent vector of every scenario ``ids`` (None when the run stored no latents)."""
    try:
        with store.scenario_pool(snap, agg=agg, latent=True) as pool:
            return dict(zip(ids, pool.latent(ids)))
    except DataError:
        return None


def _picks(sel: dict[str, list[str]], scen_err: dict[str, float], latent: dict | None) -> dict[str, Any]:
    """Per strategy: the pool error of its picks, overlap with the error picks, latent NN distances."""
    pool_mean_err = float(np.mean(list(scen_err.values()))) if scen_err else None
    err_sel = set(sel.get("error", []))
    nn_random = None
    if latent is not None and "random" in sel:
        nn_random = nn_dist(np.stack([latent[i] for i in sel["random"]]))
    picks: dict[str, Any] = {}
    for s, ids in sel.items():
        e = [scen_err[i] for i in ids if i in scen_err]
        d: dict[str, Any] = {"selected": len(ids),
                             "pool_minADE_of_picks": float(np.mean(e)) if e else None,
                             "pool_minADE_ratio": (float(np.mean(e)) / pool_mean_err) if e and pool_mean_err else None}
        if err_sel:
            d["overlap_with_error_picks"] = len(set(ids) & err_sel) / max(len(ids), 1)
        if latent is not None and len(ids) > 1:
            nn = nn_dist(np.stack([latent[i] for i in ids]))
            d["latent_nn_dist_mean"] = float(nn.mean())
            if nn_random is not None:
                d["latent_nn_dist_vs_random"] = float(nn.mean() / max(nn_random.mean(), 1e-12))
                thr = 0.5 * float(np.median(nn_random))
                d["near_duplicate_share"] = float((nn < thr).mean())
        picks[s] = d
    return picks


def investigate(cfg: ExperimentConfig, scores_root: Path, sp: dict, seed_res: dict) -> dict:
    """The investigation of one seed (``seed_res``: the runner's per-seed result)."""
    run_id = seed_res["run_id"]
    # the headline budget's selections (the learning curve's other points differ only in size)
    sel = {s: seed_res["manifests"][cfg.row_name(s, cfg.headline_budget)]["scenario_ids"] for s in cfg.strategies}
    out: dict[str, Any] = {}
    with ScoreStore(scores_root) as store:
        snap, t = _score_table(store, run_id)
        out["spearman_agent"] = store.correlation(run_id, "u_agent", ("minADE", "minFDE"), level="agent")["spearman"]
        out["spearman_scenario"] = store.correlation(run_id, "u_agent", ("minADE", "minFDE"), level="scenario",
                                                     agg=cfg.agg)["spearman"]
        # the ranking signal curator.select uses (u_top when the run has it) and novelty, when present
        present = set(pq.read_schema(next(iter(snap.files))).names) if snap.files else set()
        for fld in ("u_top", "novelty"):
            out[f"spearman_{fld}_agent"] = (store.correlation(run_id, fld, ("minADE",), level="agent")["spearman"]
                                            if fld in present else None)
        scen_err, uu, n_scored = _pool_errors(t)
        out["pool_scenario_minADE_mean"] = float(np.mean(list(scen_err.values()))) if scen_err else None
        out["pool_agents"] = n_scored
        out["u_agent_pool"] = {"median": float(np.median(uu)), "p90": float(np.quantile(uu, 0.9))} if uu.size else None
        latent = _latents(store, snap, cfg.agg, sorted({i for ids in sel.values() for i in ids}))
        out["picks"] = _picks(sel, scen_err, latent)
        out["random_overlap_expectation"] = sp["n_add"] / max(len(seed_res["unlabelled"]), 1)
        out["behaviour_mix"] = behaviour_mix(t, sel)
        out["new_location"] = new_location_detection(store, snap, t, sp.get("locations", {}), seed_res["seed_ids"],
                                                     cfg.agg)
    out["location_mix"] = location_mix(sp.get("locations", {}), seed_res["unlabelled"], seed_res["seed_ids"], sel)
    return out


def new_location_detection(store: ScoreStore, snap, t: pa.Table, locations: dict[str, str], seed_ids: list[str],
                           agg: str) -> dict | None:
    """How well each signal tells the pool's scenarios from locations the seed split never saw (the shift
    scenario's new data) from the rest: AUROC per scored agent and per scenario under the selection's
    aggregation ``agg``, and the scored agents per scenario on both sides (a max over more agents is
    larger, so a per-scenario max favours crowded scenes whatever the signal). None without new locations."""
    seen = {locations[i] for i in seed_ids if i in locations}

    def new(ids) -> np.ndarray:
        return np.asarray([i in locations and locations[i] not in seen for i in ids], bool)

    scored = _column(t, "scored", bool)
    sid = _objects(t, "scenario_id")[scored]
    is_new = new(sid)
    if not is_new.any() or is_new.all():
        return None
    auc: dict[str, dict] = {}
    for fld in (f for f in SIGNALS if f in t.column_names):
        a = _column(t, fld, np.float64)[scored]
        sc = store.scenario_scores(snap, agg=agg, field=fld)
        s_new, score = new(sc.column("scenario_id").to_pylist()), _column(sc, "score", np.float64)
        auc[fld] = {"agent": auroc(a[~is_new], a[is_new]), "scenario": auroc(score[~s_new], score[s_new])}
        if fld == "u_agent":  # never null, so its per-scenario rows count every scored agent
            agents = _column(sc, "agents", np.float64)
            per_scenario = {"new": float(agents[s_new].mean()), "seen": float(agents[~s_new].mean())}
    return {"locations": sorted({locations[i] for i in sid[is_new]}), "agent_share": float(is_new.mean()),
            "agents_per_scenario": per_scenario, "auroc": auc}


def location_mix(locations: dict[str, str], unlabelled: list[str], seed_ids: list[str],
                 selections: dict[str, list[str]]) -> dict | None:
    """Location shares (scenarios) of the unlabelled pool, the seed split and each selection."""
    if not locations:
        return None

    def share(ids: list[str]) -> dict[str, float]:
        locs = [locations[i] for i in ids if i in locations]
        names = sorted(set(locations.values()))
        return {n: (locs.count(n) / len(locs) if locs else 0.0) for n in names}

    return {"pool": share(unlabelled), "seed_split": share(seed_ids),
            "selections": {s: share(ids) for s, ids in selections.items()}}


__all__ = ["SIGNALS", "behaviour_mix", "investigate", "location_mix", "new_location_detection"]
