"""Is a protocol-v2 row's outcome its data's or its schedule's luck? Retrain one finished row of a run
with the same data, the same Base to start from and the same recipe, under another *training* seed
(batch order and dropout only), and compare its validation curve with the row's
(docs/results/importance-sampling-v2.md, "regime check"). A diagnostic beside the experiment: its
trainings are not rows and change no record.

    .venv/bin/python benchmarks/v2_regime_check.py --out /work/v2/driving-shift-c8 --seed 0 \
        --row random+50 --train-seed 1 --work /work/ref/regime-check
    # then (or while it trains) the two curves side by side:
    .venv/bin/python benchmarks/v2_regime_check.py ... --plot regime-check.png \
        --record docs/results/importance-sampling-v2/driving-shift/seed-0.partial/random+50.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from curator.experiment.config import ExperimentConfig  # noqa: E402
from curator.experiment.results import lr_halved_epoch  # noqa: E402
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


def parse_overrides(pairs: list[str]) -> dict:
    """``["schedule=\"cosine\"", "epochs=128"]`` -> ``{"schedule": "cosine", "epochs": 128}`` (a bare word
    that is not JSON is taken as a string)."""
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise SystemExit(f"--set {pair!r}: expected KEY=VALUE")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def plot_curves(record: Path, runs: dict[str, Path], png: Path) -> dict:
    """Validation minFDE and learning rate per epoch: the recorded row against its retrainings
    (``runs``: label -> run directory)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = {"recorded row (training seed as the experiment's)": json.loads(record.read_text())["history"]["history"]}
    curves.update({f"retrained ({label})": json.loads((run / "history.json").read_text())["history"]
                   for label, run in runs.items()})
    fig, ax = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    out = {}
    for name, hist in curves.items():
        ep = [r["epoch"] + 1 for r in hist]
        ax[0].plot(ep, [r["val_minFDE"] for r in hist], label=name, lw=1)
        ax[1].plot(ep, [r["lr"] for r in hist], label=name, lw=1)
        best = min(range(len(hist)), key=lambda i: hist[i]["val_minFDE"])
        out[name] = {"epochs": len(hist), "best_val_minFDE": hist[best]["val_minFDE"], "best_epoch": best,
                     "first_halving_epoch": lr_halved_epoch(hist)}  # as the report counts it
    ax[0].set_ylabel("validation minFDE (m)")
    ax[0].set_ylim(top=4.0)
    ax[0].legend(fontsize=7)
    ax[1].set_yscale("log")
    ax[1].set_ylabel("learning rate")
    ax[1].set_xlabel("epoch")
    fig.tight_layout()
    fig.savefig(png, dpi=80)
    plt.close(fig)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True, help="the protocol-v2 run's --out")
    ap.add_argument("--seed", type=int, default=0, help="the experiment seed whose row is retrained")
    ap.add_argument("--row", required=True, help="e.g. random+50 (a row continued from the Base)")
    ap.add_argument("--train-seed", type=int, required=True, help="the training seed (the row's own: --seed)")
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--epochs", type=int, help="stop after this many (a check of the harness: --train-seed equal "
                                               "to --seed must repeat the row's recorded curve)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override the run's experiment configuration (JSON values), e.g. schedule='\"cosine\"' "
                         "epochs=128: a candidate schedule under the same data; the run directory names them")
    ap.add_argument("--plot", type=Path, help="do not train: plot the retraining so far against --record")
    ap.add_argument("--record", type=Path, help="the row's record (seed-N.partial/ROW.json) for --plot")
    ap.add_argument("--also", nargs="*", default=[], metavar="DIR",
                    help="with --plot: further run directories under --work to draw beside this one")
    args = ap.parse_args()
    overrides = parse_overrides(args.set)
    run = args.work / (f"seed-{args.seed}-{args.row}-train-seed-{args.train_seed}"
                       + "".join(f"-{k}-{v}" for k, v in sorted(overrides.items())))
    if args.plot:
        if args.record is None:
            raise SystemExit("--plot needs --record (the row's seed-N.partial/ROW.json)")
        runs = {run.name.removeprefix(f"seed-{args.seed}-{args.row}-"): run}
        runs.update({d.removeprefix(f"seed-{args.seed}-{args.row}-"): args.work / d for d in args.also})
        print(json.dumps(plot_curves(args.record, runs, args.plot), indent=1))
        return
    cfg = ExperimentConfig.from_dict(json.loads((args.out / "config.json").read_text()))
    splits = json.loads((args.out / "splits.json").read_text())
    ids = row_train_ids(args.out, args.seed, args.row)
    fcfg = cfg.feature_config()
    pool = {it.scenario_id: it for it in load_scene_features([Path(p) for p in cfg.data], fcfg, set(ids))}
    val = sorted(load_scene_features([Path(p) for p in splits["val_paths"]], fcfg, set(splits["val"])),
                 key=lambda it: it.scenario_id)
    base = args.out / f"seed-{args.seed}" / "models" / "base" / "model.pt"
    if overrides:
        cfg = ExperimentConfig.from_dict({**cfg.to_dict(), **overrides})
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
