"""ETH/UCY leave-one-out: train the evidential model (K=20) per scene, report minADE_20/minFDE_20.

    .venv/bin/python benchmarks/eth_ucy_loo.py --out runs/eth_ucy [--scenes eth,hotel,...] [--epochs 30]

For each scene: ingest <scene>/{train,val,test} (Social-GAN protocol, min_agents=1), train on train,
early-stop on val, evaluate the scored agents of test, next to constant velocity (deterministic and
20 samples with 25 degree heading noise). Prints JSON; also writes <out>/results.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from curator.corpus import ingest_corpus  # noqa: E402
from curator.train import TrainConfig, evaluate_features, load_scene_features, train  # noqa: E402
from model.baselines import constant_velocity  # noqa: E402
from model.checkpoint import load_model  # noqa: E402
from model.metrics import agent_metrics  # noqa: E402
from storage.shards import iter_corpus  # noqa: E402

DATA = REPO.parent / "shared" / "data" / "eth_ucy"
SCENES = ("eth", "hotel", "univ", "zara1", "zara2")


def cv_metrics(corpus: Path) -> dict:
    acc = {1: [], 20: []}
    for scn in iter_corpus(corpus):
        m = scn.scored_mask
        gt, v = scn.positions[m, scn.num_observed:], scn.valid[m, scn.num_observed:]
        for k in acc:
            p = constant_velocity(scn, k, 25.0 if k > 1 else 0.0, seed=0)[m]
            am = agent_metrics(p, gt, v, np.full((m.sum(), k), 1.0 / k))
            acc[k].append(np.stack([am["minADE"], am["minFDE"]], 1))
    return {f"cv_{k}": np.concatenate(a).mean(0).round(3).tolist() for k, a in acc.items()}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, default=REPO / "runs" / "eth_ucy")
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--epochs", type=int, default=30)
    ap.add_argument("--embed-dim", type=int, default=64)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--patience", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    results = {}
    path = args.out / "results.json"
    if path.exists():
        results = json.loads(path.read_text())
    for scene in args.scenes.split(","):
        if scene in results and "model" in results[scene]:
            continue
        t0 = time.perf_counter()
        dirs = {}
        for split in ("train", "val", "test"):
            d = args.out / "data" / f"{scene}-{split}"
            if not (d / "manifest.json").exists():
                ingest_corpus("eth-ucy", DATA / scene / split, d, shard_size=2000, force=True)
            dirs[split] = d
        run = args.out / f"run-{scene}"
        res = train(dirs["train"], run, head="evidential", val=dirs["val"], progress=True,
                    config=TrainConfig(epochs=args.epochs, batch_size=args.batch_size, lr=args.lr,
                                       patience=args.patience, seed=args.seed,
                                       threads=args.threads),
                    model_overrides={"embed_dim": args.embed_dim, "num_modes": 20})
        lm = load_model(res.model_path)
        test_items = load_scene_features(dirs["test"], lm.feature_config)
        m = evaluate_features(lm.model, test_items)
        results[scene] = {"model": [round(m["minADE"], 3), round(m["minFDE"], 3)], "agents": m["agents"],
                          **cv_metrics(dirs["test"]), "epochs_run": len(res.history),
                          "best_epoch": res.best["epoch"], "seconds": round(time.perf_counter() - t0, 1),
                          "parameters": res.parameters}
        args.out.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(results, indent=2))
        print(scene, json.dumps(results[scene]), flush=True)
    done = [s for s in SCENES if s in results]
    if done:
        results["avg"] = {k: np.mean([results[s][k] for s in done], 0).round(3).tolist()
                          for k in ("model", "cv_1", "cv_20")}
        results["avg"]["scenes"] = done
        path.write_text(json.dumps(results, indent=2))
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
