"""``curator report --run RUN``: score distribution, behaviour enrichment, U-vs-error correlation, and
the run's U quality (Spearman, R-AUC gap closure) with a plain warning when U does not rank errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from curator.signal_report import run_u_quality
from storage.scores import ScoreStore


def run_report(store: ScoreStore, run_id: int, out: Path | None = None, top_fraction: float = 0.1,
               agg: str = "max") -> dict:
    """Summary dict (printed as JSON by the CLI) and, with ``out``, PNG plots in that folder."""
    scen = store.scenario_scores(run_id, agg=agg)
    u = scen.column("score").to_numpy()
    qs = np.quantile(u, [0.0, 0.25, 0.5, 0.75, 0.9, 0.99, 1.0]) if u.size else []
    mix = store.behaviour_mix(run_id, top_fraction=top_fraction)
    res: dict = {
        "run": run_id,
        "scenarios": int(u.size),
        "agents": store.count(run_id),
        "scenario_score": {"agg": agg, "mean": float(u.mean()) if u.size else None,
                           "quantiles": dict(zip(["min", "p25", "p50", "p75", "p90", "p99", "max"],
                                                 [float(q) for q in qs]))},
        "enrichment": mix,
    }
    try:
        res["correlation"] = {"agent": store.correlation(run_id, level="agent"),
                              "scenario": store.correlation(run_id, level="scenario", agg=agg)}
    except Exception as exc:  # no ground truth in this run
        res["correlation"] = {"error": str(exc)}
    res["u_quality"] = run_u_quality(store, run_id)  # does U rank errors? (warning: a plain sentence)
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        res["plots"] = _plots(store, run_id, u, mix, out)
    return res


def _plots(store: ScoreStore, run_id: int, u: np.ndarray, mix: dict, out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    ax = axes[0]
    ax.hist(np.log10(np.maximum(u, 1e-12)), bins=60, color="#3b6ea5")
    ax.set_xlabel("log10 scenario U (max over scored agents)")
    ax.set_ylabel("scenarios")
    ax.set_title(f"run {run_id}: score distribution")
    ax = axes[1]
    rows = [r for r in mix.get("behaviours", []) if r.get("behaviour")]
    if rows:
        names = [r["behaviour"] for r in rows]
        pool = [r.get("pool_share", r.get("share_all", 0.0)) for r in rows]
        top = [r.get("top_share", r.get("share_top", 0.0)) for r in rows]
        y = np.arange(len(names))
        ax.barh(y - 0.2, pool, 0.4, label="pool", color="#bbbbbb")
        ax.barh(y + 0.2, top, 0.4, label=f"top {mix['top_fraction']:.0%} by U", color="#c0392b")
        ax.set_yticks(y, names)
        ax.set_xlabel("share of agents")
        ax.legend()
        ax.set_title("behaviour mix: top-U vs pool")
    else:
        ax.text(0.5, 0.5, "no behaviour labels", ha="center", va="center")
        ax.set_axis_off()
    fig.tight_layout()
    p = out / f"run{run_id}_scores.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(str(p))
    return paths
