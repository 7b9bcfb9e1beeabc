"""Car-following simulation of all vehicles of a scene at once (Intelligent Driver Model).

Every vehicle follows the nearest leader among the *interaction pairs*: other vehicles on a lane
it shares, red stop lines and pedestrians on crossings (obstacles, leader index ``n``, a dummy
that stands at 0). All agents live on one global coordinate (each path shifted by an offset), so a
step is a handful of vectorised operations over the pairs. The model steps at ``sim_dt``; output
steps in between follow exactly from the piecewise-constant accelerations.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from storage.synthetic.draft import SceneDraft
from storage.synthetic.vehicles import Vehicle

LOOKAHEAD = 150.0  # m, car-following interaction range
REACTION_TIME = 0.3  # s between refreshes of which pairs interact
_INERT_GAP = 1e7  # m: the placeholder pair of every vehicle never constrains it


@dataclass
class TrafficResult:
    s: np.ndarray  # [n, T] path coordinate per output step (m)
    speed: np.ndarray  # [n, T] m/s
    accel: np.ndarray  # [n, T] m/s^2, from the output speeds
    pedestrian_pair_accel: np.ndarray  # [sim steps, pedestrian pairs] what each pedestrian asked of a driver
    pedestrian_pair_agent: np.ndarray  # [pedestrian pairs] the driver
    offsets: np.ndarray  # [n] global coordinate of path coordinate 0 of each vehicle
    global_arc: np.ndarray  # concatenated path points on the global coordinate


@dataclass
class _Rows:
    """All occupancy rows of all vehicles as arrays (one entry per row)."""

    agent: np.ndarray
    key: np.ndarray
    path_start: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    lane_offset: np.ndarray
    scale: np.ndarray
    step_from: np.ndarray
    step_to: np.ndarray
    lane: np.ndarray

    @property
    def lane_base(self) -> np.ndarray:
        """Lane coordinate of path coordinate 0."""
        return self.lane_offset - self.path_start * self.scale


@dataclass
class _Pairs:
    """Follower-leader pairs; gap = base_gap + leader_scale * G_leader - follower_scale * G_follower,
    active while both are inside their ranges and the step in [step_from, step_to)."""

    base_gap: np.ndarray
    follower_scale: np.ndarray
    leader_scale: np.ndarray
    follower_lo: np.ndarray
    follower_hi: np.ndarray
    leader_lo: np.ndarray
    leader_hi: np.ndarray
    half_lengths: np.ndarray
    follower: np.ndarray
    leader: np.ndarray
    step_from: np.ndarray
    step_to: np.ndarray
    is_pedestrian: np.ndarray

    def select(self, index: np.ndarray) -> _Pairs:
        return _Pairs(*(getattr(self, f.name)[index] for f in fields(self)))

    @staticmethod
    def concatenate(parts: list[_Pairs]) -> _Pairs:
        return _Pairs(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(_Pairs)))


def simulate_traffic(draft: SceneDraft) -> TrafficResult:
    vehicles = draft.vehicles
    n = len(vehicles)
    num_sim, sim_dt = draft.num_sim_steps, draft.sim_dt
    rows = _row_arrays(vehicles)
    length = np.array([v.length for v in vehicles])
    parts = [_vehicle_pairs(rows, length)]
    obstacles = [(lane, draft.road.lanes[lane].length - 0.3, 0, num_sim, False)
                 for lane in range(len(draft.road.lanes)) if draft.road.lanes[lane].faces_red]
    obstacles += [(o.lane, o.stop_at, o.step_from, o.step_to, True) for o in draft.pedestrian_obstacles]
    if obstacles:
        parts.append(_obstacle_pairs(rows, length, obstacles, n))
    pairs = _Pairs.concatenate(parts)
    pairs = pairs.select(pairs.step_from < pairs.step_to)
    offsets, global_arc, global_speed = _global_coordinates(vehicles)
    pairs = _Pairs.concatenate([pairs, _inert_pairs(n, num_sim)])
    pairs = pairs.select(np.argsort(pairs.follower, kind="stable"))
    _shift_to_global(pairs, offsets)
    s_sim, v_sim, a_sim, ped_accel, ped_index = _integrate(vehicles, pairs, offsets, global_arc, global_speed,
                                                           num_sim, sim_dt)
    s, speed, accel = _output_steps(s_sim, v_sim, a_sim, offsets[:n], draft.num_steps, draft.dt, sim_dt)
    return TrafficResult(s, speed, accel, ped_accel, pairs.follower[ped_index], offsets[:n], global_arc)


def _row_arrays(vehicles: list[Vehicle]) -> _Rows:
    columns: list[list] = [[] for _ in range(10)]
    for i, v in enumerate(vehicles):
        for row in v.occupancy:
            columns[0].append(i)
            for column, value in zip(columns[1:], row):
                column.append(value)
    agent, key, path_start, lo, hi, lane_offset, scale, step_from, step_to, lane = columns
    return _Rows(np.array(agent, np.int64), np.array(key, np.int64),
                 *(np.array(x, float) for x in (path_start, lo, hi, lane_offset, scale)),
                 *(np.array(x, np.int64) for x in (step_from, step_to, lane)))


def _vehicle_pairs(rows: _Rows, length: np.ndarray) -> _Pairs:
    """Every ordered pair of rows of two different vehicles on the same lane key."""
    same_lane = (rows.key[:, None] == rows.key[None, :]) & (rows.agent[:, None] != rows.agent[None, :])
    e, f = np.nonzero(same_lane)
    base_e = rows.lane_offset[e] - rows.path_start[e] * rows.scale[e]
    return _Pairs(
        base_gap=(rows.lane_offset[f] - rows.path_start[f] * rows.scale[f]) - base_e,
        follower_scale=rows.scale[e], leader_scale=rows.scale[f],
        follower_lo=rows.lo[e] - LOOKAHEAD, follower_hi=rows.hi[e],
        leader_lo=rows.lo[f], leader_hi=rows.hi[f],
        half_lengths=0.5 * (length[rows.agent[e]] + length[rows.agent[f]]),
        follower=rows.agent[e], leader=rows.agent[f],
        step_from=np.maximum(rows.step_from[e], rows.step_from[f]),
        step_to=np.minimum(rows.step_to[e], rows.step_to[f]),
        is_pedestrian=np.zeros(len(e), bool),
    )


def _obstacle_pairs(rows: _Rows, length: np.ndarray, obstacles: list[tuple], n: int) -> _Pairs:
    """Rows on a lane with an obstacle ``(lane, lane coordinate, step_from, step_to, pedestrian?)``."""
    o_lane = np.array([o[0] for o in obstacles], np.int64)
    o_at = np.array([o[1] for o in obstacles])
    o_from = np.array([o[2] for o in obstacles], np.int64)
    o_to = np.array([o[3] for o in obstacles], np.int64)
    o_ped = np.array([o[4] for o in obstacles], bool)
    r_i, o_i = np.nonzero(rows.lane[:, None] == o_lane[None, :])
    k = len(r_i)
    return _Pairs(
        base_gap=o_at[o_i] - (rows.lane_offset[r_i] - rows.path_start[r_i] * rows.scale[r_i]),
        follower_scale=rows.scale[r_i], leader_scale=np.zeros(k),
        follower_lo=rows.lo[r_i] - LOOKAHEAD, follower_hi=rows.hi[r_i],
        leader_lo=np.full(k, -np.inf), leader_hi=np.full(k, np.inf),
        half_lengths=0.5 * length[rows.agent[r_i]],
        follower=rows.agent[r_i], leader=np.full(k, n, np.int64),
        step_from=np.maximum(rows.step_from[r_i], o_from[o_i]),
        step_to=np.minimum(rows.step_to[r_i], o_to[o_i]),
        is_pedestrian=o_ped[o_i],
    )


def _inert_pairs(n: int, num_sim: int) -> _Pairs:
    """One pair per vehicle that never binds, so that every vehicle owns a contiguous, non-empty
    block of pairs (``np.minimum.reduceat`` over the blocks gives one acceleration per vehicle)."""
    return _Pairs(
        base_gap=np.full(n, _INERT_GAP), follower_scale=np.zeros(n), leader_scale=np.zeros(n),
        follower_lo=np.full(n, -np.inf), follower_hi=np.full(n, np.inf),
        leader_lo=np.full(n, -np.inf), leader_hi=np.full(n, np.inf),
        half_lengths=np.zeros(n), follower=np.arange(n), leader=np.full(n, n, np.int64),
        step_from=np.zeros(n, np.int64), step_to=np.full(n, num_sim, np.int64),
        is_pedestrian=np.zeros(n, bool),
    )


def _global_coordinates(vehicles: list[Vehicle]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Offsets (n + 1, the dummy leader at 0) putting the paths end to end 1 km apart, and the
    concatenated path coordinates and curve speeds on that global coordinate."""
    offsets = np.zeros(len(vehicles) + 1)
    arcs, speeds = [], []
    acc_off = 0.0
    for i, v in enumerate(vehicles):
        offsets[i] = acc_off - v.path.arc_length[0]
        arcs.append(v.path.arc_length + offsets[i])
        speeds.append(v.path.curve_speed)
        acc_off = arcs[-1][-1] + 1000.0
    return offsets, np.concatenate(arcs), np.concatenate(speeds)


def _shift_to_global(pairs: _Pairs, offsets: np.ndarray) -> None:
    f_off, l_off = offsets[pairs.follower], offsets[pairs.leader]
    pairs.base_gap = pairs.base_gap - pairs.leader_scale * l_off + pairs.follower_scale * f_off
    pairs.follower_lo, pairs.follower_hi = pairs.follower_lo + f_off, pairs.follower_hi + f_off
    pairs.leader_lo, pairs.leader_hi = pairs.leader_lo + l_off, pairs.leader_hi + l_off


def _activity(pairs: _Pairs, num_sim: int, sim_dt: float) -> tuple[np.ndarray, np.ndarray, dict]:
    """[steps, pairs] active mask, the steps at which the in-range test is refreshed, and the
    pedestrian pairs starting at each step."""
    steps = np.arange(num_sim)
    active = (pairs.step_from[None, :] <= steps[:, None]) & (steps[:, None] < pairs.step_to[None, :])
    pedestrian_starts: dict[int, list] = {}
    for p in np.flatnonzero(pairs.is_pedestrian):
        pedestrian_starts.setdefault(int(pairs.step_from[p]), []).append(p)
    # validity ranges are refreshed every reaction time and at window edges
    refresh = np.zeros(num_sim, bool)
    refresh[:: max(1, int(round(REACTION_TIME / sim_dt)))] = True
    refresh[np.clip(np.concatenate([pairs.step_from, pairs.step_to]), 0, num_sim - 1)] = True
    return active, refresh, {t: np.array(v) for t, v in pedestrian_starts.items()}


def _accel_overrides(vehicles: list[Vehicle], num_sim: int) -> tuple[np.ndarray | None, np.ndarray | None]:
    """[steps, n] acceleration caps and additive noise, None when no vehicle has any."""
    n = len(vehicles)
    cap = np.full((num_sim, n), np.inf)
    noise = np.zeros((num_sim, n))
    has_cap = has_noise = False
    for i, v in enumerate(vehicles):
        if v.accel_cap is not None:
            cap[:, i] = v.accel_cap
            has_cap = True
        if v.accel_noise is not None:
            noise[:, i] = v.accel_noise
            has_noise = True
    return (cap if has_cap else None), (noise if has_noise else None)


def _integrate(vehicles: list[Vehicle], pairs: _Pairs, offsets: np.ndarray, global_arc: np.ndarray,
               global_speed: np.ndarray, num_sim: int, dt: float) -> tuple[np.ndarray, ...]:
    """Step the model; returns [steps, n] global position, speed, acceleration, and what every
    pedestrian pair asked of its driver per step with the pairs' indices."""
    n = len(vehicles)
    desired = np.array([v.desired_speed for v in vehicles])
    max_accel = np.array([v.max_accel for v in vehicles])
    decel = np.array([v.comfort_decel for v in vehicles])
    follower, leader, half_lengths = pairs.follower, pairs.leader, pairs.half_lengths
    base_gap, f_scale, l_scale = pairs.base_gap, pairs.follower_scale, pairs.leader_scale
    blocks = np.flatnonzero(np.r_[True, follower[1:] != follower[:-1]])
    a_pair = max_accel[follower]
    headway_pair = np.array([v.time_headway for v in vehicles])[follower]
    min_gap_pair = np.array([v.min_gap for v in vehicles])[follower]
    inv_2_sqrt_ab = 1.0 / (2.0 * np.sqrt(max_accel[follower] * decel[follower]))
    active, refresh, pedestrian_starts = _activity(pairs, num_sim, dt)
    ped_index = np.flatnonzero(pairs.is_pedestrian)
    ped_accel = np.zeros((num_sim, len(ped_index)))
    cap, noise = _accel_overrides(vehicles, num_sim)
    # erratic drivers (with acceleration noise) may accelerate at up to 4 m/s^2
    accel_clip = np.where(noise.any(0), 4.0, max_accel) if noise is not None else max_accel
    position = offsets.copy()  # global coordinate, [n + 1] with the dummy leader at 0
    position[:n] += [v.s_start for v in vehicles]
    speed = np.zeros(n + 1)
    speed[:n] = [v.speed for v in vehicles]
    s_all, v_all, a_all = np.zeros((num_sim, n)), np.zeros((num_sim, n)), np.zeros((num_sim, n))
    s_all[0], v_all[0] = position[:n], speed[:n]
    own_position, own_speed = position[:n], speed[:n]  # views: stepping them moves position and speed
    inv_desired = 1.0 / desired
    half_dt2, inv_dt = 0.5 * dt * dt, 1.0 / dt
    in_range = None
    for t in range(num_sim - 1):
        g_follower, g_leader = position[follower], position[leader]
        gap = base_gap + l_scale * g_leader - f_scale * g_follower
        if refresh[t]:
            in_range = (active[t] & (g_follower >= pairs.follower_lo) & (g_follower <= pairs.follower_hi)
                        & (g_leader >= pairs.leader_lo) & (g_leader <= pairs.leader_hi))
            if t in pedestrian_starts:
                # a driver who would need more than 5 m/s^2 to stop when the pedestrian steps out goes on
                ps = pedestrian_starts[t]
                v_ps = speed[follower[ps]]
                too_late = in_range[ps] & (gap[ps] > 0) & (
                    v_ps * v_ps / (2 * np.maximum(gap[ps] - half_lengths[ps], 0.1)) > 5.0)
                if too_late.any():
                    active[t:, ps[too_late]] = False
                    in_range[ps[too_late]] = False
        binding = in_range & (gap > 0)
        net_gap = np.maximum(gap - half_lengths, 0.2)
        v_follower = speed[follower]
        closing = v_follower * (headway_pair + (v_follower - speed[leader]) * inv_2_sqrt_ab)
        desired_gap = min_gap_pair + np.maximum(closing, 0.0)  # IDM s*, then (s* / s)^2
        desired_gap /= net_gap
        desired_gap *= desired_gap
        acc_pair = np.where(binding, -a_pair * desired_gap, 0.0)
        acc_interaction = np.minimum.reduceat(acc_pair, blocks)
        if len(ped_index):
            ped_accel[t] = acc_pair[ped_index]
        free_road = own_speed * inv_desired  # IDM free-road term: a (1 - (v / v0)^4)
        free_road *= free_road
        free_road *= free_road
        acc = max_accel - max_accel * free_road
        acc += acc_interaction
        # reach the curve speed half a second ahead within half a second
        curve_accel = np.interp(own_position + own_speed * 0.5, global_arc, global_speed)
        curve_accel -= own_speed
        curve_accel *= 2.0
        np.minimum(acc, curve_accel, out=acc)
        if cap is not None:
            np.minimum(acc, cap[t], out=acc)
        if noise is not None:
            acc += noise[t]
        np.minimum(acc, accel_clip, out=acc)
        np.maximum(acc, np.maximum(own_speed * -inv_dt, -9.0), out=acc)
        own_position += own_speed * dt + acc * half_dt2
        own_speed += acc * dt
        s_all[t + 1] = own_position
        v_all[t + 1] = own_speed
        a_all[t] = acc
    return s_all, v_all, a_all, ped_accel, ped_index


def _output_steps(s_all: np.ndarray, v_all: np.ndarray, a_all: np.ndarray, offsets: np.ndarray,
                  num_steps: int, dt: float, sim_dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """[n, T] path coordinate, speed and acceleration at the output steps."""
    num_sim, n = s_all.shape
    t_out = np.arange(num_steps) * dt
    j = np.minimum((t_out / sim_dt + 1e-9).astype(np.int64), num_sim - 1)
    tau = (t_out - j * sim_dt)[:, None]
    aj = a_all[j]
    s_hist = s_all[j] + v_all[j] * tau + 0.5 * aj * tau * tau - offsets
    v_hist = np.maximum(v_all[j] + aj * tau, 0.0)
    a_hist = np.zeros((num_steps, n))
    if num_steps > 1:
        a_hist[:-1] = np.diff(v_hist, axis=0) / dt
        a_hist[-1] = a_hist[-2]
    return s_hist.T.copy(), v_hist.T.copy(), a_hist.T.copy()
