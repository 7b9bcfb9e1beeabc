"""Throughput of the HiVT model on synthetic scenes; prints JSON.

    .venv/bin/python benchmarks/bench_model.py            # full run (~3-5 min on 2 cores)
    .venv/bin/python benchmarks/bench_model.py --quick    # smoke run (~30 s)
    .venv/bin/python benchmarks/bench_model.py --profile  # also print where forward time goes

Forward (eval, no_grad, fp32, batch 32) on Argoverse-1-sized scenes (20+30 steps, 30 agents, 300
lane vectors) and Argoverse-2-sized ones (50+60, 50 agents, 600 lane vectors), all agents fully
observed and within 50 m of each other (every agent pair is an edge at every step: the worst case),
lanes spread wider (about half the agent-lane pairs within 50 m); one entry per decoder head with
ratios vs laplace. Training (forward + backward + AdamW) on ETH/UCY-sized windows (8+12, 8 agents,
no map, K=20, batch 32) and small driving scenes (20+30, 15 agents, 150 lanes, K=6, batch 16).

Reference numbers of the official HiVT-64 code on this machine type (REFERENCE 2): forward 38
scenes/s (AV1-sized), 7-10 scenes/s (AV2-sized); training 156 scenes/s (ETH/UCY), 27 (driving).
"hivt_gflop_per_scene" counts the multiply-adds (x2) of HiVT's own formulation on the benchmark
scenes; "gflops_hivt_equiv" = that x scenes/s (what the official code would need to reach the same
throughput); "gflop_per_scene_ours" counts the factorised formulation actually executed.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.features import Batch, build_features, collate
from model.hivt import HiVT, ModelConfig, count_parameters
from storage.scenario import Scenario, TrackCategory, VectorMap

REFERENCE = {"fwd_av1": 38.0, "fwd_av2": 8.5, "train_eth": 156.0, "train_driving": 27.0}


# ------------------------------------------------------------------------------------------------
# synthetic scenes
# ------------------------------------------------------------------------------------------------
def synthetic_scene(
    rng: np.random.Generator,
    n_agents: int,
    t_obs: int,
    t_fut: int,
    n_lane_vectors: int,
    hz: float = 10.0,
    agent_radius: float = 24.0,
    lane_extent: float = 70.0,
    sid: str = "synthetic",
) -> Scenario:
    """Agents start inside a disk of ``agent_radius`` m and drive at 0-12 m/s with slowly varying
    heading (fully observed); lanes are 10-segment polylines scattered over a square."""
    T = t_obs + t_fut
    r = agent_radius * np.sqrt(rng.random(n_agents))
    a = rng.uniform(-math.pi, math.pi, n_agents)
    start = np.stack([r * np.cos(a), r * np.sin(a)], -1)
    h = rng.uniform(-math.pi, math.pi, (n_agents, 1)) + np.cumsum(rng.normal(0, 0.02, (n_agents, T)), 1)
    speed = rng.uniform(0, 12, (n_agents, 1, 1))
    vel = speed * np.stack([np.cos(h), np.sin(h)], -1)
    pos = start[:, None] + np.cumsum(vel / hz, 1)
    pos -= pos[:, t_obs - 1 : t_obs].mean(0, keepdims=True) - start.mean(0)  # keep agents together at t_obs
    lanes = []
    seg = 10
    for _ in range(max(1, n_lane_vectors // seg)):
        p0 = rng.uniform(-lane_extent, lane_extent, 2)
        ang = rng.uniform(-math.pi, math.pi) + rng.choice([0, 0.05, -0.05]) * np.arange(seg)
        lanes.append(
            np.concatenate([p0[None], p0 + np.cumsum(3.0 * np.stack([np.cos(ang), np.sin(ang)], -1), 0)])
        )
    cat = np.full(n_agents, int(TrackCategory.SCORED), np.int8)
    cat[0] = int(TrackCategory.FOCAL)
    return Scenario(
        scenario_id=sid,
        track_ids=np.array([str(i) for i in range(n_agents)], dtype=object),
        agent_type=np.zeros(n_agents, np.int8),
        category=cat,
        positions=pos,
        valid=np.ones((n_agents, T), bool),
        num_observed=t_obs,
        sample_rate_hz=hz,
        headings=h,
        velocities=vel,
        map=VectorMap.from_polylines(lanes, is_intersection=rng.random(len(lanes)) < 0.2)
        if n_lane_vectors
        else None,
    )


def make_batches(
    n_batches: int,
    batch_size: int,
    n_agents: int,
    t_obs: int,
    t_fut: int,
    n_lanes: int,
    seed: int,
    hz: float = 10.0,
    **kw,
) -> list[Batch]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_batches):
        scenes = [
            synthetic_scene(rng, n_agents, t_obs, t_fut, n_lanes, hz=hz, sid=f"{i}-{j}", **kw)
            for j in range(batch_size)
        ]
        out.append(collate([build_features(s) for s in scenes]))
    return out


# ------------------------------------------------------------------------------------------------
# FLOP accounting (multiply-add = 2 FLOP)
# ------------------------------------------------------------------------------------------------
def edge_counts(b: Batch, radius: float) -> dict[str, int]:
    aa = al = gl = 0
    for s in range(b.num_scenes):
        a0, a1 = int(b.agent_ptr[s]), int(b.agent_ptr[s + 1])
        p = b.positions[a0:a1]  # [n, T, 2]
        v = b.obs_valid[a0:a1]
        d = (p[:, None] - p[None]).norm(dim=-1)  # [n, n, T]
        ok = v[:, None] & v[None] & (d < radius)
        ok &= ~torch.eye(a1 - a0, dtype=torch.bool)[..., None]
        aa += int(ok.sum())
        last = v[:, -1]
        gl += int(last.sum()) * (int(last.sum()) - 1)
        l0, l1 = int(b.lane_ptr[s]), int(b.lane_ptr[s + 1])
        if l1 > l0:
            dl = (b.lane_positions[l0:l1][None] - p[:, -1][:, None]).norm(dim=-1)
            al += int(((dl < radius) & last[:, None]).sum())
    return {"aa": aa, "al": al, "global": gl}


def flops(b: Batch, cfg: ModelConfig) -> dict[str, float]:
    """GFLOP per scene (2 per multiply-add, GEMM-like work only) of HiVT's formulation and of the
    factorised one executed here, from the actual edge counts of the batch."""
    D, K, H = cfg.embed_dim, cfg.num_modes, cfg.num_heads
    A, T, F = b.num_agents, b.num_observed, b.num_future
    S, L = T + 1, cfg.num_temporal_layers
    e = edge_counts(b, cfg.local_radius)
    emb_multi = 2 * (2 * 2 * D + 2 * D * D) + 2 * D * D  # two 2-d branches + aggregation Linear
    emb_single = 2 * 2 * D + 2 * 2 * D * D
    block = 5 * 2 * D * D + 2 * 2 * D * 4 * D  # q, self, ih, hh, out + 4x MLP
    tok = 4 * 2 * D * D + 2 * 2 * D * 4 * D  # qkv, out, MLP of one temporal token
    temporal = A * L * S * (tok + 2 * S * D)  # causal attention: ~S/2 keys, scores + sum
    dec = A * K * (2 * 2 * D * D + 2 * (2 * D * D + 2 * D * 2 * F) + 2 * 2 * D * D + 2 * D * D)
    glob_node = 7 * 2 * D * D + 2 * 2 * D * 4 * D
    common = A * T * emb_single + dec + A * 2 * D * K * D
    hivt = (
        common
        + A * T * block
        + (e["aa"] + e["al"]) * (emb_multi + 2 * 2 * D * D + 4 * D)
        + A * block
        + temporal
        + e["global"] * emb_multi
        + cfg.num_global_layers * (e["global"] * (2 * 2 * D * D + 4 * D) + A * glob_node)
    )
    # factorised: per edge 2 x [D] x [H] products instead of the k, v projections; per receiver the
    # folded query [D -> H*D] and value [H*D -> D] GEMMs; the temporal last layer on CLS only
    blk_f = block - 2 * D * D + 2 * 2 * D * H * D
    temporal_f = A * (
        (L - 1) * S * (tok + 2 * S * D) + S * 2 * 2 * D * D + (tok - 2 * 2 * D * D) + 2 * 2 * S * D
    )
    ours = (
        common
        + A * T * blk_f
        + (e["aa"] + e["al"]) * (emb_multi + 2 * 2 * H * D)
        + A * blk_f
        + temporal_f
        + e["global"] * emb_multi
        + cfg.num_global_layers * (e["global"] * (2 * 2 * H * D + 4 * D) + A * (glob_node + 2 * 2 * D * D))
    )
    B = b.num_scenes
    return {
        "hivt_gflop_per_scene": round(hivt / B / 1e9, 3),
        "gflop_per_scene_ours": round(ours / B / 1e9, 3),
        "edges_per_scene": {k: round(v / B, 1) for k, v in e.items()},
    }


# ------------------------------------------------------------------------------------------------
# timing
# ------------------------------------------------------------------------------------------------
CLOCK = time.perf_counter  # --clock cpu: time.process_time (CPU seconds of this process)


def _timed(fn, batches: list[Batch], iters: int, warmup: int = 1) -> list[float]:
    for i in range(warmup):
        fn(batches[i % len(batches)])
    times = []
    for i in range(iters):
        t0 = CLOCK()
        fn(batches[i % len(batches)])
        times.append(CLOCK() - t0)
    return times


def _rate(times: list[float], scenes: int) -> dict[str, float]:
    return {
        "scenes_per_s": scenes / statistics.median(times),
        "scenes_per_s_best": scenes / min(times),
        "ms_per_batch_median": 1e3 * statistics.median(times),
    }


def bench_forward(name: str, spec: dict, heads: list[str], iters: int, profile: bool) -> dict:
    bs = spec["batch"]
    batches = make_batches(2, bs, spec["agents"], spec["obs"], spec["fut"], spec["lanes"], seed=1)
    res: dict = {"spec": spec}
    for head in heads:
        torch.manual_seed(0)
        model = HiVT(
            ModelConfig(num_observed=spec["obs"], num_future=spec["fut"], num_modes=6, head=head)
        ).eval()

        def fwd(b: Batch, model: HiVT = model) -> None:
            with torch.no_grad():
                model(b)

        t = _timed(fwd, batches, iters)
        r = _rate(t, bs)
        r["params"] = count_parameters(model)
        res[head] = r
        if head == heads[0]:
            res.update(flops(batches[0], model.cfg))
            if profile:
                res["profile"] = profile_forward(model, batches[0])
    base = res[heads[0]]["scenes_per_s"]
    for head in heads:
        res[head]["ratio_vs_" + heads[0]] = res[head]["scenes_per_s"] / base
    res["gflops_hivt_equiv"] = res["hivt_gflop_per_scene"] * base
    res["gflops_ours"] = res["gflop_per_scene_ours"] * base
    res["speedup_vs_official"] = base / REFERENCE["fwd_" + name]
    return res


def bench_train(name: str, spec: dict, heads: list[str], iters: int) -> dict:
    from model.losses import TrajectoryLoss

    bs = spec["batch"]
    batches = make_batches(
        2,
        bs,
        spec["agents"],
        spec["obs"],
        spec["fut"],
        spec["lanes"],
        seed=2,
        hz=spec.get("hz", 10.0),
        agent_radius=spec.get("agent_radius", 24.0),
    )
    res: dict = {"spec": spec}
    for head in heads:
        torch.manual_seed(0)
        model = HiVT(
            ModelConfig(num_observed=spec["obs"], num_future=spec["fut"], num_modes=spec["K"], head=head)
        )
        model.train()
        loss_fn = TrajectoryLoss(head)
        opt = torch.optim.AdamW(model.parameters(), lr=5e-4, weight_decay=1e-4)

        def step(b: Batch, model: HiVT = model, opt: torch.optim.Optimizer = opt, loss_fn=loss_fn) -> None:
            opt.zero_grad(set_to_none=True)
            out = model(b)
            loss_fn(out, b.y, b.y_valid)["loss"].backward()
            opt.step()

        t = _timed(step, batches, iters)
        r = _rate(t, bs)
        r["params"] = count_parameters(model)
        res[head] = r
    base = res[heads[0]]["scenes_per_s"]
    for head in heads:
        res[head]["ratio_vs_" + heads[0]] = res[head]["scenes_per_s"] / base
    res["speedup_vs_official"] = base / REFERENCE["train_" + name]
    return res


def profile_forward(model: HiVT, b: Batch) -> dict:
    """Time per model part (eval, no_grad; the benchmark's clock) and the top operators."""
    from torch.profiler import ProfilerActivity, profile

    parts: dict[str, float] = {}
    le = model.local_encoder
    with torch.no_grad():
        for _ in range(2):
            t0 = CLOCK()
            aa = le.aa_encoder(b)
            t1 = CLOCK()
            te = le.temporal_encoder(aa, b.obs_valid)
            t2 = CLOCK()
            local = le.al_encoder(b, te)
            t3 = CLOCK()
            glob = model.global_interactor(b, local)
            t4 = CLOCK()
            model.decoder(local, glob)
            t5 = CLOCK()
        per = 1e3 / b.num_scenes
        parts = {
            "agent_agent_ms_per_scene": round(per * (t1 - t0), 2),
            "temporal_ms_per_scene": round(per * (t2 - t1), 2),
            "agent_lane_ms_per_scene": round(per * (t3 - t2), 2),
            "global_ms_per_scene": round(per * (t4 - t3), 2),
            "decoder_ms_per_scene": round(per * (t5 - t4), 2),
        }
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            model(b)
    rows = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)[:12]
    total = sum(e.self_cpu_time_total for e in prof.key_averages())
    parts["top_ops_self_pct"] = {e.key: round(100 * e.self_cpu_time_total / total, 1) for e in rows}
    return parts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="few iterations, small batches")
    ap.add_argument("--profile", action="store_true", help="per-part timings and top operators")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument(
        "--clock",
        choices=["wall", "cpu"],
        default="wall",
        help="cpu: time by CPU seconds of this process (with --threads 1 this is robust to other "
        "processes sharing the machine; with more threads it also counts spin-waiting)",
    )
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    global CLOCK
    CLOCK = time.process_time if args.clock == "cpu" else time.perf_counter
    from model.decoder import HEADS

    heads = list(HEADS)
    q = args.quick
    fwd_iters = 2 if q else 6
    train_iters = 2 if q else 10
    out: dict = {
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "cpu": platform.processor() or platform.machine(),
        "load_avg_start": os.getloadavg(),
        "quick": q,
        "clock": args.clock,
        "forward": {},
        "train": {},
    }
    specs_fwd = {
        "av1": {"obs": 20, "fut": 30, "agents": 30, "lanes": 300, "batch": 4 if q else 32},
        "av2": {"obs": 50, "fut": 60, "agents": 50, "lanes": 600, "batch": 4 if q else 32},
    }
    t0 = time.perf_counter()
    for name, spec in specs_fwd.items():
        out["forward"][name] = bench_forward(name, spec, heads, fwd_iters, args.profile)
    specs_train = {
        "eth": {
            "obs": 8,
            "fut": 12,
            "agents": 8,
            "lanes": 0,
            "K": 20,
            "batch": 32,
            "hz": 2.5,
            "agent_radius": 8.0,
        },
        "driving": {"obs": 20, "fut": 30, "agents": 15, "lanes": 150, "K": 6, "batch": 16},
    }
    for name, spec in specs_train.items():
        out["train"][name] = bench_train(name, spec, heads if not q else heads[:1], train_iters)
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out["load_avg_end"] = os.getloadavg()
    if max(out["load_avg_start"][0], out["load_avg_end"][0]) > 1.2:
        out["warning"] = (
            "other processes were using the CPU (load average > 1.2): multi-threaded timings stall "
            "at every parallel region while a core is taken and are not representative"
        )
    out["wall_s"] = time.perf_counter() - t0
    out["official_reference_scenes_per_s"] = REFERENCE
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
