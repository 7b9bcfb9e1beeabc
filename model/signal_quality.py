"""How good a ranking signal (U, novelty, ...) is: does it order samples by error, and does it tell
a new source from the known one? Pure numpy/scipy; one number each, NaN when undefined.

- Spearman(signal, error): rank correlation per agent, and per scenario after aggregating both
  (max of the signal, mean of the error over the scenario's agents).
- R-AUC gap closure: (R-AUC_random - R-AUC_signal) / (R-AUC_random - R-AUC_oracle); 0 is a random
  ranking, 1 the error itself, negative worse than random (REFERENCE section 3 for R-AUC).
- AUROC(signal; new source vs known): the probability that a random agent of the new source gets a
  higher signal than a random agent of the known set (ties count half); 0.5 is no detection. Its
  95 % interval is DeLong's (DeLong et al. 1988; midrank form, Sun & Xu 2014), which treats agents
  as independent: agents of one scene are not, so a new source of few scenes gets too narrow a one.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import stats

from model.metrics import r_auc, r_auc_references

# below this |rho| a signal "does not rank errors" (the warning threshold of reports and the API)
WEAK_RANKING_RHO = 0.1


def _finite_pair(a, b) -> tuple[np.ndarray, np.ndarray]:
    a, b = np.asarray(a, np.float64).ravel(), np.asarray(b, np.float64).ravel()
    if a.shape != b.shape:
        raise ValueError(f"signal and error differ in size: {a.shape} vs {b.shape}")
    ok = np.isfinite(a) & np.isfinite(b)
    return a[ok], b[ok]


def spearman(signal, error) -> float:
    """Spearman rank correlation over the finite pairs; NaN for < 3 pairs or a constant side."""
    s, e = _finite_pair(signal, error)
    if s.size < 3 or np.ptp(s) == 0 or np.ptp(e) == 0:
        return float("nan")
    return float(stats.spearmanr(s, e).statistic)


def per_scenario(scenario_ids, signal, error) -> tuple[np.ndarray, np.ndarray]:
    """(max signal, mean error) per scenario, in sorted scenario-id order."""
    ids = np.asarray(scenario_ids).astype(str).ravel()
    s, e = np.asarray(signal, np.float64).ravel(), np.asarray(error, np.float64).ravel()
    uniq, inv = np.unique(ids, return_inverse=True)
    s_max = np.full(uniq.size, -np.inf)
    np.maximum.at(s_max, inv, s)
    e_mean = np.bincount(inv, weights=e, minlength=uniq.size) / np.bincount(inv, minlength=uniq.size)
    return s_max, e_mean


def gap_closure(signal, error) -> float:
    """(R-AUC_random - R-AUC_signal) / (R-AUC_random - R-AUC_oracle); NaN when random == oracle."""
    s, e = _finite_pair(signal, error)
    if e.size == 0:
        return float("nan")
    ref = r_auc_references(e)
    span = ref["random"] - ref["oracle"]
    if span <= 0:
        return float("nan")
    return float((ref["random"] - r_auc(e, s)) / span)


def auroc(signal_known, signal_new) -> float:
    """AUROC for "new source" with the signal as score (Mann-Whitney U / (n_known * n_new))."""
    a = np.asarray(signal_known, np.float64).ravel()
    b = np.asarray(signal_new, np.float64).ravel()
    a, b = a[np.isfinite(a)], b[np.isfinite(b)]
    if a.size == 0 or b.size == 0:
        return float("nan")
    ranks = stats.rankdata(np.concatenate([a, b]))  # average ranks: ties count half
    u_new = ranks[a.size:].sum() - b.size * (b.size + 1) / 2.0
    return float(u_new / (a.size * b.size))


def _finite(x) -> np.ndarray:
    x = np.asarray(x, np.float64).ravel()
    return x[np.isfinite(x)]


def auroc_interval(signal_known, signal_new, level: float = 0.95) -> dict[str, float]:
    """AUROC with its DeLong standard error and normal interval (clipped to [0, 1])."""
    a, b = _finite(signal_known), _finite(signal_new)
    n, m = a.size, b.size
    nan = {"auroc": float("nan"), "se": float("nan"), "ci_low": float("nan"), "ci_high": float("nan")}
    if n < 2 or m < 2:
        return nan | ({"auroc": auroc(a, b)} if n and m else {})
    z = stats.rankdata(np.concatenate([b, a]))
    # structural components: v_new[i] = share of known agents below new agent i (ties half), and
    # v_known[j] = share of new agents above known agent j
    v_new = (z[:m] - stats.rankdata(b)) / n
    v_known = 1.0 - (z[m:] - stats.rankdata(a)) / m
    auc = float(v_new.mean())
    se = math.sqrt(v_new.var(ddof=1) / m + v_known.var(ddof=1) / n)
    half = stats.norm.ppf(0.5 + level / 2.0) * se
    return {"auroc": auc, "se": se, "ci_low": max(0.0, auc - half), "ci_high": min(1.0, auc + half)}


def ranking_quality(signal, error, scenario_ids=None, errors: dict | None = None) -> dict[str, float]:
    """Spearman (per agent, and per scenario when ids are given) and R-AUC gap closure of one signal.

    ``error`` is minADE; ``errors`` may add others by name (e.g. {"minFDE": ...}) for extra Spearman
    columns."""
    out = {"spearman_minADE": spearman(signal, error), "gap_closure_minADE": gap_closure(signal, error)}
    for name, err in (errors or {}).items():
        out[f"spearman_{name}"] = spearman(signal, err)
    if scenario_ids is not None:
        s_max, e_mean = per_scenario(scenario_ids, signal, error)
        out["spearman_minADE_scenario"] = spearman(s_max, e_mean)
        out["gap_closure_minADE_scenario"] = gap_closure(s_max, e_mean)
    return out


def ranking_warning(rho: float) -> str | None:
    """A plain sentence when a signal does not rank errors (NaN or |rho| < WEAK_RANKING_RHO)."""
    if rho is None or (isinstance(rho, float) and math.isnan(rho)):
        return "U-quality unknown: no labelled agents to compare U with"
    if rho < WEAK_RANKING_RHO:
        return (f"U does not rank errors on these labels (Spearman(U, minADE) = {rho:.2f} < {WEAK_RANKING_RHO}): "
                "selecting by U here is close to selecting at random")
    return None


__all__ = ["WEAK_RANKING_RHO", "auroc", "auroc_interval", "gap_closure", "per_scenario", "ranking_quality", "ranking_warning",
           "spearman"]
