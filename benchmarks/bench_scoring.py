"""Scoring pipeline throughput vs the pure model, same batch size. Prints JSON.

    .venv/bin/python benchmarks/bench_scoring.py [--scenarios 256] [--batch-size 32] [--threads 2]

pure model = collate + forward on prebuilt features (what bench_model measures);
pipeline   = curator.score.score end to end: checksum, shard read, features, model, uncertainty,
             Parquet score file, catalogue updates.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from curator.corpus import generate_corpus  # noqa: E402
from curator.score import score  # noqa: E402
from curator.train import load_scene_features  # noqa: E402
from model.checkpoint import save_checkpoint  # noqa: E402
from model.features import FeatureConfig, collate  # noqa: E402
from model.hivt import HiVT, ModelConfig  # noqa: E402
from storage.catalogue import Catalogue  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenarios", type=int, default=256)
    ap.add_argument("--shards", type=int, default=4)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--head", default="evidential")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    work = Path(tempfile.mkdtemp(prefix="curator-bench-score-"))
    generate_corpus(work / "corpus", args.scenarios, args.shards, seed=0)
    torch.manual_seed(0)
    cfg = ModelConfig(head=args.head)
    model = HiVT(cfg).eval()
    ckpt = save_checkpoint(work / "model.pt", model, cfg, FeatureConfig())

    items = load_scene_features(work / "corpus", FeatureConfig())
    with torch.no_grad():
        model(collate(items[: args.batch_size]))  # warm-up
        t0 = time.perf_counter()
        for i in range(0, len(items), args.batch_size):
            model(collate(items[i : i + args.batch_size]))
        pure = time.perf_counter() - t0

    cat = Catalogue(f"sqlite:///{work / 'cat.db'}")
    cat.register_corpus(work / "corpus")
    t0 = time.perf_counter()
    run = score(cat, ckpt, scores_root=work / "scores", batch_size=args.batch_size, progress=False)
    pipe = time.perf_counter() - t0
    n = len(items)
    print(json.dumps({
        "scenarios": n, "agents_per_scenario": round(sum(it.num_agents for it in items) / n, 1),
        "batch_size": args.batch_size, "threads": args.threads, "head": args.head,
        "pure_model_scenes_per_s": round(n / pure, 2), "pipeline_scenes_per_s": round(n / pipe, 2),
        "pipeline_over_pure": round(pure / pipe, 3), "rows": run.rows, "status": run.status,
    }, indent=2))


if __name__ == "__main__":
    main()
