"""Training-side ablation of the evidential losses — why U is flat, decided on validation data only.

Trains one model per variant (the pedestrian reference recipe at a smaller width, resumable), then
evaluates each on the validation corpus with ``u_ablation.run`` (Spearman / R-AUC gap closure of
every U aggregation) and adds what the losses act on: the Dirichlet strength S (evidence collapse
when S ~ K), how often the top-probability mode is the best mode, validation minADE / minFDE.

    nice .venv/bin/python benchmarks/train_ablation.py \
        --data /work/ref/pedestrian/data/zara1-train --val /work/ref/pedestrian/data/zara1-val \
        --out runs/train-ablation --jobs 2 --md docs/results/u-ablation-training.md

Running it again skips finished variants and resumes interrupted ones.
"""

from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

# (loss overrides, model overrides, training overrides) per variant; "base" is the reference recipe
VARIANTS: dict[str, tuple[dict, dict, dict]] = {
    "base": ({}, {}, {}),
    "dirichlet-kl-0.1": ({"lambda3": 0.1}, {}, {}),
    "dirichlet-kl-0": ({"lambda3": 0.0}, {}, {}),
    "dirichlet-soft-target": ({"dirichlet_target": "soft"}, {}, {}),
    "evidence-reg-0": ({"lambda1": 0.0}, {}, {}),
    "evidence-reg-0.1": ({"lambda1": 0.1}, {}, {}),
    "nig-kl-0.01": ({"lambda2": 0.01}, {}, {}),
    "absolute-decoding": ({}, {"cumulative": False}, {}),
    "mirror-0.5": ({}, {}, {"mirror": 0.5}),  # each training scene seen as its mirror image half the time
    # the driving recipe's schedule (protocol v2 change 8): do pedestrian trainings also stop too early?
    "patience-8-20": ({}, {}, {"plateau_patience": 8, "patience": 20}),
    # bf16 autocast of the forward (a CPU with native bf16): does a converged training end where float32 does?
    "bf16": ({}, {}, {"mixed_precision": True}),
}
U_TOP = "U_cls x top-mode total mean_t"
U_PAPER = "u_agent (paper: U_cls-weighted mean)"


def run_name(variant: str, seed: int) -> str:
    return variant if seed == 0 else f"{variant}-seed{seed}"


def train_variant(name: str, data: list[Path], val: Path, out: Path, embed_dim: int, max_epochs: int,
                  seed: int = 0, recipe_name: str = "pedestrian") -> Path:
    from curator.reference import RECIPES
    from curator.train import TrainConfig, train
    from model.features import FeatureConfig
    from model.losses import LossConfig

    recipe = RECIPES[recipe_name]
    loss, model, training = VARIANTS[name]
    run_dir = out / run_name(name, seed)
    if (run_dir / "done.json").exists():
        return run_dir
    cfg = TrainConfig(**{**recipe.train, "epochs": max_epochs, "novelty": False, "seed": seed, **training})
    res = train(data, run_dir, head=recipe.head, config=cfg,
                model_overrides={**recipe.model, "embed_dim": embed_dim, **model},
                loss_config=LossConfig(**{**recipe.loss, **loss}), feature_config=FeatureConfig(**recipe.features),
                val=val, resume=(run_dir / "last.pt").exists(), progress=False)
    epochs = res.history[-1]["epoch"] + 1  # history counts from 0
    (run_dir / "done.json").write_text(json.dumps({"epochs": epochs, "best": res.best,
                                                   "stopped_by": "early stopping" if epochs < max_epochs else "cap"}))
    return run_dir


@torch.no_grad()
def mode_statistics(model_path: Path, data: Path) -> dict:
    """Dirichlet strength S and top-mode accuracy (argmax p == best mode) on the evaluated agents."""
    from model.checkpoint import load_model
    from model.features import build_features, collate
    from model.losses import best_mode
    from storage.shards import iter_corpus

    lm = load_model(model_path)
    scen = list(iter_corpus(data))
    S, hit, pmax = [], [], []
    for i in range(0, len(scen), 64):
        b = collate([build_features(s, lm.feature_config) for s in scen[i:i + 64]])
        out = lm.model.eval()(b)
        m = b.scored & b.y_valid.all(-1) & b.obs_valid[:, -1]
        best = best_mode(out.loc[m], b.y[m], b.y_valid[m])
        hit.append((out.pi[m].argmax(-1) == best).numpy())
        pmax.append(out.pi[m].max(-1).values.numpy())
        if out.dirichlet_alpha is not None:
            S.append(out.dirichlet_alpha[m].sum(-1).numpy())
    res = {"K": int(lm.model_config.num_modes), "top_mode_accuracy": float(np.concatenate(hit).mean()),
           "median_max_p": float(np.median(np.concatenate(pmax)))}
    if S:
        res["dirichlet_S_median"] = float(np.median(np.concatenate(S)))
    return res


def evaluate_variant(name: str, run_dir: Path, val: Path, seed: int = 0, checkpoint: str = "model.pt") -> dict:
    """``checkpoint``: model.pt (the kept epoch) or last.pt (the final epoch)."""
    import u_ablation

    from model.checkpoint import read_checkpoint

    hist = json.loads((run_dir / "history.json").read_text())
    rows = hist["history"] if isinstance(hist, dict) else hist
    kept = read_checkpoint(run_dir / checkpoint)["meta"]
    epoch = kept["history"][-1]["epoch"] if checkpoint == "last.pt" else kept["best"]["epoch"]
    best = next(r for r in rows if r["epoch"] == epoch)
    u = u_ablation.run(run_dir / checkpoint, val)
    pick = {k: u["variants"][k] for k in (U_TOP, U_PAPER, "total mean_t top mode", "aleatoric mean_t top mode",
                                          "epistemic mean_t top mode", "total mean_t mean over modes", "1 - max p")}
    return {"variant": name, "seed": seed, "checkpoint": checkpoint, "checkpoint_epoch": epoch,
            **dict(zip(("loss", "model", "train"), VARIANTS[name])),
            **json.loads((run_dir / "done.json").read_text()),
            "val_minADE": best.get("val_minADE"), "val_minFDE": best.get("val_minFDE"),
            "signals": pick, **mode_statistics(run_dir / checkpoint, val),
            "evidence_quantiles_1_50_99": u["evidence_quantiles_1_50_99"]}


def markdown(results: list[dict], args) -> str:
    lines = ["# Training-side ablation of the evidential losses (validation data only)", "",
             f"The {args.recipe} reference recipe at HiVT-{args.embed_dim}, trained on "
             f"`{', '.join(p.name for p in args.data)}`, early-stopped and evaluated on `{args.val.name}`; "
             "`benchmarks/train_ablation.py`.", "",
             "| variant | epochs (stopped by) | checkpoint (epoch) | val minADE / minFDE | u_top Spearman / gap | paper u_agent Spearman / gap "
             "| Dirichlet S median | top-mode accuracy | median max p |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in results:
        t, p = r["signals"][U_TOP], r["signals"][U_PAPER]
        lines.append(f"| {r['variant']} (seed {r['seed']}) | {r['epochs']} ({r['stopped_by']}) "
                     f"| {r['checkpoint']} ({r['checkpoint_epoch']}) | {r['val_minADE']:.3f} / {r['val_minFDE']:.3f} "
                     f"| {t['spearman_minADE']:.3f} / {t['gap_closure']:.3f} | {p['spearman_minADE']:.3f} / {p['gap_closure']:.3f} "
                     f"| {r.get('dirichlet_S_median', float('nan')):.2f} | {r['top_mode_accuracy']:.3f} | {r['median_max_p']:.3f} |")
    return "\n".join(summary(results) + [""] + lines) + "\n"


def summary(results: list[dict]) -> list[str]:
    """Per variant and checkpoint: u_top Spearman over seeds (mean, min, max) and val minFDE."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in results:
        groups.setdefault((r["variant"], r["checkpoint"]), []).append(r)
    lines = ["| variant | checkpoint | seeds | u_top Spearman mean [min, max] | u_top gap mean | val minFDE mean |",
             "|---|---|---:|---:|---:|---:|"]
    for (v, ck), rs in groups.items():
        sp = np.array([r["signals"][U_TOP]["spearman_minADE"] for r in rs])
        gap = np.mean([r["signals"][U_TOP]["gap_closure"] for r in rs])
        fde = np.mean([r["val_minFDE"] for r in rs])
        lines.append(f"| {v} | {ck} | {len(rs)} | {sp.mean():.3f} [{sp.min():.3f}, {sp.max():.3f}] | {gap:.3f} | {fde:.3f} |")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", type=Path, action="append", required=True)
    ap.add_argument("--val", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--variants", nargs="*", default=list(VARIANTS))
    ap.add_argument("--embed-dim", type=int, default=32)
    ap.add_argument("--recipe", default="pedestrian", choices=["pedestrian", "pedestrian-laplace", "driving"],
                    help="the reference recipe the variants change (pedestrian-laplace: HiVT's Laplace head)")
    ap.add_argument("--max-epochs", type=int, default=60)
    ap.add_argument("--seeds", type=int, nargs="*", default=[0])
    ap.add_argument("--checkpoints", nargs="+", default=["model.pt"], choices=["model.pt", "last.pt"])
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--evaluate-only", action="store_true", help="evaluate the finished runs, train nothing")
    ap.add_argument("--md", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(1)
    with ProcessPoolExecutor(args.jobs) as pool:
        runs = [(v, s) for s in args.seeds for v in args.variants
                if not args.evaluate_only or (args.out / run_name(v, s) / "done.json").exists()]
        futs = {(v, s): pool.submit(train_variant, v, args.data, args.val, args.out, args.embed_dim,
                                    args.max_epochs, s, args.recipe) for v, s in runs}
        results = []
        for (v, s), f in futs.items():
            for ck in args.checkpoints:
                r = evaluate_variant(v, f.result(), args.val, s, ck)
                results.append(r)
                print(json.dumps(r), flush=True)
    (args.out / f"results-{'-'.join(map(str, args.seeds))}.json").write_text(json.dumps(results, indent=1))
    if args.md:
        args.md.write_text(markdown(results, args))


if __name__ == "__main__":
    main()
