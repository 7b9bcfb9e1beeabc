"""Which novelty estimator tells a new source from known data — chosen on a validation pair of
sources, so that the reported new-source AUROC (a third source) is not a selection on test data.

For one model: pooled latent features (``model.novelty.latent_of_scenes``) of the training agents,
of an in-distribution set and of a new-source set; for each feature subset x estimator (class-free
Gaussian mixtures of several sizes / PCA widths as in ``model.novelty.fit_density``, and k-NN
distance in the same standardised PCA space, and k-NN distance on L2-normalised features), the AUROC
of "new source vs in-distribution".

    .venv/bin/python benchmarks/novelty_ablation.py --model runs/train-ablation/base/model.pt \
        --train /work/ref/pedestrian/data/zara1-train --known /work/ref/pedestrian/data/zara1-val \
        --new /work/ref/pedestrian/data/stanford --md docs/results/novelty-ablation.md
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from model.checkpoint import load_model  # noqa: E402
from model.features import build_features  # noqa: E402
from model.novelty import fit_density, kth_neighbour_distance, latent_of_scenes, unit_rows  # noqa: E402
from model.signal_quality import auroc  # noqa: E402
from storage.shards import iter_corpus  # noqa: E402


def features(lm, corpus: Path, max_scenes: int | None, seed: int = 0) -> np.ndarray:
    scen = list(iter_corpus(corpus))
    if max_scenes and len(scen) > max_scenes:
        idx = np.random.default_rng(seed).choice(len(scen), max_scenes, replace=False)
        scen = [scen[i] for i in sorted(idx)]
    return latent_of_scenes(lm.model, [build_features(s, lm.feature_config) for s in scen])


def knn_scores(train: np.ndarray, query: np.ndarray, k: int, dims: int) -> np.ndarray:
    """Distance to the k-th nearest training agent in the standardised top-``dims`` PCA space."""
    from sklearn.decomposition import PCA
    from sklearn.neighbors import NearestNeighbors

    c, s = train.mean(0), np.where(train.std(0) > 1e-8, train.std(0), 1.0)
    pca = PCA(n_components=min(dims, train.shape[1]), random_state=0).fit((train - c) / s)
    nn = NearestNeighbors(n_neighbors=k).fit(pca.transform((train - c) / s))
    return nn.kneighbors(pca.transform((query - c) / s))[0][:, -1]


def knn_normalised_scores(train: np.ndarray, query: np.ndarray, k: int, part: int | None) -> np.ndarray:
    """Distance to the k-th nearest training agent after L2-normalising the features (Sun et al.,
    ICML 2022, "Out-of-distribution detection with deep nearest neighbors"): the model's
    ``knn-l2-global`` estimator is this on the global parts with k = 1."""
    return kth_neighbour_distance(unit_rows(train, part), unit_rows(query, part), k)


def estimators(train: np.ndarray, components=(1, 4, 8, 16), dims_grid=(8, 16, 32), knn=True,
               normalised_knn: tuple[int, ...] = (), part: int | None = None):
    for comps in components:
        for dims in dims_grid:
            yield f"gmm C={comps} d={dims}", (lambda q, c=comps, d=dims, t=train:
                                              fit_density(t, components=c, dims=d).novelty(q))
    for k in ((1, 10) if knn else ()):
        for dims in (16, 32):
            yield f"knn k={k} d={dims}", (lambda q, k=k, d=dims, t=train: knn_scores(t, q, k, d))
    for k in normalised_knn:
        yield f"knn-l2 k={k}", (lambda q, k=k, t=train: knn_normalised_scores(t, q, k, None))
        if part and train.shape[1] > part:
            yield f"knn-l2 per part k={k}", (lambda q, k=k, t=train: knn_normalised_scores(t, q, k, part))


def run(args) -> dict:
    torch.set_num_threads(1)
    lm = load_model(args.model)
    D = lm.model_config.embed_dim
    if args.cache and args.cache.exists():  # the latent features of an earlier run of the same sets
        with np.load(args.cache) as z:
            tr, kn, nw = z["train"], z["known"], z["new"]
    else:
        tr = features(lm, args.train, args.max_scenes)
        kn = features(lm, args.known, None)
        nw = features(lm, args.new, None)
        if args.cache:
            np.savez(args.cache, train=tr, known=kn, new=nw)
    subsets = {"all (local, mean global, p-weighted global)": slice(None), "local only": slice(0, D),
               "global only": slice(D, 3 * D)}
    table = {}
    for sname, sl in subsets.items():
        if args.features and not sname.startswith(args.features):
            continue
        gmm_components = () if args.no_gmm else args.components
        knn = not (args.no_knn or args.no_gmm)
        for ename, score in estimators(tr[:, sl], gmm_components, args.dims, knn, tuple(args.knn_l2), D):
            s = score(np.concatenate([kn[:, sl], nw[:, sl]]))
            table[f"{sname} | {ename}"] = auroc(s[:len(kn)], s[len(kn):])
    return {"model": str(args.model), "train_agents": len(tr), "known": str(args.known), "known_agents": len(kn),
            "new": str(args.new), "new_agents": len(nw), "auroc": table}


def markdown(res: dict) -> str:
    rows = sorted(res["auroc"].items(), key=lambda kv: -kv[1])
    lines = ["# Novelty estimator ablation (validation pair of sources)", "",
             f"model `{res['model']}`; density fitted on {res['train_agents']} training agents; "
             f"AUROC of `{Path(res['new']).name}` ({res['new_agents']} agents) vs `{Path(res['known']).name}` "
             f"({res['known_agents']} agents). `benchmarks/novelty_ablation.py`.", "",
             "| features | estimator | AUROC |", "|---|---|---:|"]
    lines += [f"| {k.split(' | ')[0]} | {k.split(' | ')[1]} | {v:.3f} |" for k, v in rows]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", type=Path, required=True)
    ap.add_argument("--train", type=Path, required=True)
    ap.add_argument("--known", type=Path, required=True)
    ap.add_argument("--new", type=Path, required=True)
    ap.add_argument("--max-scenes", type=int, default=3000)
    ap.add_argument("--components", type=int, nargs="+", default=[1, 4, 8, 16])
    ap.add_argument("--dims", type=int, nargs="+", default=[8, 16, 32])
    ap.add_argument("--no-knn", action="store_true")
    ap.add_argument("--no-gmm", action="store_true", help="only the L2-normalised k-NN estimators")
    ap.add_argument("--knn-l2", type=int, nargs="*", default=[1, 10, 50],
                    help="k of the k-NN distance on L2-normalised features (Sun et al. 2022)")
    ap.add_argument("--cache", type=Path, help="an .npz to keep / reuse the latent features in")
    ap.add_argument("--features", choices=["all", "local", "global"], help="one feature subset only")
    ap.add_argument("--md", type=Path)
    args = ap.parse_args()
    res = run(args)
    if args.md:
        args.md.write_text(markdown(res))
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
