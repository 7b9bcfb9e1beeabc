"""Forward efficiency at Argoverse 2 size (issue 18.5): achieved FLOP rate as a share of the measured
single-thread GEMM peak, and the evidential head's cost against Laplace; prints JSON.

    .venv/bin/python benchmarks/bench_forward_peak.py            # Av2-sized, batch 8, 1 thread
    .venv/bin/python benchmarks/bench_forward_peak.py --rounds 7

* **FLOPs** of one forward (eval, no_grad, fp32) by ``torch.utils.flop_counter.FlopCounterMode``,
  with formulas registered for what it does not count by itself: oneDNN's fused linear
  (``mkldnn._linear_pointwise``, the model's inference GEMMs) and CPU flash attention
  (``_scaled_dot_product_flash_attention_for_cpu``, counted as the full S x S product, as torch counts
  its GPU kernels). Ops that take time but have no formula (gathers, softmax, LayerNorm) count 0,
  so the rate is GEMM-like work per second; ``bench_model.flops`` gives an analytic cross-check.
* **Peak**: the best of square and model-shaped single-thread ``torch.mm`` rates.
* **Time**: median forward over ``rounds`` alternations of the two heads on the same batch.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode, flop_registry, register_flop_formula

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.bench_model import flops as analytic_flops  # noqa: E402
from benchmarks.bench_model import make_batches  # noqa: E402
from model.hivt import HiVT, ModelConfig  # noqa: E402

AV2 = dict(batch=8, agents=50, obs=50, fut=60, lanes=600, K=6)


def _linear_flops(x_shape, w_shape) -> int:
    m = 1
    for d in x_shape[:-1]:
        m *= d
    return 2 * m * w_shape[0] * w_shape[1]


def _register_custom_formulas() -> None:
    ops = torch.ops.mkldnn._linear_pointwise
    if ops in flop_registry:  # registered already (this process)
        return
    # .default is (X, W, B, attr, ...), .binary (X, other, W, B, attr); shapes arrive in place of
    # tensors, so a 2-d third argument means .binary (B is 1-d or None)
    @register_flop_formula(ops)
    def _mkldnn_linear(x_shape, a1, a2=None, *args, out_shape=None, **kw) -> int:
        binary = isinstance(a2, (tuple, list, torch.Size)) and len(a2) == 2
        return _linear_flops(x_shape, a2 if binary else a1)

    @register_flop_formula(torch.ops.aten._scaled_dot_product_flash_attention_for_cpu)
    def _sdpa_cpu(q_shape, k_shape, v_shape, *args, out_shape=None, **kw) -> int:
        b, h, s_q, d = q_shape
        s_k = k_shape[-2]
        return 2 * 2 * b * h * s_q * s_k * d  # q k^T and p v


def gemm_peak(reps: int = 5) -> dict:
    """Best single-thread fp32 GEMM rate (GFLOP/s) over square and model-like shapes."""
    shapes = {"1024^3": (1024, 1024, 1024), "E x 128 -> 64": (16384, 128, 64), "E x 64 -> 64": (16384, 64, 64),
              "A x 64 -> 256": (4096, 64, 256)}
    out = {}
    for name, (m, k, n) in shapes.items():
        a, b = torch.randn(m, k), torch.randn(k, n)
        best = float("inf")
        for _ in range(reps):
            t0 = time.perf_counter()
            torch.mm(a, b)
            best = min(best, time.perf_counter() - t0)
        out[name] = round(2 * m * k * n / best / 1e9, 1)
    return {"gflops": out, "peak_gflops": max(out.values())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    _register_custom_formulas()
    b = make_batches(1, AV2["batch"], AV2["agents"], AV2["obs"], AV2["fut"], AV2["lanes"], seed=1)[0]
    models = {}
    for head in ("laplace", "evidential"):
        torch.manual_seed(0)
        models[head] = HiVT(ModelConfig(num_observed=AV2["obs"], num_future=AV2["fut"], num_modes=AV2["K"],
                                        head=head)).eval()
    counted = {}
    with torch.no_grad():
        for head, m in models.items():
            fc = FlopCounterMode(display=False)
            with fc:
                m(b)
            counted[head] = fc.get_total_flops()
            m(b)  # warm-up
        times: dict[str, list[float]] = {h: [] for h in models}
        for _ in range(args.rounds):
            for head, m in models.items():  # alternate, so that load changes hit both heads
                t0 = time.perf_counter()
                m(b)
                times[head].append(time.perf_counter() - t0)
    peak = gemm_peak()
    res: dict = {"config": AV2, "threads": args.threads, "rounds": args.rounds, "gemm_peak": peak,
                 "analytic_gflop_per_scene": analytic_flops(b, models["evidential"].cfg)["gflop_per_scene_ours"]}
    for head in models:
        t = statistics.median(times[head])
        rate = counted[head] / t / 1e9
        res[head] = {"counted_gflop_per_scene": round(counted[head] / AV2["batch"] / 1e9, 3),
                     "ms_per_batch": round(1e3 * t, 1), "scenes_per_s": round(AV2["batch"] / t, 2),
                     "gflops": round(rate, 1), "share_of_peak": round(rate / peak["peak_gflops"], 3)}
    res["evidential_over_laplace_time"] = round(
        statistics.median(times["evidential"]) / statistics.median(times["laplace"]), 3)
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
