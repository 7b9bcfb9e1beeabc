"""The report's figures (``curator.plots``): galleries of the most uncertain and the highest-error
agents of the primary row, a t-SNE of latent features, rejection curves and a reliability diagram."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from curator import plots
from curator.evaluation.features import FeatureSet, to_world
from curator.evaluation.rows import RowData, RowSet
from curator.plots import _percentile_rank
from model.metrics import agent_metrics
from storage.scenario import Scenario

NUM_GALLERY = 4


def primary_row(rows: list[RowData]) -> RowData:
    """The row the galleries show: an evidential model, else any model, else one with latents."""
    for pred in (
        lambda r: r.method == "model" and r.spec.head == "evidential",
        lambda r: r.method == "model",
        lambda r: r.latent is not None,
    ):
        for r in rows:
            if pred(r):
                return r
    return rows[0]


def gallery_entries(
    row: RowData, order: np.ndarray, fs: FeatureSet, scenarios: list[Scenario], err: np.ndarray, what: str
) -> list:
    """Up to ``NUM_GALLERY`` (scenario, prediction, agent, caption) panels, taking agents in ``order``."""
    entries, seen, seen_tracks = [], set(), set()
    pct = _percentile_rank(row.u)
    for i in order:
        s = int(fs.scene[i])
        # one panel per scene and per track: overlapping ETH/UCY windows (stride 0.4 s) would
        # otherwise show the same pedestrian several times
        track = (scenarios[s].source, scenarios[s].city, str(scenarios[s].track_ids[int(fs.agent_row[i])]))
        if s in seen or track in seen_tracks:
            continue
        seen.add(s)
        seen_tracks.add(track)
        idx = np.flatnonzero(fs.scene == s)
        pred = {
            "agent_index": fs.agent_row[idx],
            "modes": to_world(row.loc[idx], fs, idx),
            "probs": row.pi[idx],
            "uncertainty": row.u[idx],
            "error": err[idx],
        }
        scn = scenarios[s]
        a = int(fs.agent_row[i])
        caption = (
            f"{what} #{len(entries) + 1}: {scn.scenario_id} / {scn.track_ids[a]} - U {row.u[i]:.3g} "
            f"(pct {pct[i]:.0f}), minADE {err[i]:.2f} m"
        )
        entries.append((scn, pred, a, caption))
        if len(entries) == NUM_GALLERY:
            break
    return entries


def make_figures(rowset: RowSet, scenarios: list[Scenario], staging: Path, seed: int) -> list[str]:
    """Write every figure into ``staging``; returns their file names."""
    rows, fs_by_row = rowset.rows, rowset.features
    files = []
    prim = primary_row(rows)
    fs = fs_by_row[prim.name]
    m = agent_metrics(prim.loc, fs.y, fs.y_valid, prim.pi)
    err = m["minADE"]
    err_max = float(np.quantile(err, 0.99)) if err.size else 1.0
    for fname, order, what in (
        ("trajectories_uncertain.png", np.argsort(-prim.u, kind="stable"), "most uncertain"),
        ("trajectories_error.png", np.argsort(-err, kind="stable"), "highest error"),
    ):
        entries = gallery_entries(prim, order, fs, scenarios, err, what)
        plots.plot_agent_gallery(entries, staging / fname, f"{prim.name}: {what} agents", prim.u, err_max)
        files.append(fname)
    lat_row = prim if prim.latent is not None else next((r for r in rows if r.latent is not None), None)
    if lat_row is not None:
        plots.plot_tsne(
            lat_row.latent,
            lat_row.u,
            staging / "tsne.png",
            seed=seed,
            title=f"t-SNE of latent features, {lat_row.name}",
        )
        files.append("tsne.png")
    methods, rel = {}, {}
    for r in rows:
        fr = fs_by_row[r.name]
        mm = agent_metrics(r.loc, fr.y, fr.y_valid, r.pi)
        methods[r.name] = {"minADE": mm["minADE"], "wADE": mm["wADE"], "uncertainty": r.u}
        if r.method != "error-regression":  # it shares its model's probabilities (same curve)
            rel[r.name] = {"confidence": mm["confidence"], "correct": mm["correct"]}
    plots.plot_rejection_curves(methods, staging / "rejection_curves.png")
    plots.plot_reliability(rel, staging / "reliability.png")
    files += ["rejection_curves.png", "reliability.png"]
    return files
