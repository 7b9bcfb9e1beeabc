"""Label efficiency in the units a data-ops team budgets in (protocol v2, "Statistics and reports").

- **label efficiency** of a strategy: the smallest added fraction of the pool whose mean test minADE
  reaches Full-from-Base's mean, by linear interpolation on the strategy's learning curve
  (Base at 0, then each budget); "not reached" when no point of the curve reaches it.
- **error per stored byte**: every row's mean test minADE against the mean bytes of its labelled
  set (seed split + selection, the scenarios' on-disk bytes in the pool's shards), and the error
  reduction per added megabyte against the Base — the "value" the retention planner trades
  against storage.
- **labelled agents**: budgets are counted in scenarios, and a ranked strategy scores a scenario
  by the max over its scored agents, which favours crowded scenes; so each row also reports its
  labelled scored agents and the scored agents per added scenario (Random's is the pool's mean).
- **at equal labelled agents**: each ranked row against Random's learning curve in labelled scored
  agents (Base, Random's rows, Full-from-Base), linearly interpolated per seed at the row's labelled
  agents and paired over the seeds (a seed whose row lies beyond Random's curve is not matched). It
  answers "better-chosen labels, or just more of them?"; the interpolation between measured points is
  an assumption, so it is exploratory beside the protocol's equal-scenario comparison.
"""

from __future__ import annotations

import numpy as np

from curator.experiment.statistics import paired_ci

MB = 1e6


def reach_fraction(curve: list[tuple[float, float]], target: float) -> float | None:
    """The smallest x at which the piecewise-linear ``curve`` ([(x, y)], x ascending) first has
    ``y <= target``; None when it never does."""
    pts = sorted(curve)
    if not pts:
        return None
    if pts[0][1] <= target:
        return float(pts[0][0])
    for (x0, y0), (x1, y1) in zip(pts, pts[1:]):
        if y1 <= target:
            return float(x0 + (target - y0) * (x1 - x0) / (y1 - y0))  # y0 > target >= y1, so y1 < y0
    return None


def label_efficiency(base_mean: float, curves: dict[str, list[tuple[float, float]]], target: float,
                     seed_fraction: float) -> dict[str, dict]:
    """Per strategy (``curves``: its (added fraction, mean test minADE) points): the added and labelled
    fractions needed to reach ``target`` (Full-from-Base's mean test minADE), or the best reached."""
    out = {}
    for strat, pts in curves.items():
        curve = [(0.0, base_mean)] + list(pts)
        f = reach_fraction(curve, target)
        best = min(curve, key=lambda p: p[1])
        out[strat] = {"reached": f is not None, "added_fraction": f,
                      "labelled_fraction": None if f is None else seed_fraction + f,
                      "best_minADE": best[1], "best_at_added_fraction": best[0], "target_minADE": target}
    return out


def labelled_total(train_ids: list[str], sizes: dict[str, int]) -> int:
    """The summed per-scenario figure ``sizes`` (bytes, or scored agents) of ``train_ids``."""
    return int(sum(sizes.get(i, 0) for i in train_ids))


def error_per_byte(rows: dict[str, dict], base_label: str) -> dict[str, dict]:
    """Per row: mean labelled MB, mean test minADE and the minADE reduction per added MB vs the Base;
    with ``agents`` and ``scenarios`` also the mean labelled scored agents and the scored agents per
    added scenario (over the seeds pooled: added agents / added scenarios).

    ``rows[label]`` holds ``bytes`` and ``minADE`` per seed, optionally ``agents`` and ``scenarios``."""
    base = rows[base_label]
    b_mb, b_err = float(np.mean(base["bytes"])) / MB, float(np.mean(base["minADE"]))
    out = {}
    for label, r in rows.items():
        mb, err = float(np.mean(r["bytes"])) / MB, float(np.mean(r["minADE"]))
        added = mb - b_mb
        out[label] = {"labelled_MB": mb, "minADE": err, "added_MB": added,
                      "minADE_gain_per_added_MB": (b_err - err) / added if added > 0 else None}
        if "agents" in r and "agents" in base:
            add_scn = float(np.sum(r["scenarios"]) - np.sum(base["scenarios"]))
            add_agents = float(np.sum(r["agents"]) - np.sum(base["agents"]))
            out[label].update(labelled_agents=float(np.mean(r["agents"])),
                              agents_per_added_scenario=add_agents / add_scn if add_scn > 0 else None)
    return out


def random_at_equal_agents(rows: dict[str, dict], curve_labels: list[str], compare: list[str]) -> dict[str, dict]:
    """Per row of ``compare``: its test minADE minus Random's at the same labelled scored agents, paired
    over the seeds. ``rows[label]`` holds ``agents`` and ``minADE`` per seed (the same seed order in every
    row); ``curve_labels`` are the rows of Random's curve (Base, Random's budgets, Full-from-Base), read
    per seed as (agents, minADE) points and interpolated linearly. A seed whose row has fewer agents than
    the curve's first point or more than its last is left out (no extrapolation)."""
    seeds = len(rows[curve_labels[0]]["minADE"])
    out = {}
    for label in compare:
        got, ref = [], []
        for k in range(seeds):
            pts = sorted((rows[c]["agents"][k], rows[c]["minADE"][k]) for c in curve_labels)
            xs, ys = [p[0] for p in pts], [p[1] for p in pts]
            a = rows[label]["agents"][k]
            if xs[0] <= a <= xs[-1]:
                got.append(rows[label]["minADE"][k])
                ref.append(float(np.interp(a, xs, ys)))
        out[label] = {**paired_ci(got, ref), "seeds_matched": len(got), "seeds": seeds,
                      "labelled_agents": float(np.mean(rows[label]["agents"]))}
    return out


__all__ = ["error_per_byte", "label_efficiency", "labelled_total", "random_at_equal_agents", "reach_fraction"]
