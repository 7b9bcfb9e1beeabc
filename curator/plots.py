"""Report figures (matplotlib, Agg backend, PNG): trajectories, t-SNE of latents, rejection curves,
reliability diagram. ``curator.evaluate`` calls these; ``plot_scene`` renders one scene for the API.

Conventions of the trajectory plots: map lanes light grey, observed history black, ground-truth
future green, predicted modes red with opacity = mode probability; each predicted agent gets a
marker at its last observed position, coloured by its uncertainty (left panel, percentile rank
among the agents being compared) and by its error (right panel, metres).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from storage.scenario import Scenario

LANE_COLOUR = "#d0d0d0"
HIST_COLOUR = "black"
GT_COLOUR = "#2ca02c"
PRED_COLOUR = "#d62728"
CONTEXT_COLOUR = "#999999"
U_CMAP = "viridis"
ERR_CMAP = "magma_r"


def pyplot():
    """``matplotlib.pyplot`` on the file-only Agg backend (imported on first use: it is slow to import)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _percentile_rank(v: np.ndarray, ref: np.ndarray | None = None) -> np.ndarray:
    """Percentile (0-100) of each value of ``v`` within ``ref`` (default ``v``)."""
    v = np.asarray(v, np.float64)
    ref = np.asarray(v if ref is None else ref, np.float64)
    ref = np.sort(ref[np.isfinite(ref)])
    if ref.size == 0:
        return np.full_like(v, np.nan)
    lo = np.searchsorted(ref, v, side="left")
    hi = np.searchsorted(ref, v, side="right")
    return np.where(np.isfinite(v), 100.0 * (lo + hi) / (2.0 * ref.size), np.nan)


# ------------------------------------------------------------------------------------------------
# scene drawing
# ------------------------------------------------------------------------------------------------
def _prediction_arrays(prediction) -> dict[str, np.ndarray]:
    """Normalise predictions to arrays: agent_index [n], modes [n, K, T, 2] (world), probs [n, K],
    uncertainty [n], error [n] (NaN where unknown).

    Accepts a dict of arrays (keys ``agent_index``, ``modes``, ``probs``, optional ``uncertainty``,
    ``error``), a pyarrow Table / list of row dicts as written by ``curator.predict.predict_tables``
    (``agent_index``, ``modes_world`` flat K*T*2, ``mode_probs``, ``u_agent``, ``minADE``).
    """
    if isinstance(prediction, Mapping) and "modes" in prediction:
        d = prediction
        modes = np.asarray(d["modes"], np.float64)
        n = modes.shape[0]
        probs = np.asarray(d.get("probs", np.full(modes.shape[:2], 1.0 / modes.shape[1])), np.float64)
        return {
            "agent_index": np.asarray(d["agent_index"], np.int64).reshape(n),
            "modes": modes,
            "probs": probs,
            "uncertainty": np.asarray(d.get("uncertainty", np.full(n, np.nan)), np.float64).reshape(n),
            "error": np.asarray(d.get("error", np.full(n, np.nan)), np.float64).reshape(n),
        }
    if hasattr(prediction, "to_pylist"):  # pyarrow Table
        rows = prediction.to_pylist()
    else:
        rows = list(prediction)
    if not rows:
        return {
            "agent_index": np.zeros(0, np.int64),
            "modes": np.zeros((0, 1, 1, 2)),
            "probs": np.zeros((0, 1)),
            "uncertainty": np.zeros(0),
            "error": np.zeros(0),
        }
    probs = np.array([r["mode_probs"] for r in rows], np.float64)
    k = probs.shape[1]
    flat = np.array([r["modes_world"] for r in rows], np.float64)
    modes = flat.reshape(len(rows), k, -1, 2)

    def col(name):
        return np.array([np.nan if r.get(name) is None else r[name] for r in rows], np.float64)

    return {
        "agent_index": np.array([r["agent_index"] for r in rows], np.int64),
        "modes": modes,
        "probs": probs,
        "uncertainty": col("u_agent"),
        "error": col("minADE"),
    }


def _draw_lanes(ax, scn: Scenario) -> None:
    vm = scn.map
    if vm is None or vm.num_lanes == 0:
        return
    from matplotlib.collections import LineCollection

    segs = [vm.lane(i) for i in range(vm.num_lanes) if len(vm.lane(i)) > 1]
    ax.add_collection(LineCollection(segs, colors=LANE_COLOUR, linewidths=0.8, zorder=0))


def _draw_scene(
    ax,
    scn: Scenario,
    pred: dict[str, np.ndarray],
    values: np.ndarray,
    norm,
    cmap: str,
    focus: int | None = None,
    window: float | None = None,
    context: bool = True,
):
    """Draw one panel; returns the scatter (for a colour bar).

    With a ``focus`` agent the view is zoomed on it: a square around its history, ground truth and
    modes (plus a margin), at least ``window`` metres wide; ``window=None`` takes 15 % of the
    scene's extent (one number for metres-scale pedestrians and 100-metre road scenes alike)."""
    _draw_lanes(ax, scn)
    predicted = set(pred["agent_index"].tolist())
    if context:  # the other agents' history, faint
        _draw_context(ax, scn, predicted)
    pts = [_draw_agent(ax, scn, pred, j, a, focus) for j, a in enumerate(pred["agent_index"])]
    sc = _draw_markers(ax, pred, pts, values, norm, cmap, focus)
    if focus is not None and focus in predicted:
        _zoom_on_focus(ax, scn, pred, focus, window)
    else:
        _fit_view(ax, scn, pred)
    ax.set_aspect("equal", adjustable="box")
    ax.tick_params(labelsize=7)
    return sc


def _draw_context(ax, scn: Scenario, predicted: set) -> None:
    """The history of every agent that is not predicted, faint."""
    obs = scn.num_observed
    for i in range(scn.num_agents):
        if i in predicted:
            continue
        v = scn.valid[i, :obs]
        if v.sum() > 1:
            ax.plot(scn.positions[i, :obs][v, 0], scn.positions[i, :obs][v, 1], color=CONTEXT_COLOUR, lw=0.6,
                    alpha=0.6, zorder=1)


def _draw_agent(ax, scn: Scenario, pred: dict[str, np.ndarray], j: int, a, focus: int | None) -> np.ndarray:
    """Predicted agent ``a`` (row ``j`` of ``pred``): its history, ground truth and modes (alpha by
    probability); returns where its marker goes (the last observed position, else the first mode's start)."""
    obs = scn.num_observed
    v_obs = scn.valid[a, :obs]
    hist = scn.positions[a, :obs][v_obs]
    lw = 1.8 if a == focus else 1.0
    if len(hist):
        ax.plot(hist[:, 0], hist[:, 1], color=HIST_COLOUR, lw=lw, zorder=3)
    v_fut = scn.valid[a, obs:]
    gt = scn.positions[a, obs:][v_fut]
    if len(gt):
        ax.plot(np.r_[hist[-1:, 0], gt[:, 0]] if len(hist) else gt[:, 0],
                np.r_[hist[-1:, 1], gt[:, 1]] if len(hist) else gt[:, 1], color=GT_COLOUR, lw=lw, zorder=4)
    pmax = max(float(pred["probs"][j].max()), 1e-9)
    for k in range(pred["modes"].shape[1]):
        p = float(pred["probs"][j, k])
        alpha = (float(np.clip(p / pmax, 0.08, 1.0)) if a != focus
                 else float(np.clip(0.15 + 0.85 * p / pmax, 0, 1)))
        m = pred["modes"][j, k]
        start = hist[-1:] if len(hist) else m[:1]
        ax.plot(np.r_[start[:, 0], m[:, 0]], np.r_[start[:, 1], m[:, 1]], color=PRED_COLOUR, lw=lw * 0.9,
                alpha=alpha, zorder=5)
    return hist[-1] if len(hist) else pred["modes"][j, 0, 0]


def _draw_markers(ax, pred: dict[str, np.ndarray], pts: list, values: np.ndarray, norm, cmap: str,
                  focus: int | None):
    """One marker per predicted agent, coloured by ``values``; returns the scatter."""
    pts = np.asarray(pts).reshape(-1, 2)
    sizes = np.where(pred["agent_index"] == focus, 130, 60) if focus is not None else np.full(len(pts), 60)
    # markers under the predicted modes (so that short modes of slow agents stay visible), large
    # enough that their colour still shows around the modes' start; NaN values (no ground truth) grey
    import matplotlib

    cm = matplotlib.colormaps[cmap].with_extremes(bad="#bbbbbb")
    return ax.scatter(pts[:, 0], pts[:, 1], c=np.asarray(values, np.float64), cmap=cm, norm=norm, s=sizes,
                      edgecolors="k", linewidths=0.6, zorder=4.5, plotnonfinite=True)


def _zoom_on_focus(ax, scn: Scenario, pred: dict[str, np.ndarray], focus: int, window: float | None) -> None:
    """A square around the focus agent's track and modes, at least ``window`` metres wide."""
    j = int(np.flatnonzero(pred["agent_index"] == focus)[0])
    v = scn.valid[focus]
    traj = np.concatenate([scn.positions[focus][v], pred["modes"][j].reshape(-1, 2)])
    lo, hi = traj.min(0), traj.max(0)
    c = (lo + hi) / 2
    if window is None:
        everything = scn.positions[scn.valid]
        scene_extent = float((everything.max(0) - everything.min(0)).max()) if len(everything) else 0.0
        window = max(0.15 * scene_extent, 4.0)
    extent = float((hi - lo).max())
    half = max(window / 2, 0.6 * extent + 0.5)
    ax.set_xlim(c[0] - half, c[0] + half)
    ax.set_ylim(c[1] - half, c[1] + half)


def _fit_view(ax, scn: Scenario, pred: dict[str, np.ndarray]) -> None:
    """A square holding every predicted agent's track and modes, plus 5 m."""
    allp = [scn.positions[a][scn.valid[a]] for a in pred["agent_index"]]
    allp = np.concatenate(allp + [pred["modes"].reshape(-1, 2)]) if allp else pred["modes"].reshape(-1, 2)
    if len(allp):
        lo, hi = allp.min(0), allp.max(0)
        c, half = (lo + hi) / 2, float((hi - lo).max()) / 2 + 5.0
        ax.set_xlim(c[0] - half, c[0] + half)
        ax.set_ylim(c[1] - half, c[1] + half)


def _legend_handles():
    from matplotlib.lines import Line2D

    return [
        Line2D([], [], color=HIST_COLOUR, label="history"),
        Line2D([], [], color=GT_COLOUR, label="ground truth"),
        Line2D([], [], color=PRED_COLOUR, label="predicted modes (opacity = p)"),
        Line2D([], [], color=CONTEXT_COLOUR, lw=0.6, label="other agents (history)"),
        Line2D([], [], color=LANE_COLOUR, label="lanes"),
    ]


def _two_panels(fig, axes, scn, pred, u_ref, err_max, focus=None):
    from matplotlib.colors import Normalize

    u_pct = _percentile_rank(pred["uncertainty"], u_ref)
    sc = _draw_scene(axes[0], scn, pred, u_pct, Normalize(0, 100), U_CMAP, focus)
    fig.colorbar(sc, ax=axes[0], fraction=0.046, pad=0.02).set_label("uncertainty percentile", fontsize=7)
    sc = _draw_scene(axes[1], scn, pred, pred["error"], Normalize(0, max(err_max, 1e-6)), ERR_CMAP, focus)
    fig.colorbar(sc, ax=axes[1], fraction=0.046, pad=0.02).set_label(
        "minADE (m; grey = no ground truth)", fontsize=7
    )


def plot_scene(
    scenario: Scenario, prediction, path: str | Path, title: str | None = None, focus: int | None = None
) -> Path:
    """One scene's trajectory plot (two panels: agents coloured by uncertainty / by error).

    ``prediction``: rows of ``curator.predict.predict_tables`` (a pyarrow Table or list of dicts,
    one scene's rows) or a dict of arrays ``agent_index [n]``, ``modes [n, K, T, 2]`` (world frame),
    ``probs [n, K]``, optional ``uncertainty [n]``, ``error [n]``. ``focus``: scenario row of an
    agent to highlight and zoom on.
    """
    plt = pyplot()
    pred = _prediction_arrays(prediction)
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.2))
    err = pred["error"][np.isfinite(pred["error"])]
    _two_panels(fig, axes, scenario, pred, None, float(err.max()) if err.size else 1.0, focus)
    axes[0].set_title("coloured by uncertainty", fontsize=9)
    axes[1].set_title("coloured by error", fontsize=9)
    fig.suptitle(title or f"scenario {scenario.scenario_id}", fontsize=10)
    fig.legend(handles=_legend_handles(), loc="lower center", ncol=5, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.07, 1, 0.96))
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_agent_gallery(
    entries: Sequence[tuple[Scenario, dict, int, str]],
    path: str | Path,
    title: str,
    u_ref: np.ndarray,
    err_max: float,
) -> Path:
    """Rows of (scenario, prediction arrays of that scene, focus agent row, caption); each row has
    the uncertainty panel (left) and the error panel (right), zoomed on the focus agent."""
    plt = pyplot()
    n = max(1, len(entries))
    fig, axes = plt.subplots(n, 2, figsize=(10, 4.6 * n), squeeze=False)
    for row, (scn, pred, focus, caption) in zip(axes, entries):
        _two_panels(fig, row, scn, pred, u_ref, err_max, focus)
        row[0].set_title(f"{caption}\ncoloured by uncertainty", fontsize=8)
        row[1].set_title(f"{caption}\ncoloured by error", fontsize=8)
    for row in axes[len(entries) :]:
        for ax in row:
            ax.axis("off")
    fig.suptitle(title, fontsize=11)
    fig.legend(handles=_legend_handles(), loc="lower center", ncol=5, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.03 if n > 1 else 0.06, 1, 1 - 0.04 / n))
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


# ------------------------------------------------------------------------------------------------
# t-SNE of latent features
# ------------------------------------------------------------------------------------------------
def knn_log_density(x: np.ndarray, k: int = 10) -> np.ndarray:
    """-log(mean distance to the k nearest neighbours) in the standardised feature space (a
    monotone proxy of the kNN density estimate k / (N * volume of the k-NN ball))."""
    from sklearn.neighbors import NearestNeighbors

    x = np.asarray(x, np.float64)
    n = x.shape[0]
    if n < 2:
        return np.zeros(n)
    xs = (x - x.mean(0)) / np.maximum(x.std(0), 1e-9)
    k = min(k, n - 1)
    dist, _ = NearestNeighbors(n_neighbors=k + 1).fit(xs).kneighbors(xs)
    return -np.log(np.maximum(dist[:, 1:].mean(1), 1e-12))


def plot_tsne(
    latent: np.ndarray,
    uncertainty: np.ndarray,
    path: str | Path,
    seed: int = 0,
    max_points: int = 2000,
    k: int = 10,
    title: str = "t-SNE of latent features",
) -> Path:
    """2-D t-SNE (seeded, subsampled to ``max_points``) coloured by uncertainty and by kNN density."""
    from matplotlib.colors import Normalize
    from sklearn.manifold import TSNE

    plt = pyplot()
    latent = np.asarray(latent, np.float64)
    u = np.asarray(uncertainty, np.float64)
    n = latent.shape[0]
    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(n, max_points, replace=False)) if n > max_points else np.arange(n)
    x, u = latent[idx], u[idx]
    fig, axes = plt.subplots(1, 2, figsize=(11, 5))
    if x.shape[0] >= 5:
        perplexity = float(min(30.0, (x.shape[0] - 1) / 3.0))
        emb = TSNE(n_components=2, perplexity=perplexity, init="pca", random_state=seed).fit_transform(
            (x - x.mean(0)) / np.maximum(x.std(0), 1e-9)
        )
        dens = knn_log_density(x, k)
        for ax, val, cmap, label, norm in (
            (axes[0], _percentile_rank(u), U_CMAP, "uncertainty percentile", Normalize(0, 100)),
            (axes[1], dens, "plasma", f"log kNN density (k={min(k, x.shape[0] - 1)}, latent space)", None),
        ):
            order = np.argsort(val)  # high values drawn last (on top)
            sc = ax.scatter(
                emb[order, 0], emb[order, 1], c=val[order], cmap=cmap, norm=norm, s=6, linewidths=0
            )
            fig.colorbar(sc, ax=ax, fraction=0.046, pad=0.02).set_label(label, fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
        axes[0].set_title("coloured by uncertainty", fontsize=9)
        axes[1].set_title("coloured by local density", fontsize=9)
    else:
        for ax in axes:
            ax.text(0.5, 0.5, f"too few agents for t-SNE ({x.shape[0]})", ha="center", va="center")
            ax.axis("off")
    fig.suptitle(f"{title} ({x.shape[0]} agents)", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ------------------------------------------------------------------------------------------------
# rejection curves and reliability
# ------------------------------------------------------------------------------------------------
def _downsample_curve(curve: np.ndarray, points: int = 600) -> tuple[np.ndarray, np.ndarray]:
    n = curve.size - 1
    f = np.arange(n + 1) / max(n, 1)
    if curve.size <= points:
        return f, curve
    i = np.unique(np.linspace(0, n, points).round().astype(int))
    return f[i], curve[i]


def _colours(n: int) -> list:
    import matplotlib

    cmap = matplotlib.colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(i % cmap.N) for i in range(n)]


def plot_rejection_curves(methods: Mapping[str, Mapping[str, np.ndarray]], path: str | Path) -> Path:
    """``methods[name] = {"minADE": err, "wADE": err, "uncertainty": u}``. One panel per error; each
    method solid; random reference dotted and oracle dashed, thin, in the colour of the first row
    of each group of rows with (nearly, mean within 2 %) the same errors: rows built on one model
    share references. Legends sit below the panels, one entry a line."""
    from model.metrics import r_auc, rejection_curve

    plt = pyplot()
    n = len(methods)
    colours = _colours(n)
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.2 + 0.2 * (n + 2)))
    for ax, key in zip(axes, ("minADE", "wADE")):
        drawn: list[float] = []  # mean errors whose references are drawn
        for i, (name, d) in enumerate(methods.items()):
            col = colours[i]
            err, u = np.asarray(d[key], np.float64), np.asarray(d["uncertainty"], np.float64)
            f, c = _downsample_curve(rejection_curve(err, u))
            ax.plot(f, c, color=col, lw=1.8, label=f"{name} (R-AUC {r_auc(err, u):.3f})", zorder=3)
            me = float(err.mean())
            if any(abs(me - m) <= 0.02 * max(abs(m), 1e-9) for m in drawn):
                continue
            drawn.append(me)
            ax.plot([0, 1], [0, me], color=col, lw=0.9, ls=":", zorder=2)
            f, c = _downsample_curve(rejection_curve(err, err))
            ax.plot(f, c, color=col, lw=0.9, ls="--", zorder=2)
        ax.plot([], [], color="grey", ls=":", label="random (same errors)")
        ax.plot([], [], color="grey", ls="--", label="oracle (uncertainty = error)")
        ax.set_xlabel("retained fraction (most certain first)")
        ax.set_ylabel(f"sum of retained {key} / N (m)")
        ax.set_title(f"{key} rejection curves (lower is better)", fontsize=10)
        ax.set_xlim(0, 1)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        # one column: long row names in two columns ran into the neighbouring panel's legend
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=1, frameon=False)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_reliability(
    methods: Mapping[str, Mapping[str, np.ndarray]], path: str | Path, bins: int = 15
) -> Path:
    """``methods[name] = {"confidence": max_k p_k, "correct": argmax mode is the min-FDE mode}``.
    Top: accuracy vs confidence per non-empty bin (diagonal = calibrated; marker area grows with the
    bin's share of agents); bottom: the fraction of agents per bin."""
    from model.metrics import expected_calibration_error, reliability_bins

    plt = pyplot()
    fig, (ax, axh) = plt.subplots(
        2, 1, figsize=(6.5, 7.5), gridspec_kw={"height_ratios": [3, 1.2]}, sharex=True
    )
    colours = _colours(len(methods))
    ax.plot([0, 1], [0, 1], color="grey", ls="--", lw=1, label="perfect calibration")
    edges = np.linspace(0, 1, bins + 1)
    centres = (edges[:-1] + edges[1:]) / 2
    for i, (name, d) in enumerate(methods.items()):
        col = colours[i]
        rb = reliability_bins(d["confidence"], d["correct"], bins)
        ok = rb["count"] > 0
        ece = expected_calibration_error(d["confidence"], d["correct"], bins)
        ax.plot(rb["confidence"][ok], rb["accuracy"][ok], color=col, lw=1.2, alpha=0.8,
                label=f"{name} (ECE {ece:.3f})")
        share = rb["count"][ok] / max(rb["count"].sum(), 1)
        ax.scatter(rb["confidence"][ok], rb["accuracy"][ok], s=12 + 150 * share, color=col, zorder=3)
        frac = rb["count"] / max(rb["count"].sum(), 1)
        axh.step(centres, frac, where="mid", color=col, lw=1.2)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_ylabel("accuracy (argmax mode = min-FDE mode)")
    ax.set_title(f"reliability of mode probabilities ({bins} bins)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    axh.set_xlabel("confidence = max_k p_k")
    axh.set_ylabel("fraction of agents")
    axh.grid(alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


__all__ = [
    "knn_log_density",
    "plot_agent_gallery",
    "plot_rejection_curves",
    "plot_reliability",
    "plot_scene",
    "plot_tsne",
]
