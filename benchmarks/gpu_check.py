"""Bounded GPU check (issue 18): forward and training throughput at Argoverse-2 size on one device,
fp32 and bf16 autocast, evidential vs laplace; prints JSON. Takes ~1-3 minutes on a GPU.

    .venv/bin/python benchmarks/gpu_check.py --device cuda
    .venv/bin/python benchmarks/gpu_check.py --device cpu --quick   # the same code path on the CPU
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.bench_model import make_batches  # noqa: E402
from model.device import autocast, float32, resolve_device  # noqa: E402
from model.hivt import HiVT, ModelConfig  # noqa: E402
from model.losses import TrajectoryLoss  # noqa: E402


def _sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def _rate(fn, dev: torch.device, iters: int, scenes: int) -> float:
    fn()
    _sync(dev)
    t0 = time.perf_counter()
    for _ in range(iters):
        fn()
    _sync(dev)
    return round(scenes * iters / (time.perf_counter() - t0), 2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    dev = resolve_device(args.device)
    bs, iters = (2, 1) if args.quick else (32, 10)
    batch = make_batches(1, bs, 50, 50, 60, 600, seed=2)[0].to(dev)
    out: dict = {"device": str(dev), "name": torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu",
                 "batch": bs, "torch": torch.__version__, "results": {}}
    for head in ("laplace", "evidential"):
        torch.manual_seed(0)
        model = HiVT(ModelConfig(num_observed=50, num_future=60, num_modes=6, head=head)).to(dev)
        loss_fn = TrajectoryLoss(head)
        opt = torch.optim.AdamW(model.parameters(), lr=5e-4)
        for amp in (False, True):
            def fwd(model=model, amp=amp) -> None:
                model.eval()
                with torch.no_grad(), autocast(dev, amp):
                    model(batch)

            def step(model=model, amp=amp, loss_fn=loss_fn, opt=opt) -> None:
                model.train()
                opt.zero_grad(set_to_none=True)
                with autocast(dev, amp):
                    o = model(batch)
                loss_fn(float32(o), batch.y, batch.y_valid)["loss"].backward()
                opt.step()

            key = f"{head}/{'bf16' if amp else 'fp32'}"
            out["results"][key] = {"forward_scenes_per_s": _rate(fwd, dev, iters, bs),
                                   "train_scenes_per_s": _rate(step, dev, iters, bs)}
            print(json.dumps({key: out["results"][key]}), file=sys.stderr, flush=True)
    if dev.type == "cuda":
        out["max_memory_gib"] = round(torch.cuda.max_memory_allocated(dev) / 2**30, 2)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
