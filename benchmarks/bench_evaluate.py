"""Inference time per scenario of the methods in the evaluation table; prints JSON.

    .venv/bin/python benchmarks/bench_evaluate.py            # full run (~2-4 min on 2 cores)
    .venv/bin/python benchmarks/bench_evaluate.py --quick    # smoke run (~30 s)

Side by side in one run, on the same synthetic scenes (``storage.synthetic``, Argoverse-2 horizon
50+60 steps at 10 Hz), the same pre-built batches (feature building and collation not timed), fp32,
eval, no_grad, a fixed torch thread count:

* ``laplace``      HiVT-64 with the Laplace head: forward + ``compute_uncertainty``;
* ``evidential``   HiVT-64 with the NIG + Dirichlet head: forward + ``compute_uncertainty``;
* ``mc_dropout``   the evidential model, N = 5 dropout passes + k-means back to K + cluster variance;
* ``ensemble``     5 evidential models (independently initialised), one pass each + the same clustering.

Weights are untrained (timing does not depend on them). Each method runs one untimed warm-up batch,
then ``--repeats`` rounds of timed sweeps over all batches, the methods interleaved round robin;
the median sweep is reported as seconds per scenario, plus the ratio to ``evidential``. On a
shared 2-core machine use ``--threads 1`` (oversubscribed threads distort small kernels badly).
``clustering_s_per_scenario`` isolates the k-means part.
The paper (V100, per prediction): Laplace 5.2e-3 s, EvReg 5.6e-3 s, MC Dropout 5.4e-2 s, Deep
Ensemble (5) 6.2e-2 s, i.e. MC Dropout ~10x and the ensemble ~11x a single evidential pass.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.features import FeatureConfig, build_features, collate
from model.hivt import HiVT, ModelConfig, count_parameters
from model.sampling import cluster_from_outputs, mc_dropout_outputs
from model.uncertainty import compute_uncertainty
from storage.synthetic import generate_scenarios


def _interleaved(fns: dict, batches, repeats: int) -> dict[str, list[float]]:
    """Warm every method up on one batch, then ``repeats`` rounds in which every method sweeps all
    batches in turn (round robin, so a load change on a shared machine hits all methods alike)."""
    for fn in fns.values():
        fn(batches[0])
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            for b in batches:
                fn(b)
            times[name].append(time.perf_counter() - t0)
    return times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="few scenes, one repeat")
    ap.add_argument("--scenes", type=int, default=None)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--passes", type=int, default=5)
    ap.add_argument("--members", type=int, default=5)
    ap.add_argument("--embed-dim", type=int, default=64)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    scenes = args.scenes or (16 if args.quick else 96)
    repeats = args.repeats or (1 if args.quick else 3)
    torch.set_num_threads(args.threads)

    t0 = time.perf_counter()
    scns = list(generate_scenarios(scenes, args.seed))
    fcfg = FeatureConfig()
    feats = [build_features(s, fcfg) for s in scns]
    batches = [collate(feats[i : i + args.batch_size]) for i in range(0, len(feats), args.batch_size)]
    prep_s = time.perf_counter() - t0
    agents = sum(b.num_agents for b in batches)
    lanes = sum(b.num_lanes for b in batches)

    def make(head: str, seed: int) -> HiVT:
        torch.manual_seed(seed)
        return HiVT(ModelConfig(head=head, embed_dim=args.embed_dim)).eval()

    lap = make("laplace", 0)
    evid = make("evidential", 0)
    members = [make("evidential", 1000 * i) for i in range(args.members)]
    k = evid.cfg.num_modes

    @torch.no_grad()
    def single(model):
        def fn(b):
            compute_uncertainty(model(b))

        return fn

    @torch.no_grad()
    def mc(b):
        cluster_from_outputs(mc_dropout_outputs(evid, b, args.passes, seed=args.seed), k=k)

    @torch.no_grad()
    def ens(b):
        cluster_from_outputs([m(b) for m in members], k=k)

    # clustering alone, on candidates precomputed once
    with torch.no_grad():
        cached = [mc_dropout_outputs(evid, b, args.passes, seed=args.seed) for b in batches]
    idx = {id(b): i for i, b in enumerate(batches)}

    def clustering_only(b):
        cluster_from_outputs(cached[idx[id(b)]], k=k)

    methods = {
        "laplace": (single(lap), count_parameters(lap)),
        "evidential": (single(evid), count_parameters(evid)),
        "mc_dropout": (mc, count_parameters(evid)),
        "ensemble": (ens, sum(count_parameters(m) for m in members)),
    }
    times = _interleaved(
        {**{n: fn for n, (fn, _) in methods.items()}, "clustering": clustering_only}, batches, repeats
    )
    res = {}
    for name, (_, params) in methods.items():
        res[name] = {
            "s_per_scenario": statistics.median(times[name]) / scenes,
            "sweeps_s": [round(t, 4) for t in times[name]],
            "parameters": params,
        }
    clus = times["clustering"]
    base = res["evidential"]["s_per_scenario"]
    for r in res.values():
        r["ratio_vs_evidential"] = round(r["s_per_scenario"] / base, 3)
    out = {
        "benchmark": "evaluate_inference",
        "quick": args.quick,
        "scenes": scenes,
        "batch_size": args.batch_size,
        "agents_per_scene": round(agents / scenes, 1),
        "lane_vectors_per_scene": round(lanes / scenes, 1),
        "horizon": [evid.cfg.num_observed, evid.cfg.num_future],
        "num_modes": k,
        "embed_dim": args.embed_dim,
        "mc_passes": args.passes,
        "ensemble_members": args.members,
        "threads": torch.get_num_threads(),
        "repeats": repeats,
        "feature_prep_s": round(prep_s, 3),
        "methods": res,
        "clustering_s_per_scenario": statistics.median(clus) / scenes,
        "torch": torch.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
