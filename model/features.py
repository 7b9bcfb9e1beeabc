"""Scenario -> agent-centric, translation/rotation-invariant model inputs, and batching.

Follows HiVT's data processing (ZikangZhou/HiVT, datasets/argoverse_v1_dataset.py; REFERENCE 2):

* The scene frame is centred on the focal agent's position at the last observed step (mean of the
  scored agents' positions when there is no focal agent) and rotated by the focal agent's heading
  (circular mean of the scored agents' headings without a focal agent), so world coordinates do not
  leak into the inputs.
* Per agent: per-step displacement vectors ``x[t] = p[t] - p[t-1]`` over the observed steps (0 at the
  first step and wherever ``t`` or ``t-1`` is invalid), a ``bos_mask`` at the first valid step of
  every run of valid steps, the heading ``theta`` at the last observed step (the agent's local frame),
  and the future ground truth relative to the last observed position, rotated into the local frame.
* Lanes: every centerline segment ``p[j+1] - p[j]`` with its start position and categorical
  attributes (is_intersection, lane type, turn direction), restricted to segments within
  ``lane_radius`` of an agent that is present at the last observed step.

Shapes: N agents, T_obs observed steps, T_fut future steps, L lane vectors. Units: metres, radians.
All arrays of :class:`SceneFeatures` are numpy (cheap to build in DataLoader workers and to pickle);
:func:`collate` turns a list of them into one :class:`Batch` of torch tensors.

Agents without a single valid observed step cannot be encoded and are dropped;
``SceneFeatures.agent_index`` maps each kept agent back to its row in the Scenario.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np
import torch
from torch import Tensor

from model.feature_geometry import (  # noqa: F401  (re-exported: model.features is the public home)
    NUM_TURN_DIRECTIONS,
    TURN_LEFT,
    TURN_NONE,
    TURN_RIGHT,
    _headings,
    _last_valid_index,
    _lane_vectors,
    _rotate,
    _select_lanes,
    _wrap,
)
from storage.exact_math import atan2
from storage.scenario import Scenario, TrackCategory


@dataclass
class FeatureConfig:
    """Options of :func:`build_features`.

    Attributes:
        local_radius: agent-agent neighbourhood radius in metres (used by the model; kept here so
            the feature config documents the scene geometry it was built for).
        lane_radius: keep lane vectors whose start lies within this distance (m) of an agent
            present at the last observed step.
        max_lane_vectors: optional cap on lane vectors per scene (the ones nearest to any agent).
        use_map: False ignores the map even when the scenario has one.
        heading_min_displacement: when no heading is recorded, the heading is the direction from the
            most recent earlier position at least this far (m) from the last one.
        turn_angle_threshold: a lane whose direction changes by more than this (radians) between its
            first and last segment counts as a left / right turn.
    """

    local_radius: float = 50.0
    lane_radius: float = 50.0
    max_lane_vectors: int | None = None
    use_map: bool = True
    heading_min_displacement: float = 0.05
    turn_angle_threshold: float = math.radians(30.0)


@dataclass
class SceneFeatures:
    """Model inputs of one scene (numpy). Scene frame = world translated by ``-origin`` and rotated
    by ``-rotation``; agent frame = scene frame translated to ``anchor`` and rotated by ``-theta``.

    Attributes:
        scenario_id: id of the source scenario.
        track_ids: object [N] track ids.
        agent_index: int64 [N] row of each agent in the source Scenario.
        agent_type: int64 [N] index into ``storage.scenario.AGENT_TYPES``.
        category: int64 [N] ``TrackCategory`` codes.
        scored: bool [N] scored or focal agents.
        focal: bool [N] the focal agent (at most one True).
        num_observed, num_future: horizon in steps.
        sample_rate_hz: steps per second.
        origin: float64 [2] world position of the scene-frame origin (m).
        rotation: float, scene-frame rotation w.r.t. the world (rad).
        x: float32 [N, T_obs, 2] per-step displacements in the scene frame (0 where undefined).
        positions: float32 [N, T_obs, 2] scene-frame positions (0 where invalid).
        obs_valid: bool [N, T_obs].
        bos_mask: bool [N, T_obs] True at the first valid step of each run of valid steps.
        theta: float32 [N] heading at the last observed step, scene frame (0 if unknown).
        heading_valid: bool [N] False where ``theta`` is the fallback 0.
        anchor: float32 [N, 2] scene-frame position at the last valid observed step.
        y: float32 [N, T_fut, 2] future relative to ``anchor`` in the agent frame (0 where invalid).
        y_valid: bool [N, T_fut] future step valid and agent present at the last observed step.
        lane_positions: float32 [L, 2] scene-frame start of each lane vector.
        lane_vectors: float32 [L, 2] segment vectors p[j+1] - p[j], scene frame.
        lane_is_intersection: int64 [L] 0/1.
        lane_type: int64 [L] ``LaneType`` codes.
        lane_turn: int64 [L] 0 none, 1 left, 2 right.
    """

    scenario_id: str
    track_ids: np.ndarray
    agent_index: np.ndarray
    agent_type: np.ndarray
    category: np.ndarray
    scored: np.ndarray
    focal: np.ndarray
    num_observed: int
    num_future: int
    sample_rate_hz: float
    origin: np.ndarray
    rotation: float
    x: np.ndarray
    positions: np.ndarray
    obs_valid: np.ndarray
    bos_mask: np.ndarray
    theta: np.ndarray
    heading_valid: np.ndarray
    anchor: np.ndarray
    y: np.ndarray
    y_valid: np.ndarray
    lane_positions: np.ndarray
    lane_vectors: np.ndarray
    lane_is_intersection: np.ndarray
    lane_type: np.ndarray
    lane_turn: np.ndarray

    @property
    def num_agents(self) -> int:
        return int(self.x.shape[0])

    @property
    def num_lanes(self) -> int:
        return int(self.lane_vectors.shape[0])


# ------------------------------------------------------------------------------------------------
# build (geometry helpers: model.feature_geometry)
# ------------------------------------------------------------------------------------------------
def build_features(scn: Scenario, cfg: FeatureConfig | None = None) -> SceneFeatures:
    """Turn a Scenario into invariant model inputs (see the module docstring).

    Works for any horizon (``scn.num_observed`` observed steps, the rest future), with or without a
    map, headings or velocities.
    """
    cfg = cfg or FeatureConfig()
    t_obs = int(scn.num_observed)
    t_fut = scn.num_steps - t_obs
    valid_all = np.asarray(scn.valid, bool)
    keep = valid_all[:, :t_obs].any(axis=1)
    idx = np.flatnonzero(keep)
    if idx.size == 0:
        raise ValueError(f"scenario {scn.scenario_id}: no agent has a valid observed step")

    pos_w = np.asarray(scn.positions, np.float64)[idx]  # [N, T, 2] world
    valid = valid_all[idx]
    obs_valid = valid[:, :t_obs]
    fut_valid = valid[:, t_obs:]
    headings = None if scn.headings is None else np.asarray(scn.headings, np.float64)[idx, :t_obs]
    velocities = None if scn.velocities is None else np.asarray(scn.velocities, np.float64)[idx, :t_obs]
    category = np.asarray(scn.category, np.int64)[idx]
    scored = category >= int(TrackCategory.SCORED)
    focal = category == int(TrackCategory.FOCAL)
    if focal.sum() > 1:  # keep the first focal only
        focal[np.flatnonzero(focal)[1:]] = False
    n = idx.size

    # world-frame headings at the last observed step (to define the scene frame)
    theta_w, hvalid, last = _headings(
        pos_w[:, :t_obs], obs_valid, headings, velocities, cfg.heading_min_displacement
    )
    rows = np.arange(n)
    p_last_w = pos_w[rows, np.maximum(last, 0)]  # [N, 2]
    at_last = obs_valid[:, -1]
    origin, rotation = _scene_frame(p_last_w, theta_w, hvalid, focal, scored, at_last)

    # everything into the scene frame
    pos = _rotate(pos_w - origin, -rotation)  # [N, T, 2] float64
    pos = np.where(valid[..., None], pos, 0.0)
    theta = np.where(hvalid, _wrap(theta_w - rotation), 0.0)
    anchor = pos[rows, np.maximum(last, 0)]

    obs = pos[:, :t_obs]
    x, bos = _history_inputs(obs, obs_valid, t_obs)

    y_valid = fut_valid & at_last[:, None]
    y = _rotate(pos[:, t_obs:] - anchor[:, None, :], -theta[:, None])
    y = np.where(y_valid[..., None], y, 0.0)

    lanes = _lane_features(scn, cfg, origin, rotation, anchor, at_last)
    f32 = np.float32
    return SceneFeatures(
        scenario_id=str(scn.scenario_id),
        track_ids=np.asarray(scn.track_ids, dtype=object)[idx],
        agent_index=idx.astype(np.int64),
        agent_type=np.asarray(scn.agent_type, np.int64)[idx],
        category=category,
        scored=scored,
        focal=focal,
        num_observed=t_obs,
        num_future=t_fut,
        sample_rate_hz=float(scn.sample_rate_hz),
        origin=np.asarray(origin, np.float64),
        rotation=rotation,
        x=x.astype(f32),
        positions=obs.astype(f32),
        obs_valid=obs_valid.copy(),
        bos_mask=bos,
        theta=theta.astype(f32),
        heading_valid=hvalid,
        anchor=anchor.astype(f32),
        y=y.astype(f32),
        y_valid=y_valid,
        lane_positions=lanes[0].astype(f32),
        lane_vectors=lanes[1].astype(f32),
        lane_is_intersection=lanes[2].astype(np.int64),
        lane_type=lanes[3].astype(np.int64),
        lane_turn=lanes[4].astype(np.int64),
    )


def _scene_frame(p_last_w: np.ndarray, theta_w: np.ndarray, hvalid: np.ndarray, focal: np.ndarray,
                 scored: np.ndarray, at_last: np.ndarray) -> tuple[np.ndarray, float]:
    """The scene frame's origin and rotation (world frame): the focal agent's last position and
    heading; without one, the mean position of the scored agents seen at the last observed step
    (else of every agent seen then, else of all) and their circular-mean heading."""
    fi = np.flatnonzero(focal)
    if fi.size:
        origin = p_last_w[fi[0]]
        rotation = float(theta_w[fi[0]]) if hvalid[fi[0]] else 0.0
        return origin, rotation
    sel = scored & at_last
    if not sel.any():
        sel = at_last if at_last.any() else np.ones(focal.shape[0], bool)
    origin = p_last_w[sel].mean(axis=0)
    hs = sel & hvalid
    if not hs.any():
        hs = hvalid
    rotation = (
        float(atan2(np.sin(theta_w[hs]).sum(), np.cos(theta_w[hs]).sum())) if hs.any() else 0.0
    )
    return origin, rotation


def _history_inputs(obs: np.ndarray, obs_valid: np.ndarray, t_obs: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-step displacements (0 where either step is missing) and the begin-of-sequence mask."""
    x = np.zeros_like(obs)
    if t_obs > 1:
        both = obs_valid[:, 1:] & obs_valid[:, :-1]
        x[:, 1:] = np.where(both[..., None], obs[:, 1:] - obs[:, :-1], 0.0)
    bos = np.zeros_like(obs_valid)
    bos[:, 0] = obs_valid[:, 0]
    bos[:, 1:] = obs_valid[:, 1:] & ~obs_valid[:, :-1]
    return x, bos


def _lane_features(scn: Scenario, cfg: FeatureConfig, origin: np.ndarray, rotation: float, anchor: np.ndarray,
                   at_last: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Lane positions, vectors, is_intersection, type and turn near the agents (empty without a map)."""
    if cfg.use_map and scn.map is not None and scn.map.num_lanes > 0:
        lanes = _select_lanes(scn.map, cfg.turn_angle_threshold, origin, rotation, anchor, at_last,
                              cfg.lane_radius, cfg.max_lane_vectors)
        if lanes is not None:
            return lanes
    return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)


# ------------------------------------------------------------------------------------------------
# batching
# ------------------------------------------------------------------------------------------------
@dataclass
class Batch:
    """Many scenes' features concatenated along the agent (and lane) dimension; torch tensors.

    A = total agents, L = total lane vectors, B = scenes. Per-agent tensors have the same meaning as
    in :class:`SceneFeatures`; ``batch[a]`` is agent a's scene, ``agent_slot[a]`` its index inside
    that scene, ``agent_ptr[b]:agent_ptr[b+1]`` scene b's agents (lanes likewise). Attention in the
    model is restricted to pairs inside one scene.
    """

    x: Tensor  # float32 [A, T_obs, 2]
    positions: Tensor  # float32 [A, T_obs, 2]
    obs_valid: Tensor  # bool [A, T_obs]
    bos_mask: Tensor  # bool [A, T_obs]
    theta: Tensor  # float32 [A]
    heading_valid: Tensor  # bool [A]
    anchor: Tensor  # float32 [A, 2]
    y: Tensor  # float32 [A, T_fut, 2]
    y_valid: Tensor  # bool [A, T_fut]
    agent_type: Tensor  # int64 [A]
    category: Tensor  # int64 [A]
    scored: Tensor  # bool [A]
    focal: Tensor  # bool [A]
    batch: Tensor  # int64 [A]
    agent_slot: Tensor  # int64 [A]
    agent_ptr: Tensor  # int64 [B + 1]
    lane_positions: Tensor  # float32 [L, 2]
    lane_vectors: Tensor  # float32 [L, 2]
    lane_is_intersection: Tensor  # int64 [L]
    lane_type: Tensor  # int64 [L]
    lane_turn: Tensor  # int64 [L]
    lane_batch: Tensor  # int64 [L]
    lane_slot: Tensor  # int64 [L]
    lane_ptr: Tensor  # int64 [B + 1]
    origin: Tensor  # float64 [B, 2]
    rotation: Tensor  # float64 [B]
    num_observed: int
    num_future: int
    max_agents: int
    max_lanes: int
    scenario_ids: list[str] = field(default_factory=list)
    track_ids: list[np.ndarray] = field(default_factory=list)  # per scene, object [N_b]
    agent_index: Tensor | None = None  # int64 [A] row in the source Scenario

    @property
    def num_scenes(self) -> int:
        return int(self.agent_ptr.shape[0] - 1)

    @property
    def num_agents(self) -> int:
        return int(self.x.shape[0])

    @property
    def num_lanes(self) -> int:
        return int(self.lane_vectors.shape[0])

    def to(self, device: torch.device | str) -> Batch:
        """Copy of the batch with every tensor on ``device`` (float64 scene poses stay float64)."""
        kw = {}
        for f in fields(self):
            v = getattr(self, f.name)
            kw[f.name] = v.to(device) if isinstance(v, Tensor) else v
        return Batch(**kw)


def collate(items: list[SceneFeatures]) -> Batch:
    """Concatenate scenes into one :class:`Batch`. All scenes must share the horizon."""
    if not items:
        raise ValueError("collate needs at least one scene")
    t_obs, t_fut = items[0].num_observed, items[0].num_future
    for it in items:
        if it.num_observed != t_obs or it.num_future != t_fut:
            raise ValueError(
                f"scene {it.scenario_id} has horizon {it.num_observed}+{it.num_future}, "
                f"expected {t_obs}+{t_fut} like the first scene of the batch"
            )
    na = np.array([it.num_agents for it in items], np.int64)
    nl = np.array([it.num_lanes for it in items], np.int64)
    aptr = np.concatenate([[0], np.cumsum(na)])
    lptr = np.concatenate([[0], np.cumsum(nl)])

    def cat(name: str) -> Tensor:
        return torch.from_numpy(np.ascontiguousarray(np.concatenate([getattr(it, name) for it in items])))

    b_idx = np.repeat(np.arange(len(items)), na)
    l_idx = np.repeat(np.arange(len(items)), nl)
    return Batch(
        x=cat("x"),
        positions=cat("positions"),
        obs_valid=cat("obs_valid"),
        bos_mask=cat("bos_mask"),
        theta=cat("theta"),
        heading_valid=cat("heading_valid"),
        anchor=cat("anchor"),
        y=cat("y"),
        y_valid=cat("y_valid"),
        agent_type=cat("agent_type"),
        category=cat("category"),
        scored=cat("scored"),
        focal=cat("focal"),
        batch=torch.from_numpy(b_idx),
        agent_slot=torch.from_numpy(np.arange(aptr[-1]) - aptr[b_idx]),
        agent_ptr=torch.from_numpy(aptr),
        lane_positions=cat("lane_positions").reshape(-1, 2),
        lane_vectors=cat("lane_vectors").reshape(-1, 2),
        lane_is_intersection=cat("lane_is_intersection"),
        lane_type=cat("lane_type"),
        lane_turn=cat("lane_turn"),
        lane_batch=torch.from_numpy(l_idx),
        lane_slot=torch.from_numpy(np.arange(lptr[-1]) - lptr[l_idx]),
        lane_ptr=torch.from_numpy(lptr),
        origin=torch.from_numpy(np.stack([it.origin for it in items]).astype(np.float64)),
        rotation=torch.tensor([it.rotation for it in items], dtype=torch.float64),
        num_observed=t_obs,
        num_future=t_fut,
        max_agents=int(na.max()),
        max_lanes=int(nl.max()) if nl.size else 0,
        scenario_ids=[it.scenario_id for it in items],
        track_ids=[it.track_ids for it in items],
        agent_index=cat("agent_index"),
    )


# ------------------------------------------------------------------------------------------------
# back to the world frame
# ------------------------------------------------------------------------------------------------
def to_world(loc: np.ndarray | Tensor, feats: SceneFeatures | Batch) -> np.ndarray | Tensor:
    """Agent-frame predictions ``[N, K, T, 2]`` (or ``[N, T, 2]``) -> world coordinates (float64).

    ``feats`` is the SceneFeatures of one scene (N = its agents) or a Batch (N = all its agents).
    Returns numpy for numpy input, a float64 tensor on the input's device for tensor input.
    """
    is_t = isinstance(loc, Tensor)
    arr = loc.detach().cpu().double().numpy() if is_t else np.asarray(loc, np.float64)
    squeeze = arr.ndim == 3
    if squeeze:
        arr = arr[:, None]

    def np_(v):
        return v.detach().cpu().numpy() if isinstance(v, Tensor) else np.asarray(v)

    theta = np_(feats.theta).astype(np.float64)
    anchor = np_(feats.anchor).astype(np.float64)
    if isinstance(feats, Batch):
        b = np_(feats.batch)
        origin = np_(feats.origin)[b]
        rot = np_(feats.rotation)[b]
    else:
        origin = np.broadcast_to(np.asarray(feats.origin, np.float64), anchor.shape)
        rot = np.full(anchor.shape[0], feats.rotation, np.float64)
    scene = _rotate(arr, theta[:, None, None]) + anchor[:, None, None, :]
    world = _rotate(scene, rot[:, None, None]) + origin[:, None, None, :]
    if squeeze:
        world = world[:, 0]
    return torch.from_numpy(world).to(loc.device) if is_t else world
