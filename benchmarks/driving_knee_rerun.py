"""Retrain one training of a protocol-v2 seed with another plateau / early-stopping patience.

The diagnostic behind protocol change 8 (docs/protocol-v2.md): does a training that stopped before
the driving model's knee cross it when the schedule lets it? Takes the seed's split, selection and
Base from an experiment directory (``--out`` of ``curator experiment run``), changes only
``--plateau-patience`` / ``--patience``, and prints the new curve as JSON. ``--row base`` trains
the Base again from scratch; any other row starts from the seed's Base, as the experiment does.

    python benchmarks/driving_knee_rerun.py --run-dir RUN --seed 2 --row random+25 \\
        --plateau-patience 8 --patience 30 --out runs/knee/random+25-pp8
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from curator.train import TrainConfig, train
from model.features import FeatureConfig
from model.losses import LossConfig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run-dir", type=Path, required=True, help="the experiment's --out directory")
    ap.add_argument("--seed", type=int, required=True)
    ap.add_argument("--row", required=True, help="base, or a row such as random+25")
    ap.add_argument("--plateau-patience", type=int, required=True)
    ap.add_argument("--patience", type=int, required=True)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    seed_dir = args.run_dir / f"seed-{args.seed}"
    base_cfg = json.loads((seed_dir / "models" / "base" / "config.json").read_text())
    exp = json.loads((args.run_dir / "config.json").read_text())
    ids = json.loads((seed_dir / "split.json").read_text())["seed_split"]
    init = None
    if args.row != "base":
        ids = ids + json.loads((seed_dir / "selections" / f"{args.row}.json").read_text())["scenario_ids"]
        init = seed_dir / "models" / "base" / "model.pt"
    tc = {**base_cfg["train_config"], "plateau_patience": args.plateau_patience, "patience": args.patience,
          "novelty": False}  # the density is fitted after training: it changes no curve
    model = {k: v for k, v in base_cfg["model"].items() if k not in ("head", "num_observed", "num_future")}
    res = train([Path(p) for p in base_cfg["data"]], args.out, head=base_cfg["model"]["head"],
                config=TrainConfig(**tc), model_overrides=None if init else model,
                loss_config=LossConfig(**base_cfg["loss_config"]), feature_config=FeatureConfig(**base_cfg["features"]),
                init=init, subset=ids, val=[Path(p) for p in exp["val_data"]], progress=True,
                resume=(args.out / "last.pt").exists())
    curve = [round(r["val_minFDE"], 4) for r in res.history]
    print(json.dumps({"row": args.row, "seed": args.seed, "plateau_patience": args.plateau_patience,
                      "patience": args.patience, "epochs": len(curve), "best": res.best,
                      "stopped_by": res.stopped_by, "val_minFDE": curve}))


if __name__ == "__main__":
    main()
