"""What each fused training path is worth: the training step with one of them switched off at a time,
in one process, alternating rounds; prints JSON.

    .venv/bin/python benchmarks/bench_train_toggles.py                     # every configuration
    .venv/bin/python benchmarks/bench_train_toggles.py --configs drive32_b16,eth_b32 --rounds 5

Variants: ``fused`` (the trainer as it is), ``attention off`` (the temporal transformer's dropout
attention as separate autograd ops, ``model.dropout_attention`` not used), ``adamw off`` (AdamW's
per-parameter loop instead of its fused kernel). The step is the trainer's: forward, loss, backward,
gradient clipping, optimiser step. Each round runs one step of every variant (rotating order) in one
process, and the per-round ratios are summarised (median, quartiles): the variants see the same
moments of a shared box's load, which comparisons across processes (``bench_train_step.py --before``)
do not. Process CPU time; configurations from ``bench_train_step.CONFIGS``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.bench_train_step import CONFIGS, training_setup  # noqa: E402
from curator.train import make_optimizer  # noqa: E402
import model.local_encoder as local_encoder  # noqa: E402


def _unfused_attention(q, k, v, causal, drop):
    """The temporal attention as separate autograd ops (what the layer ran before the fused node)."""
    Sq, S, d = q.shape[2], k.shape[2], q.shape[3]
    s = torch.matmul(q, k.transpose(-1, -2)) * (d**-0.5)
    if causal:
        s = s + torch.full((Sq, S), float("-inf"), device=s.device, dtype=s.dtype).triu_(1)
    return torch.matmul(drop(torch.softmax(s, dim=-1)), v)


def measure(config: str, head: str, rounds: int, steps: int) -> dict:
    model, batches, loss_fn, _ = training_setup(".", config, head, threads=1, n_batches=2)
    fused_attention = local_encoder.dropout_attention
    opts = {"fused": make_optimizer(model.parameters(), lr=5e-4, weight_decay=1e-4),
            "unfused": torch.optim.AdamW(model.parameters(), lr=5e-4, weight_decay=1e-4)}
    variants = {"fused": (fused_attention, "fused"), "attention off": (_unfused_attention, "fused"),
                "adamw off": (fused_attention, "unfused")}

    def step(opt, b) -> None:
        opt.zero_grad(set_to_none=True)
        loss_fn(model(b), b.y, b.y_valid)["loss"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()

    names = list(variants)
    for name in names:  # warm-up of each variant's path
        local_encoder.dropout_attention, opt_name = variants[name]
        step(opts[opt_name], batches[0])
    times: dict[str, list[float]] = {name: [] for name in names}
    for r in range(rounds * steps):
        # one step of every variant per round, in rotating order: the variants see the same moments of
        # the box's load, and the per-round ratios cancel most of it
        for name in names[r % len(names):] + names[:r % len(names)]:
            local_encoder.dropout_attention, opt_name = variants[name]
            t0 = time.process_time()
            step(opts[opt_name], batches[r % 2])
            times[name].append(time.process_time() - t0)
    local_encoder.dropout_attention = fused_attention
    ratios = {name: sorted(a / f for a, f in zip(times[name], times["fused"])) for name in names if name != "fused"}
    return {"cpu_s_per_step": {k: round(statistics.median(v), 4) for k, v in times.items()},
            "speedup_of_fused_over": {k: round(statistics.median(v), 3) for k, v in ratios.items()},
            "speedup_quartiles": {k: [round(v[len(v) // 4], 3), round(v[(3 * len(v)) // 4], 3)]
                                  for k, v in ratios.items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--configs", default=",".join(CONFIGS))
    ap.add_argument("--head", default="evidential")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=4, help="rounds x steps paired steps per variant")
    args = ap.parse_args()
    out = {"head": args.head, "rounds": args.rounds, "steps": args.steps, "threads": 1, "results": {}}
    for config in args.configs.split(","):
        out["results"][config] = measure(config, args.head, args.rounds, args.steps)
        print(json.dumps({config: out["results"][config]}), file=sys.stderr, flush=True)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
