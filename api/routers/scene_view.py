"""``GET /v1/scenarios/{id}/scene``: one scene as JSON for the dashboard's interactive plot.

Everything the browser needs to draw the scene itself (SVG, zoom/pan, hover a track <-> its table row):
each agent's observed history, its ground-truth future when the scene is labelled, the predicted modes
with their probabilities, its scores from the run's score files (U and friends, by track id), and the
map's lane centrelines and crossings. The scores are the stored ones (what the ranking shows); the
modes come from running the run's model on the one scene (the score files keep no trajectories).

``score_max`` is the maximum ``u_agent`` over the *scored* agents only (the ones the ranking counts);
agents that are present but not scored carry ``scored: false`` and never count towards it.
The PNG of ``GET /v1/scenarios/{id}?plot=png`` stays for reports.
"""

from __future__ import annotations

from typing import Annotated

import numpy as np
from fastapi import APIRouter, Path
from pydantic import BaseModel, Field

from api.deps import AppState, Reader, State
from api.problems import Problem
from api.routers.common import problems
from api.routers.scores import RunId, _snapshot, scenario_rows

router = APIRouter(tags=["dashboard"])

DIGITS = 3  # millimetres: enough for any plot, keeps an AV2 scene's JSON small
Point = list[float]


class Mode(BaseModel):
    probability: float = Field(description="the mode's probability (the model's mixture weight)")
    points: list[Point] = Field(description="predicted future positions, world frame, metres")


class SceneAgent(BaseModel):
    agent_index: int
    track_id: str
    agent_type: str
    scored: bool = Field(description="an evaluated agent (counts towards score_max and the ranking)")
    focal: bool
    predicted: bool = Field(description="present at the last observed step: it has scores and modes")
    behaviour: str | None = None
    u_agent: float | None = None
    aleatoric: float | None = None
    epistemic: float | None = None
    u_cls: float | None = None
    novelty: float | None = None
    minADE: float | None = None
    minFDE: float | None = None
    history: list[Point] = Field(description="observed positions (valid steps only)")
    future: list[Point] | None = Field(None, description="ground-truth future (valid steps); null when unlabelled")
    modes: list[Mode] = Field(default_factory=list, description="predicted modes, most probable first")


class SceneMap(BaseModel):
    lanes: list[list[Point]] = Field(default_factory=list, description="lane centrelines")
    crossings: list[list[Point]] = Field(default_factory=list, description="pedestrian crossing outlines")


class SceneView(BaseModel):
    model_config = {"json_schema_extra": {"examples": [{
        "scenario_id": "syn-000042", "run": 3, "model_id": 2, "shard_id": 1, "source": "synthetic",
        "num_observed": 50, "num_future": 60, "sample_rate_hz": 10.0, "labelled": True, "score_max": 4.2,
        "score_max_track": "a3", "scored_agents": 5, "u_min": 0.4, "bounds": [0.0, 0.0, 50.0, 40.0],
        "agents": [], "map": {"lanes": [], "crossings": []}}]}}
    scenario_id: str
    run: int
    model_id: int
    shard_id: int
    source: str
    num_observed: int
    num_future: int
    sample_rate_hz: float
    labelled: bool = Field(description="some agent has a ground-truth future")
    score_max: float | None = Field(description="max u_agent over the scored agents only")
    score_max_track: str | None = Field(description="the track id of that agent")
    scored_agents: int
    u_min: float | None = Field(description="min u_agent over the scored agents (the colour scale's low end)")
    bounds: list[float] = Field(description="[xmin, ymin, xmax, ymax] of the agents' tracks and modes")
    agents: list[SceneAgent]
    map: SceneMap


def _pts(a: np.ndarray) -> list[Point]:
    return np.round(np.asarray(a, np.float64), DIGITS).tolist()


def _finite(v) -> float | None:
    return None if v is None or not np.isfinite(v) else float(v)


def _predictions(st: AppState, model, scn) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """agent_index -> (probs [K], modes [K, T, 2]) from the run's model on this one scene."""
    from curator.predict import predict_tables

    lm = st.loaded_model(model.uri)
    out: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for t in predict_tables(lm, [scn], batch_size=1, include_modes=True):
        probs = np.asarray(t.column("mode_probs").to_pylist(), np.float64)
        k = probs.shape[1]
        modes = np.asarray(t.column("modes_world").to_pylist(), np.float64).reshape(len(probs), k, -1, 2)
        for i, a in enumerate(t.column("agent_index").to_pylist()):
            out[int(a)] = (probs[i], modes[i])
    return out


def _agent(scn, i: int, row: dict | None, pred) -> SceneAgent:
    obs = scn.num_observed
    v = scn.valid[i]
    fut = scn.positions[i, obs:][v[obs:]]
    modes = []
    if pred is not None:
        probs, m = pred
        modes = [Mode(probability=float(probs[k]), points=_pts(m[k])) for k in np.argsort(-probs, kind="stable")]
    r = row or {}
    return SceneAgent(
        agent_index=i, track_id=str(scn.track_ids[i]), agent_type=scn.agent_type_names()[i],
        scored=bool(r.get("scored", bool(scn.scored_mask[i]))), focal=scn.focal_index == i, predicted=row is not None,
        behaviour=r.get("behaviour") if row else (str(scn.behaviour[i]) if scn.behaviour is not None else None),
        **{k: _finite(r.get(k)) for k in ("u_agent", "aleatoric", "epistemic", "u_cls", "novelty", "minADE",
                                          "minFDE")},
        history=_pts(scn.positions[i, :obs][v[:obs]]), future=_pts(fut) if len(fut) else None, modes=modes)


def _map(scn) -> SceneMap:
    vm = scn.map
    if vm is None:
        return SceneMap()
    return SceneMap(lanes=[_pts(vm.lane(i)) for i in range(vm.num_lanes) if len(vm.lane(i)) > 1],
                    crossings=[_pts(vm.crossing(j)) for j in range(vm.num_crossings) if len(vm.crossing(j)) > 1])


def _bounds(agents: list[SceneAgent]) -> list[float]:
    pts = [p for a in agents for p in (a.history + (a.future or []) + [q for m in a.modes for q in m.points])]
    if not pts:
        return [-1.0, -1.0, 1.0, 1.0]
    arr = np.asarray(pts)
    lo, hi = arr.min(0), arr.max(0)
    return [float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])]


def build_scene(st: AppState, run: int, scenario_id: str) -> SceneView:
    from storage.shards import ShardReader

    snap = _snapshot(st, run)
    if snap is None:
        raise Problem(404, f"scoring run {run} has no score files yet", field="run")
    rows = scenario_rows(st.store, snap, scenario_id)
    if not rows:
        raise Problem(404, f"scenario {scenario_id!r} has no scores in run {run}", field="scenario_id")
    run_rec = st.catalogue.get_run(run)
    model = st.catalogue.get_model(run_rec.model_id)
    shard = st.catalogue.get_shard(int(rows[0]["shard_id"]))
    scn = ShardReader(shard.path).read(scenario_id)
    preds = _predictions(st, model, scn)
    by_index = {int(r["agent_index"]): r for r in rows}
    # agents with scores first (in agent order, as the table lists them), then the context agents
    order = sorted(range(scn.num_agents), key=lambda i: (i not in by_index, i))
    agents = [_agent(scn, i, by_index.get(i), preds.get(i)) for i in order if scn.valid[i].any()]
    scored = [a for a in agents if a.scored and a.predicted and a.u_agent is not None]
    top = max(scored, key=lambda a: a.u_agent, default=None)
    return SceneView(
        scenario_id=scenario_id, run=run, model_id=model.id, shard_id=shard.id, source=scn.source or shard.source,
        num_observed=scn.num_observed, num_future=scn.num_future, sample_rate_hz=float(scn.sample_rate_hz),
        labelled=any(a.future for a in agents), score_max=top.u_agent if top else None,
        score_max_track=top.track_id if top else None, scored_agents=len(scored),
        u_min=min(a.u_agent for a in scored) if scored else None, bounds=_bounds(agents), agents=agents,
        map=_map(scn))


@router.get("/v1/scenarios/{scenario_id}/scene", response_model=SceneView, responses=problems(401, 403, 404, 422),
            summary="One scene as JSON for an interactive plot: tracks, ground truth, modes, per-agent U, map")
def scene(st: State, who: Reader, run: RunId,
          scenario_id: Annotated[str, Path(min_length=1, max_length=255)]) -> SceneView:
    snap = _snapshot(st, run)
    key = ("scene", snap.digest if snap is not None else None, run, scenario_id)
    hit = st.cache.get(key)
    if hit is not None:
        return hit
    out = build_scene(st, run, scenario_id)
    st.cache.put(key, out)
    return out
