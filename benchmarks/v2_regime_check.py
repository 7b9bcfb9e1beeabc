"""Is a protocol-v2 row's outcome its data's or its schedule's luck? Retrain one finished row of a run
with the same data, the same Base to start from and the same recipe, under another *training* seed
(batch order and dropout only), and compare its validation curve with the row's
(docs/results/importance-sampling-v2.md, "regime check"). A diagnostic beside the experiment: its
trainings are not rows and change no record.

    .venv/bin/python benchmarks/v2_regime_check.py --out /work/v2/driving-shift-c8 --seed 0 \
        --row random+50 --train-seed 1 --work /work/ref/regime-check
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from curator.experiment.config import ExperimentConfig  # noqa: E402
from curator.experiment.training import run_training, training_task  # noqa: E402
from curator.train import load_scene_features  # noqa: E402


def row_train_ids(out: Path, seed: int, row: str) -> list[str]:
    """The row's training scenes: the seed split plus its selection (``full-*``: the whole pool)."""
    split = json.loads((out / f"seed-{seed}" / "split.json").read_text())
    seed_ids = split["seed_split"]
    if row.startswith("full-"):
        return sorted(json.loads((out / "splits.json").read_text())["pool"])
    sel = json.loads((out / f"seed-{seed}" / "selections" / f"{row}.json").read_text())
    return sorted(set(seed_ids) | set(sel["scenario_ids"]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True, help="the protocol-v2 run's --out")
    ap.add_argument("--seed", type=int, default=0, help="the experiment seed whose row is retrained")
    ap.add_argument("--row", required=True, help="e.g. random+50 (a row continued from the Base)")
    ap.add_argument("--train-seed", type=int, required=True, help="the training seed (the row's own: --seed)")
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--epochs", type=int, help="stop after this many (a check of the harness: --train-seed equal "
                                               "to --seed must repeat the row's recorded curve)")
    args = ap.parse_args()
    cfg = ExperimentConfig.from_dict(json.loads((args.out / "config.json").read_text()))
    splits = json.loads((args.out / "splits.json").read_text())
    ids = row_train_ids(args.out, args.seed, args.row)
    fcfg = cfg.feature_config()
    pool = {it.scenario_id: it for it in load_scene_features([Path(p) for p in cfg.data], fcfg, set(ids))}
    val = sorted(load_scene_features([Path(p) for p in splits["val_paths"]], fcfg, set(splits["val"])),
                 key=lambda it: it.scenario_id)
    base = args.out / f"seed-{args.seed}" / "models" / "base" / "model.pt"
    run = args.work / f"seed-{args.seed}-{args.row}-train-seed-{args.train_seed}"
    if args.epochs:
        cfg = ExperimentConfig.from_dict({**cfg.to_dict(), "epochs": args.epochs, "finetune_epochs": None})
        run = run.with_name(run.name + f"-{args.epochs}-epochs")
    # the experiment's own training of the row, with the training seed in the experiment seed's place
    task = training_task(cfg, run, args.train_seed, args.row, ids, None if args.row == "full-scratch" else base, None)
    res = run_training(task, [pool[i] for i in ids], val)
    print(json.dumps({"row": args.row, "seed": args.seed, "train_seed": args.train_seed, "scenes": len(ids),
                      "epochs": len(res.history), "best": res.best}, indent=1, default=str))


if __name__ == "__main__":
    main()
