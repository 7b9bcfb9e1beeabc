"""Trajectory-forecasting metrics (REFERENCE.md section 3). Pure numpy, per agent + aggregates.

Shapes: A agents, K modes, T future steps. ``pred`` [A, K, T, 2], ``gt`` [A, T, 2], ``valid`` [A, T]
(bool; agents with no valid step are excluded by callers), ``pi`` [A, K] mode probabilities.
Distances in metres. ADE averages over the valid steps; FDE uses each agent's last valid step.
"""

from __future__ import annotations

import numpy as np

MISS_THRESHOLD_M = 2.0


def _np(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def displacement_errors(pred, gt, valid) -> tuple[np.ndarray, np.ndarray]:
    """Per agent and mode: (ADE [A, K], FDE [A, K])."""
    pred, gt, valid = _np(pred).astype(np.float64), _np(gt).astype(np.float64), _np(valid).astype(bool)
    dist = np.linalg.norm(pred - gt[:, None], axis=-1)  # [A, K, T]
    w = valid[:, None, :].astype(np.float64)
    ade = (dist * w).sum(-1) / np.maximum(w.sum(-1), 1.0)
    t = valid.shape[1]
    last = t - 1 - np.argmax(valid[:, ::-1], axis=1)  # last valid step per agent
    fde = np.take_along_axis(dist, last[:, None, None].repeat(dist.shape[1], 1), axis=2)[..., 0]
    return ade, fde


def agent_metrics(pred, gt, valid, pi) -> dict[str, np.ndarray]:
    """Per-agent metrics; the best mode is chosen by FDE (HiVT / QCNet convention)."""
    ade, fde = displacement_errors(pred, gt, valid)
    pi = _np(pi).astype(np.float64)
    best = np.argmin(fde, axis=1)
    rows = np.arange(ade.shape[0])
    min_fde = fde[rows, best]
    p_best = pi[rows, best]
    return {
        "minADE": ade[rows, best],
        "minFDE": min_fde,
        "wADE": (pi * ade).sum(1),
        "wFDE": (pi * fde).sum(1),
        "miss": (min_fde > MISS_THRESHOLD_M).astype(np.float64),
        "brier_minFDE": min_fde + (1.0 - p_best) ** 2,
        "best_mode": best,
        "confidence": pi.max(1),
        "correct": (np.argmax(pi, axis=1) == best).astype(np.float64),
    }


def expected_calibration_error(confidence, correct, bins: int = 15) -> float:
    """ECE (Guo et al. 2017) with equal-width bins over (0, 1]."""
    confidence, correct = _np(confidence).astype(np.float64), _np(correct).astype(np.float64)
    if confidence.size == 0:
        return float("nan")
    edges = np.linspace(0.0, 1.0, bins + 1)
    b = np.clip(np.digitize(confidence, edges[1:-1], right=True), 0, bins - 1)
    ece = 0.0
    for i in range(bins):
        m = b == i
        if m.any():
            ece += m.mean() * abs(correct[m].mean() - confidence[m].mean())
    return float(ece)


def rejection_curve(error, uncertainty) -> np.ndarray:
    """Shifts retention curve: value at retained fraction f = (sum of retained errors) / N.

    Samples are sorted by ascending uncertainty; the most certain f*N are kept, the rest go to an
    oracle (error 0). Returns N+1 values for f = 0, 1/N, ..., 1. Samples with tied uncertainty are
    retained in random order in expectation: inside a tie group every error is replaced by the
    group mean (so a constant uncertainty gives exactly the random curve, whatever the data order).
    """
    error, uncertainty = _np(error).astype(np.float64).ravel(), _np(uncertainty).astype(np.float64).ravel()
    if error.shape != uncertainty.shape:
        raise ValueError(f"error and uncertainty differ in size: {error.shape} vs {uncertainty.shape}")
    order = np.argsort(uncertainty, kind="stable")
    n = error.size
    e, u = error[order], uncertainty[order]
    if n > 1 and (u[1:] == u[:-1]).any():
        starts = np.flatnonzero(np.concatenate([[True], u[1:] != u[:-1]]))
        sums = np.add.reduceat(e, starts)
        counts = np.diff(np.concatenate([starts, [n]]))
        e = np.repeat(sums / counts, counts)
    return np.concatenate([[0.0], np.cumsum(e)]) / max(n, 1)


def r_auc(error, uncertainty) -> float:
    """Area under the rejection curve: the mean of its N+1 points (lower is better)."""
    return float(rejection_curve(error, uncertainty).mean())


def r_auc_references(error) -> dict[str, float]:
    """Random and oracle R-AUC for these errors.

    random: the expectation over random orderings, exactly mean_error / 2 (the expected curve is
    the straight line i/N * mean_error, whose mean over i = 0..N is mean_error / 2).
    oracle: uncertainty = error (the best achievable ordering).
    """
    error = _np(error).astype(np.float64).ravel()
    if error.size == 0:
        return {"random": float("nan"), "oracle": float("nan")}
    return {"random": float(error.mean() / 2.0), "oracle": r_auc(error, error)}


def reliability_bins(confidence, correct, bins: int = 15) -> dict[str, np.ndarray]:
    """Per equal-width bin over (0, 1]: mean confidence, accuracy, count (NaN where empty)."""
    confidence, correct = _np(confidence).astype(np.float64), _np(correct).astype(np.float64)
    edges = np.linspace(0.0, 1.0, bins + 1)
    b = np.clip(np.digitize(confidence, edges[1:-1], right=True), 0, bins - 1)
    count = np.bincount(b, minlength=bins).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        conf = np.bincount(b, weights=confidence, minlength=bins) / count
        acc = np.bincount(b, weights=correct, minlength=bins) / count
    return {"edges": edges, "confidence": conf, "accuracy": acc, "count": count}


def aggregate(per_agent: dict[str, np.ndarray], uncertainty=None, bins: int = 15) -> dict[str, float]:
    """Dataset-level numbers from :func:`agent_metrics` output (+ R-AUC when ``uncertainty`` given)."""
    out = {
        "minADE": float(per_agent["minADE"].mean()),
        "minFDE": float(per_agent["minFDE"].mean()),
        "wADE": float(per_agent["wADE"].mean()),
        "wFDE": float(per_agent["wFDE"].mean()),
        "MR": float(per_agent["miss"].mean()),
        "brier_minFDE": float(per_agent["brier_minFDE"].mean()),
        "ECE": expected_calibration_error(per_agent["confidence"], per_agent["correct"], bins),
        "agents": int(per_agent["minADE"].size),
    }
    if uncertainty is not None:
        u = _np(uncertainty)
        out["minADE_RAUC"] = r_auc(per_agent["minADE"], u)
        out["wADE_RAUC"] = r_auc(per_agent["wADE"], u)
        ref_min = r_auc_references(per_agent["minADE"])
        ref_w = r_auc_references(per_agent["wADE"])
        out["minADE_RAUC_random"], out["minADE_RAUC_oracle"] = ref_min["random"], ref_min["oracle"]
        out["wADE_RAUC_random"], out["wADE_RAUC_oracle"] = ref_w["random"], ref_w["oracle"]
    return out
