"""Statistics over seeds: mean +- std, the paired t interval, nearest-neighbour distances."""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np


def mean_std(values: Iterable[float | None]) -> dict:
    """Mean, sample std (ddof 1; 0 for one value) and the values themselves; None values are skipped."""
    v = np.asarray([x for x in values if x is not None], np.float64)
    if v.size == 0:
        return {"mean": None, "std": None, "n": 0, "values": []}
    return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if v.size > 1 else 0.0, "n": int(v.size),
            "values": [float(x) for x in v]}


def paired_ci(x, y, level: float = 0.95) -> dict:
    """Paired difference ``x - y`` over seeds: mean, sample std, and the ``level`` t interval
    ``mean +- t_{(1+level)/2, n-1} * sd / sqrt(n)`` (None bounds for fewer than 2 pairs)."""
    from scipy import stats  # scipy is slow to import and only the report needs it

    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if x.shape != y.shape:
        raise ValueError(f"paired samples differ in length: {x.shape} vs {y.shape}")
    d = x - y
    n = int(d.size)
    if n == 0:
        return {"mean": None, "sd": None, "n": 0, "ci_low": None, "ci_high": None, "t_crit": None, "p": None}
    mean = float(d.mean())
    if n < 2:
        return {"mean": mean, "sd": None, "n": n, "ci_low": None, "ci_high": None, "t_crit": None, "p": None}
    sd = float(d.std(ddof=1))
    t = float(stats.t.ppf(0.5 + level / 2.0, n - 1))
    half = t * sd / math.sqrt(n)
    if sd > 0:
        p = float(2 * stats.t.sf(abs(mean) / (sd / math.sqrt(n)), n - 1))
    else:
        p = 0.0 if mean != 0 else 1.0
    return {"mean": mean, "sd": sd, "n": n, "ci_low": mean - half, "ci_high": mean + half, "t_crit": t, "p": p,
            "level": level}


def nn_dist(x: np.ndarray) -> np.ndarray:
    """[n] distance of every row of ``x`` [n, d] to its nearest other row (Euclidean)."""
    x = x.astype(np.float64)
    sq = (x * x).sum(1)
    d2 = sq[:, None] + sq[None, :] - 2 * x @ x.T
    np.fill_diagonal(d2, np.inf)
    return np.sqrt(np.maximum(d2.min(1), 0.0))


__all__ = ["mean_std", "nn_dist", "paired_ci"]
