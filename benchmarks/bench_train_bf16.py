"""bf16 autocast of the training forward on a CPU (``--mixed-precision``) against float32; prints JSON.

    .venv/bin/python benchmarks/bench_train_bf16.py                          # speed, every configuration
    .venv/bin/python benchmarks/bench_train_bf16.py --configs drive32_b16 --curve-steps 200 --seeds 0,1

Speed: each round runs one float32 and one bf16 step (alternating order) in one process, process CPU
time, one thread; the per-round ratios are summarised (median, quartiles), so both arms see the same
moments of a shared box's load. Same training: from the same initial weights and dropout seed, the
loss curves of both arms over ``--curve-steps`` steps on a cycle of seeded batches, set against the
difference between two dropout seeds of float32 (the noise a training has anyway). The step is the
trainer's: forward under ``model.device.autocast``, loss in float32, backward, clipping, fused AdamW.
Only a CPU with native bf16 (``cpu_has_native_bf16``: AVX512-BF16 or AMX) can gain.
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.bench_train_step import CONFIGS, training_setup  # noqa: E402
from curator.train import make_optimizer  # noqa: E402
from model.device import autocast, cpu_has_native_bf16, float32  # noqa: E402

CPU = torch.device("cpu")


def _step(model, loss_fn, opt, b, bf16: bool) -> float:
    opt.zero_grad(set_to_none=True)
    with autocast(CPU, bf16):
        out = model(b)
    loss = loss_fn(float32(out), b.y, b.y_valid)["loss"]
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
    opt.step()
    return float(loss.detach())


def speed(config: str, head: str, rounds: int) -> dict:
    model, batches, loss_fn, _ = training_setup(".", config, head, threads=1, n_batches=2)
    opt = make_optimizer(model.parameters(), lr=5e-4, weight_decay=1e-4)
    for bf16 in (False, True):  # warm-up of both paths
        _step(model, loss_fn, opt, batches[0], bf16)
    times: dict[bool, list[float]] = {False: [], True: []}
    for r in range(rounds):
        for bf16 in ((False, True) if r % 2 else (True, False)):
            t0 = time.process_time()
            _step(model, loss_fn, opt, batches[r % 2], bf16)
            times[bf16].append(time.process_time() - t0)
    ratios = sorted(a / b for a, b in zip(times[False], times[True]))
    return {"cpu_s_per_step": {"float32": round(statistics.median(times[False]), 4),
                               "bf16": round(statistics.median(times[True]), 4)},
            "bf16_speedup": round(statistics.median(ratios), 3),
            "bf16_speedup_quartiles": [round(ratios[len(ratios) // 4], 3), round(ratios[(3 * len(ratios)) // 4], 3)]}


def _curve(initial, batches, loss_fn, steps: int, seed: int, bf16: bool) -> list[float]:
    model = copy.deepcopy(initial)
    opt = make_optimizer(model.parameters(), lr=5e-4, weight_decay=1e-4)
    torch.manual_seed(seed)  # dropout masks
    return [_step(model, loss_fn, opt, batches[i % len(batches)], bf16) for i in range(steps)]


def same_training(config: str, head: str, steps: int, seeds: list[int]) -> dict:
    initial, batches, loss_fn, _ = training_setup(".", config, head, threads=1, n_batches=8)
    curves = {(s, bf16): _curve(initial, batches, loss_fn, steps, s, bf16) for s in seeds for bf16 in (False, True)}

    def mean_abs(a, b) -> float:
        return round(statistics.fmean(abs(x - y) for x, y in zip(a, b)), 5)

    tail = max(1, steps // 5)
    out = {"steps": steps, "seeds": seeds,
           "first_loss": {"float32": curves[(seeds[0], False)][0], "bf16": curves[(seeds[0], True)][0]},
           "bf16_vs_float32_same_seed": [mean_abs(curves[(s, False)], curves[(s, True)]) for s in seeds],
           "final_window_bf16_minus_float32": [
               round(statistics.fmean(curves[(s, True)][-tail:]) - statistics.fmean(curves[(s, False)][-tail:]), 5)
               for s in seeds]}
    if len(seeds) > 1:
        out["float32_between_seeds"] = mean_abs(curves[(seeds[0], False)], curves[(seeds[1], False)])
    out["curves"] = {f"seed{s}_{'bf16' if bf16 else 'float32'}": [round(v, 5) for v in c]
                     for (s, bf16), c in curves.items()}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--configs", default=",".join(CONFIGS))
    ap.add_argument("--head", default="evidential")
    ap.add_argument("--rounds", type=int, default=12)
    ap.add_argument("--curve-steps", type=int, default=0, help="also compare loss curves over this many steps")
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--out", type=Path, help="also write the JSON here")
    args = ap.parse_args()
    result = {"cpu_has_native_bf16": cpu_has_native_bf16(), "torch": torch.__version__, "head": args.head,
              "configs": {}}
    for config in args.configs.split(","):
        row = speed(config, args.head, args.rounds)
        if args.curve_steps:
            row["same_training"] = same_training(config, args.head, args.curve_steps,
                                                 [int(s) for s in args.seeds.split(",")])
        result["configs"][config] = row
        print(json.dumps({config: {k: v for k, v in row.items() if k != "same_training"}}), file=sys.stderr)
    text = json.dumps(result, indent=1)
    if args.out:
        args.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
