"""Test error per group: per location (where the scene was recorded: the shift scenario's question)
and per behaviour label (the synthetic corpus' tail), for every model of a seed.

The models predict the test scenes through :func:`curator.predict.predict_tables` (the scoring
pipeline's per-agent table); the evaluated agents are those :func:`curator.evaluate.evaluate`
reports on (``evaluable_mask``: scored, present at the last observed step, the whole future
valid), so the groups partition the headline's agents on any data.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from curator.evaluation.inputs import evaluable_mask
from curator.experiment.locations import scenario_index
from curator.predict import predict_tables
from model.checkpoint import load_model
from storage.shards import iter_corpus

GROUP_KINDS = ("location", "behaviour")


def _group_means(keys: np.ndarray, values: dict[str, np.ndarray]) -> dict[str, dict]:
    out = {}
    for k in sorted(set(keys) - {""}):
        m = keys == k
        out[str(k)] = {"agents": int(m.sum()), **{name: float(v[m].mean()) for name, v in values.items()}}
    return out


def group_metrics(models: dict[str, Path], test_paths: list[str], batch_size: int = 32) -> dict[str, dict]:
    """``{model name: {"location": {loc: {agents, minADE, minFDE}}, "behaviour": {...}}}``; a group kind
    the data do not label (no behaviour on ETH/UCY) is an empty dict."""
    scenarios = [scn for p in test_paths for scn in iter_corpus(Path(p))]
    where = {sid: v["location"] for sid, v in scenario_index(test_paths).items()}
    evaluable = {(scn.scenario_id, str(t)) for scn in scenarios
                 for t, ok in zip(scn.track_ids, evaluable_mask(scn)) if ok}
    out: dict[str, dict] = {}
    for name, path in models.items():
        lm = load_model(path)
        lm.model.eval()
        sid, beh, ade, fde = [], [], [], []
        for t in predict_tables(lm, scenarios, batch_size=batch_size, include_modes=False, scored_only=True):
            d = t.select(["scenario_id", "track_id", "behaviour", "minADE", "minFDE"]).to_pydict()
            rows = [i for i, key in enumerate(zip(d["scenario_id"], d["track_id"])) if key in evaluable]
            sid += [d["scenario_id"][i] for i in rows]
            beh += [d["behaviour"][i] for i in rows]
            ade += [np.nan if d["minADE"][i] is None else d["minADE"][i] for i in rows]
            fde += [np.nan if d["minFDE"][i] is None else d["minFDE"][i] for i in rows]
        ade_a, fde_a = np.asarray(ade, np.float64), np.asarray(fde, np.float64)
        ok = np.isfinite(ade_a) & np.isfinite(fde_a)
        values = {"minADE": ade_a[ok], "minFDE": fde_a[ok]}
        loc = np.asarray([where[s] for s in sid], dtype=object)[ok]
        b = np.asarray(beh, dtype=object)[ok]
        out[name] = {"location": _group_means(loc, values), "behaviour": _group_means(b, values)}
    return out


__all__ = ["GROUP_KINDS", "group_metrics"]
