"""One attempt at a scene: draw the map and how many agents of each kind, place the focal agent
and the others, simulate the traffic and label the tracks."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from storage.synthetic.behaviours import TURN_MOVES, place_focal
from storage.synthetic.config import INTERSECTION_KINDS, SyntheticConfig
from storage.synthetic.context_agents import place_context_vehicle, place_queue, place_scored_lane_keeper
from storage.synthetic.draft import SceneDraft, SceneRejected
from storage.synthetic.labelling import LabelledTracks, label_tracks
from storage.synthetic.layouts import build_intersection, build_road
from storage.synthetic.pedestrians import add_crossing_pedestrian, add_sidewalk_pedestrian
from storage.synthetic.road_network import RoadMap, set_signal_phase
from storage.synthetic.traffic import simulate_traffic


class _AgentCounts(NamedTuple):
    total: int
    scored: int
    pedestrians: int
    parked: int


def build_scene(cfg: SyntheticConfig, rng: np.random.Generator, behaviour: str, kind: str,
                strict: bool = True) -> tuple[SceneDraft, LabelledTracks]:
    """A scene on a ``kind`` map whose focal agent shows ``behaviour``; raises SceneRejected when
    this attempt cannot realise it (the caller retries on the same random stream)."""
    road = draw_road_map(cfg, rng, behaviour, kind)
    draft = SceneDraft(cfg, rng, road, strict)
    counts = _draw_agent_counts(draft)
    draft.vehicle_budget = max(counts.total - counts.pedestrians - counts.parked, counts.scored)
    draft.focal = place_focal(draft, behaviour)
    # a yielding scene brings its own pedestrians, a cut-in its cutter
    counts = counts._replace(pedestrians=max(counts.pedestrians, len(draft.pedestrians)))
    draft.vehicle_budget = max(counts.total - counts.pedestrians - counts.parked,
                               len(draft.vehicles) + counts.scored - 1)
    _place_other_vehicles(draft, counts.scored)
    _place_pedestrians(draft, counts.pedestrians - len(draft.pedestrians))
    _place_parked(draft, counts.parked)
    return draft, label_tracks(draft, simulate_traffic(draft))


def draw_road_map(cfg: SyntheticConfig, rng: np.random.Generator, behaviour: str, kind: str) -> RoadMap:
    """The map, with a signal phase that lets the focal behaviour's movement go (intersections)."""
    lane_width = float(rng.uniform(*cfg.lane_width))
    speed_limit = float(rng.uniform(*cfg.speed_limit))
    if kind in INTERSECTION_KINDS:
        road = build_intersection(kind, rng, cfg, lane_width, speed_limit)
    else:
        road = build_road(kind, rng, cfg, lane_width, speed_limit)
    if road.is_intersection and not set_signal_phase(road, rng, TURN_MOVES.get(behaviour, "through")):
        raise SceneRejected("phase")
    return road


def _draw_agent_counts(draft: SceneDraft) -> _AgentCounts:
    cfg, rng, road = draft.cfg, draft.rng, draft.road
    total = int(rng.integers(cfg.min_agents, cfg.max_agents + 1))
    scored = min(int(rng.integers(cfg.min_scored, cfg.max_scored + 1)), total)
    pedestrians = int(rng.integers(0, min(cfg.max_pedestrians, max(total - scored, 0)) + 1))
    if not road.is_intersection:
        pedestrians = min(pedestrians, 2)
    parked = int(rng.integers(0, cfg.max_parked + 1)) if road.parking else 0
    parked = min(parked, max(total - scored - pedestrians, 0))
    return _AgentCounts(total, scored, pedestrians, parked)


def _place_other_vehicles(draft: SceneDraft, num_scored: int) -> None:
    """The other scored agents, queues at red lights, sometimes a cyclist, then context traffic
    up to the vehicle budget."""
    for _ in range(num_scored - 1):
        place_scored_lane_keeper(draft)
    if draft.road.is_intersection:
        place_queue(draft)
    if draft.rng.random() < 0.2 and len(draft.vehicles) < draft.vehicle_budget:
        place_context_vehicle(draft, cyclist=True)
    tries = 0
    while len(draft.vehicles) < draft.vehicle_budget and tries < 2 * draft.vehicle_budget:
        place_context_vehicle(draft)
        tries += 1


def _place_pedestrians(draft: SceneDraft, count: int) -> None:
    """Some cross at red arms (legal) where no focal turner goes, the rest walk the sidewalks."""
    road, rng = draft.road, draft.rng
    crossable = []
    if road.is_intersection and road.phase == "axis":
        focal_exit = draft.focal.path.route.arm_out
        crossable = [ci for ci, c in enumerate(road.crossings)
                     if c.arm not in road.green_arms and c.arm != focal_exit]
    for _ in range(max(count, 0)):
        if crossable and rng.random() < 0.5:
            ci = draft.pick(crossable)
            walk_speed = rng.uniform(1.0, 1.6)
            add_crossing_pedestrian(draft, ci, rng.random() < 0.5, walk_speed, rng.uniform(-15.0, 8.0))
        else:
            add_sidewalk_pedestrian(draft)


def _place_parked(draft: SceneDraft, count: int) -> None:
    if not count:
        return
    spots = draft.road.parking
    for i in draft.rng.choice(len(spots), size=min(count, len(spots)), replace=False):
        x, y, h = spots[int(i)]
        if all(abs(x - bx) > 4 or abs(y - by) > 4 for bx, by, _, _ in draft.boxes):
            draft.parked.append((x, y, h))
