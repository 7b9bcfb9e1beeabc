"""Non-learned reference predictors (constant velocity). Learned baselines live beside the model."""

from __future__ import annotations

import numpy as np

from storage.scenario import Scenario


def constant_velocity(scn: Scenario, num_samples: int = 1, heading_noise_deg: float = 0.0,
                      seed: int = 0) -> np.ndarray:
    """Extrapolate each agent's last observed velocity. Returns world positions [N, K, T_future, 2].

    Velocity = last observed displacement (between the last two valid observed steps) per step.
    With ``num_samples > 1`` the heading of that velocity is perturbed by N(0, heading_noise_deg)
    per sample (sample 0 is always unperturbed), as the REFERENCE.md "20 samples" row does.
    """
    obs = scn.num_observed
    pos, valid = scn.positions[:, :obs], scn.valid[:, :obs]
    n = scn.num_agents
    last = obs - 1 - np.argmax(valid[:, ::-1], axis=1)
    has_prev = np.zeros(n, bool)
    prev = np.zeros(n, int)
    for i in range(n):
        earlier = np.flatnonzero(valid[i, : last[i]])
        if earlier.size:
            has_prev[i], prev[i] = True, earlier[-1]
    rows = np.arange(n)
    step_vel = np.where(has_prev[:, None], (pos[rows, last] - pos[rows, prev]) /
                        np.maximum(last - prev, 1)[:, None], 0.0)  # metres per step
    # steps from the agent's last valid observation to each future step
    horizon = np.arange(1, scn.num_future + 1)[None, :] + (obs - 1 - last)[:, None]  # [N, T]
    angles = np.zeros(num_samples)
    if num_samples > 1 and heading_noise_deg > 0:
        rng = np.random.default_rng(seed)
        angles[1:] = np.deg2rad(rng.normal(0.0, heading_noise_deg, num_samples - 1))
    c, s = np.cos(angles), np.sin(angles)
    vx = c[None] * step_vel[:, :1] - s[None] * step_vel[:, 1:]  # [N, K]
    vy = s[None] * step_vel[:, :1] + c[None] * step_vel[:, 1:]
    v = np.stack([vx, vy], -1)  # [N, K, 2]
    return pos[rows, last][:, None, None, :] + v[:, :, None, :] * horizon[:, None, :, None]
