"""PNG previews of scenes (lanes, crossings, tracks coloured by behaviour)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from storage.scenario import AGENT_TYPE_CODE, LaneType, Scenario, TrackCategory

_BEHAVIOUR_COLOURS = {
    "lane_keeping": "#1f77b4", "turn_left": "#d62728", "turn_right": "#ff7f0e", "lane_change": "#9467bd",
    "sudden_braking": "#e377c2", "yield_to_pedestrian": "#8c564b", "cyclist": "#2ca02c", "u_turn": "#bcbd22",
    "erratic": "#17becf", "": "#7f7f7f",
}


def plot_scenarios(scenarios: Sequence[Scenario], path: str, ncols: int = 3, size: float = 5.0,
                   radius: float | None = None) -> None:
    """Write a PNG grid of scenes to ``path``: lanes grey (intersection lanes lighter, bike lanes
    green), crossings hatched, agents coloured by behaviour with the observed part solid and the
    future dashed, scored agents thicker, the focal agent thickest, pedestrians as dots. Each panel
    is centred on the focal agent (``radius`` metres around it; default: fit its track).

    Needs only matplotlib (imported lazily; no pyplot, so any interactive backend is left alone).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    scenarios = list(scenarios)
    ncols = max(1, min(ncols, len(scenarios)))
    nrows = max(1, int(math.ceil(len(scenarios) / ncols)))
    fig = Figure(figsize=(size * ncols, size * nrows + 0.4))
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False)
    for ax, scn in zip(axes.ravel(), scenarios):
        if scn.map is not None:
            _draw_map(ax, scn)
        _draw_agents(ax, scn)
        _frame_on_focal(ax, scn, radius)
    for ax in axes.ravel()[len(scenarios):]:
        ax.axis("off")
    handles = [Line2D([0], [0], color=c, lw=2, label=k or "context") for k, c in _BEHAVIOUR_COLOURS.items()]
    fig.legend(handles=handles, loc="lower center", ncol=5, fontsize=8)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    fig.savefig(path, dpi=90)


def _draw_map(ax, scn: Scenario) -> None:
    vm = scn.map
    for i in range(vm.num_lanes):
        p = vm.lane(i)
        col = "#b0b0b0" if not vm.is_intersection[i] else "#dadada"
        if vm.lane_type[i] == LaneType.BIKE:
            col = "#a8d8a8"
        ax.plot(p[:, 0], p[:, 1], color=col, lw=0.8, zorder=1)
    for j in range(vm.num_crossings):
        c = vm.crossing(j)
        ax.fill(c[:, 0], c[:, 1], facecolor="none", edgecolor="#999999", hatch="///", lw=0.5, zorder=1)


def _draw_agents(ax, scn: Scenario) -> None:
    obs = scn.num_observed
    ped_code = AGENT_TYPE_CODE["pedestrian"]
    for a in range(scn.num_agents):
        v = scn.valid[a]
        if not v.any():
            continue
        p = scn.positions[a]
        behaviour = str(scn.behaviour[a]) if scn.behaviour is not None else ""
        col = _BEHAVIOUR_COLOURS.get(behaviour, "#7f7f7f")
        focal = scn.category[a] == TrackCategory.FOCAL
        scored = scn.category[a] >= TrackCategory.SCORED
        lw = 2.6 if focal else (1.6 if scored else 0.9)
        alpha = 1.0 if scored else 0.55
        if scn.agent_type[a] == ped_code:
            ax.scatter(p[v, 0], p[v, 1], s=1.5, color="#333333", zorder=3)
            continue
        history = np.flatnonzero(v[:obs])
        future = np.flatnonzero(v[obs - 1:]) + obs - 1
        if len(history):
            ax.plot(p[history, 0], p[history, 1], "-", color=col, lw=lw, alpha=alpha, zorder=4)
        if len(future):
            ax.plot(p[future, 0], p[future, 1], "--", color=col, lw=lw, alpha=alpha, zorder=4)
        last = history[-1] if len(history) else np.flatnonzero(v)[0]
        ax.scatter([p[last, 0]], [p[last, 1]], s=18 if focal else 8, color=col, zorder=5,
                   edgecolors="k" if focal else "none")


def _frame_on_focal(ax, scn: Scenario, radius: float | None) -> None:
    foc = scn.focal_index
    fb = str(scn.behaviour[foc]) if foc is not None and scn.behaviour is not None else "?"
    ax.set_title(f"{scn.scenario_id} {scn.city}\nfocal: {fb} ({scn.rarity or '-'})", fontsize=9)
    ax.set_aspect("equal")
    if foc is not None:
        pv = scn.positions[foc][scn.valid[foc]]
        c = 0.5 * (pv.min(0) + pv.max(0))
        r = radius if radius is not None else max(45.0, 0.5 * np.ptp(pv, 0).max() + 25)
        ax.set_xlim(c[0] - r, c[0] + r)
        ax.set_ylim(c[1] - r, c[1] + r)
    ax.tick_params(labelsize=6)
