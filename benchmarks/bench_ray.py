"""Scoring with the Ray engine vs the local pipeline on this machine, and a capacity estimate. JSON.

    .venv/bin/python benchmarks/bench_ray.py [--scenarios 256] [--shards 8] [--cpus 2]

Both engines score the same shards (synthetic, Argoverse-2-sized horizon 50+60) with the same
untrained HiVT-64 evidential checkpoint (throughput does not depend on the weights):
local = one process, ``--cpus`` torch threads; ray = a local Ray instance with ``--cpus`` CPUs and one
single-threaded actor per CPU. Ray's cost is its start-up (cluster + actor pool, reported apart) and
per-shard scheduling; its gain is one model replica per core instead of intra-op threads.

Capacity estimate for S scenarios on N workers (per-shard timings measured here):

    wall(S, N) ~= t_startup + S / (N * r_worker) + (S / shard_size) * t_catalogue / 1

r_worker = scenarios/s of one actor (measured: CPU, 1 thread); t_catalogue = the driver's per-shard
catalogue write (measured). A GPU actor's r_worker is not measured here (no GPU in this task): the
estimate is printed for CPU actors and, for GPUs, as a function of an r_gpu you supply (--r-gpu).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from curator.corpus import generate_corpus  # noqa: E402
from curator.score import LocalExecutor, score  # noqa: E402
from curator.score_ray import RayExecutor  # noqa: E402
from model.checkpoint import save_checkpoint  # noqa: E402
from model.features import FeatureConfig  # noqa: E402
from model.hivt import HiVT, ModelConfig  # noqa: E402
from storage.catalogue import Catalogue  # noqa: E402


class _Timed:
    """Wraps an executor to record each outcome's per-shard seconds and the first-result latency."""

    def __init__(self, inner):
        self.inner, self.name, self.seconds, self.first = inner, inner.name, [], None

    def run(self, tasks, should_cancel=None, on_batch=None):
        t0 = time.perf_counter()
        for o in self.inner.run(tasks, should_cancel, on_batch):
            if self.first is None:
                self.first = time.perf_counter() - t0
            if o.seconds is not None:
                self.seconds.append(o.seconds)
            yield o


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenarios", type=int, default=256)
    ap.add_argument("--shards", type=int, default=8)
    ap.add_argument("--cpus", type=int, default=2)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--r-gpu", type=float, default=None, help="assumed scenarios/s of one GPU actor")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="curator-bench-ray-"))
    generate_corpus(work / "corpus", args.scenarios, args.shards, seed=0)
    torch.manual_seed(0)
    cfg = ModelConfig(head="evidential")
    ckpt = save_checkpoint(work / "model.pt", HiVT(cfg).eval(), cfg, FeatureConfig())
    cat = Catalogue(f"sqlite:///{work / 'cat.db'}")
    cat.register_corpus(work / "corpus")
    n = args.scenarios
    per_shard = n / args.shards

    torch.set_num_threads(args.cpus)
    local = _Timed(LocalExecutor())
    t0 = time.perf_counter()
    r1 = score(cat, ckpt, scores_root=work / "s_local", batch_size=args.batch_size, progress=False, executor=local)
    t_local = time.perf_counter() - t0

    t0 = time.perf_counter()
    ray_ex = RayExecutor(num_cpus=args.cpus)
    ray_ex._init()
    t_init = time.perf_counter() - t0
    ray = _Timed(ray_ex)
    t0 = time.perf_counter()
    r2 = score(cat, ckpt, scores_root=work / "s_ray", batch_size=args.batch_size, progress=False, executor=ray)
    t_ray = time.perf_counter() - t0
    RayExecutor.shutdown()
    assert r1.rows == r2.rows, (r1.rows, r2.rows)

    # driver-side catalogue cost per shard: total minus the time spent inside shard tasks (local run)
    t_cat = max(t_local - sum(local.seconds), 0.0) / args.shards
    r_actor = per_shard / statistics.median(ray.seconds)  # one single-threaded actor
    r_local = n / t_local
    steady_ray = (n - per_shard) / max(t_ray - ray.first, 1e-9) if ray.first else None
    s_av2, shard_size = 250_000, 1000

    def wall(workers: int, rate: float) -> float:
        return t_init + ray.first + s_av2 / (workers * rate) + (s_av2 / shard_size) * t_cat

    out = {
        "scenarios": n, "shards": args.shards, "cpus": args.cpus, "horizon": "50+60 (AV2-sized)",
        "rows": r1.rows,
        "local": {"seconds": round(t_local, 2), "scenes_per_s": round(r_local, 2),
                  "per_shard_s_median": round(statistics.median(local.seconds), 3)},
        "ray": {"init_seconds": round(t_init, 2), "seconds": round(t_ray, 2), "scenes_per_s": round(n / t_ray, 2),
                "first_shard_latency_s": round(ray.first, 2),
                "steady_scenes_per_s": None if steady_ray is None else round(steady_ray, 2),
                "per_shard_s_median": round(statistics.median(ray.seconds), 3),
                "actor_scenes_per_s": round(r_actor, 2)},
        "ray_over_local_end_to_end": round(t_local / (t_ray + t_init), 3),
        "ray_over_local_steady": None if steady_ray is None else round(steady_ray / r_local, 3),
        "catalogue_s_per_shard": round(t_cat, 4),
        "estimate_250k_av2": {
            "formula": "t_startup + S/(N*r_worker) + (S/shard_size)*t_catalogue",
            "inputs": {"S": s_av2, "shard_size": shard_size, "t_startup_s": round(t_init + ray.first, 2),
                       "r_cpu_actor": round(r_actor, 2), "t_catalogue_s": round(t_cat, 4)},
            "cpu_actors_hours": {str(k): round(wall(k, r_actor) / 3600, 2) for k in (2, 16, 64, 256)},
        },
    }
    if args.r_gpu:
        out["estimate_250k_av2"]["gpu_actors_hours"] = {str(k): round(wall(k, args.r_gpu) / 3600, 3)
                                                       for k in (1, 2, 4, 8)}
        out["estimate_250k_av2"]["inputs"]["r_gpu_assumed"] = args.r_gpu
    text = json.dumps(out, indent=2)
    print(text)
    res = REPO / "benchmarks" / "results"
    res.mkdir(parents=True, exist_ok=True)
    (res / "ray.json").write_text(text + "\n")


if __name__ == "__main__":
    main()
