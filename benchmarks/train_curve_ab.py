"""Does a faster training step still train the same model? Loss curves of this tree and another
over a few hundred steps, against the seed-to-seed noise (issue 18.2); prints JSON.

    .venv/bin/python benchmarks/train_curve_ab.py --before /work/before --steps 300 \
        --png docs/results/train-curve-ab.png

Each tree trains the same seeded model (ETH/UCY-sized, K = 20, evidential, batch 32; or
``--config``) on the same cycle of seeded batches with the tree's own optimiser, in a subprocess
whose ``sys.path`` starts with that tree, once per torch seed (``--seeds``: other dropout
masks, the same initial weights). The trees agree "within noise" when their same-seed curves
(smoothed over ``--window`` steps) are on average no further apart than two seeds of one tree
are; the paired difference of the final-window losses says whether one tree ends lower.
The loss is each tree's default at epoch 0, where the Dirichlet KL is annealed to 0, so a changed
default Dirichlet weight (lambda3 1.0 -> 0.1 in 25cadd2) does not enter the comparison.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parents[1]


def curve(tree: str, config: str, head: str, steps: int, seed: int) -> list[float]:
    """Run inside a subprocess whose ``sys.path`` starts with ``tree``: the loss at every step."""
    import importlib.util

    import torch

    sys.path.insert(0, tree)
    sys.path.insert(1, str(HERE))
    # this tree's setup helpers by path (the other tree may have an older copy); what they import at
    # call time (model, batches, optimiser, float mode) comes from ``tree``
    spec_ = importlib.util.spec_from_file_location("_bench_train_step", HERE / "benchmarks" / "bench_train_step.py")
    bts = importlib.util.module_from_spec(spec_)
    spec_.loader.exec_module(bts)
    model, batches, loss_fn, opt = bts.training_setup(tree, config, head, 1, 8)  # the same initial weights
    torch.manual_seed(seed)  # dropout masks
    losses = [bts.train_step(model, loss_fn, opt, batches[i % len(batches)]) for i in range(steps)]
    bts.check_tree(tree)
    return losses


def run(tree: str, config: str, head: str, steps: int, seed: int) -> list[float]:
    env = dict(os.environ, PYTHONPATH=tree, OMP_NUM_THREADS="1")
    out = subprocess.run([sys.executable, __file__, "--curve", tree, config, head, str(steps), str(seed)],
                         check=True, capture_output=True, text=True, env=env, cwd=tree)
    return json.loads(out.stdout.strip().splitlines()[-1])


def smooth(x: list[float], window: int) -> np.ndarray:
    a = np.asarray(x, np.float64)
    return np.convolve(a, np.ones(window) / window, mode="valid")


def main() -> None:
    if sys.argv[1:2] == ["--curve"]:
        tree, config, head, steps, seed = sys.argv[2:7]
        print(json.dumps(curve(tree, config, head, int(steps), int(seed))))
        return
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--before", required=True, help="the other checkout (e.g. a git worktree of the old main)")
    ap.add_argument("--config", default="eth_b32")
    ap.add_argument("--head", default="evidential")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--window", type=int, default=20)
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--png", type=Path)
    args = ap.parse_args()
    before = str(Path(args.before).resolve())
    seeds = [int(x) for x in args.seeds.split(",")]
    trees = {"after": str(HERE), "before": before}
    curves = {f"{name} seed {sd}": run(tree, args.config, args.head, args.steps, sd)
              for sd in seeds for name, tree in trees.items()}
    s = {k: smooth(v, args.window) for k, v in curves.items()}

    def gap(a: str, b: str) -> float:
        return float(np.abs(s[a] - s[b]).mean())

    tree_gaps = [gap(f"after seed {sd}", f"before seed {sd}") for sd in seeds]
    seed_gaps = [gap(f"{n} seed {a}", f"{n} seed {b}") for n in trees for i, a in enumerate(seeds)
                 for b in seeds[i + 1:]]
    last = slice(-args.window, None)
    final = {k: float(np.mean(v[last])) for k, v in curves.items()}
    diffs = [final[f"after seed {sd}"] - final[f"before seed {sd}"] for sd in seeds]
    out = {"config": args.config, "head": args.head, "steps": args.steps, "window": args.window, "seeds": seeds,
           "before": before, "first_step_loss": {k: round(v[0], 6) for k, v in curves.items()},
           "final_window_mean_loss": {k: round(v, 4) for k, v in final.items()},
           "final_diff_after_minus_before": {"mean": round(float(np.mean(diffs)), 4),
                                             "sd": round(float(np.std(diffs, ddof=1)), 4) if len(diffs) > 1 else None},
           "mean_abs_gap_trees_same_seed": round(float(np.mean(tree_gaps)), 4),
           "mean_abs_gap_seeds_same_tree": round(float(np.mean(seed_gaps)), 4) if seed_gaps else None,
           "within_noise": bool(seed_gaps) and float(np.mean(tree_gaps)) <= float(np.mean(seed_gaps)),
           "curves": {k: [round(x, 5) for x in v] for k, v in curves.items()}}
    if args.png:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 4))
        for k, v in s.items():
            ax.plot(np.arange(len(v)) + args.window, v, label=k, lw=1.0,
                    color="C0" if k.startswith("after") else "C1", alpha=0.8)
        ax.set_xlabel("step")
        ax.set_ylabel(f"training loss ({args.window}-step mean)")
        ax.set_title(f"{args.config} / {args.head}: this tree vs {Path(before).name}")
        ax.legend()
        fig.tight_layout()
        fig.savefig(args.png, dpi=110)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
