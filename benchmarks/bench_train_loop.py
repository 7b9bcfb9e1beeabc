"""End-to-end training-epoch throughput vs the pure step on the same batches (issue 18.3); prints JSON.

    .venv/bin/python benchmarks/bench_train_loop.py                 # ETH/UCY zara1 train split
    .venv/bin/python benchmarks/bench_train_loop.py --epochs 3

The epoch is the trainer's own (``curator.train._TrainingRun.train_epoch``: size-bucketed batching,
collation, forward, loss, backward, gradient clipping, AdamW, progress bookkeeping); the pure step
replays the same batches, collated beforehand, through forward + loss + backward + clip + AdamW.
Both are timed in process CPU time (the box is shared), alternating, one torch thread. Features are
built once before training in both cases (``load_scene_features``), as the trainer does.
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


def main() -> None:
    from curator.corpus import ingest_corpus
    from curator.train import TrainConfig, _TrainingRun, batches, load_scene_features, seed_everything
    from model.features import FeatureConfig, collate
    from model.hivt import HiVT, ModelConfig

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--shared", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench_train_loop"))
    ap.add_argument("--epochs", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(1)
    data = args.work / "zara1-train"
    if not data.exists():
        ingest_corpus("eth-ucy", args.shared / "eth_ucy" / "zara1" / "train", data, workers=1, stride=4)
    fcfg = FeatureConfig()
    t0 = time.process_time()
    items = load_scene_features(data, fcfg)
    features_s = time.process_time() - t0
    cfg = TrainConfig(epochs=args.epochs, batch_size=32, threads=1, novelty=False, schedule="constant")
    seed_everything(0)
    mcfg = ModelConfig(num_observed=items[0].num_observed, num_future=items[0].num_future, num_modes=20)
    run = _TrainingRun(cfg, "evidential", args.work / "run", HiVT(mcfg), mcfg, fcfg, None, items, [], [], {})
    pre = [collate(c) for c in batches(items, cfg.batch_size, torch.Generator().manual_seed(1))]

    def pure_epoch() -> None:
        run.model.train()
        for b in pre:
            losses = run.loss_fn(run.model(b), b.y, b.y_valid)
            run.opt.zero_grad(set_to_none=True)
            losses["loss"].backward()
            torch.nn.utils.clip_grad_norm_(run.model.parameters(), cfg.grad_clip)
            run.opt.step()

    loop, pure = [], []
    for e in range(args.epochs):
        c0 = time.process_time()
        run.train_epoch(e, None)
        loop.append(time.process_time() - c0)
        c0 = time.process_time()
        pure_epoch()
        pure.append(time.process_time() - c0)
    n = len(items)
    out = {
        "data": str(data), "scenes": n, "batches": len(pre), "features_cpu_s": round(features_s, 2),
        "epoch_loop_cpu_s": [round(x, 2) for x in loop], "pure_steps_cpu_s": [round(x, 2) for x in pure],
        "loop_scenes_per_cpu_s": round(n / statistics.median(loop), 2),
        "pure_scenes_per_cpu_s": round(n / statistics.median(pure), 2),
        "loop_over_pure": round(statistics.median(pure) / statistics.median(loop), 3),
    }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
