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
from dataclasses import replace
from pathlib import Path

from curator.experiment import ExperimentConfig
from curator.experiment.training import train_config
from curator.train import train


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
    cfg = ExperimentConfig.from_dict(json.loads((args.run_dir / "config.json").read_text()))
    ids = json.loads((seed_dir / "split.json").read_text())["seed_split"]
    init = None
    if args.row != "base":
        ids = ids + json.loads((seed_dir / "selections" / f"{args.row}.json").read_text())["scenario_ids"]
        init = seed_dir / "models" / "base" / "model.pt"
    # the experiment's own training settings, only the two patiences changed (no density: it is fitted
    # after training and changes no curve)
    tc = replace(train_config(cfg, args.seed, init is not None, novelty=False),
                 plateau_patience=args.plateau_patience, patience=args.patience)
    res = train([Path(p) for p in cfg.data], args.out, head=cfg.head, config=tc,
                model_overrides=cfg.model or None, feature_config=cfg.feature_config(), init=init, subset=ids,
                val=[Path(p) for p in cfg.val_data], progress=True, resume=(args.out / "last.pt").exists())
    curve = [round(r["val_minFDE"], 4) for r in res.history]
    print(json.dumps({"row": args.row, "seed": args.seed, "plateau_patience": args.plateau_patience,
                      "patience": args.patience, "epochs": len(curve), "best": res.best,
                      "stopped_by": res.stopped_by, "val_minFDE": curve}))


if __name__ == "__main__":
    main()
