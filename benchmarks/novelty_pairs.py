"""Six fixed novelty estimators over several validation pairs of sources (docs/results/novelty-ablation.md,
"Four driving pairs"): which one tells a new source from known data best on average, on shifts of
more than one kind.

Each pair is a model, its training corpus (the estimators are fitted on its agents' latent features),
a known corpus and a new one. ``--motion-pairs WORK`` generates the three motion-kind new corpora
of the driving generator (tracker noise, slow traffic, rare behaviours) and pairs each with
``reference:driving`` and its ``syn-train`` / ``syn-val`` corpora under ``--driving-data``. AUROC over
all agents (``auroc``, what the rule reads) and over the focal agents only (``auroc_focal``: the
rare-behaviours shift changes only the focal agent):

    .venv/bin/python benchmarks/novelty_pairs.py --motion-pairs /work/ref/novelty-pairs \
        --driving-data /work/ref/refit-driving/data \
        --pair layout /work/v2/driving-shift-c8/seed-0/models/base/model.pt \
              /work/ref/novelty-drv/train /work/ref/novelty-drv/known /work/ref/novelty-drv/new \
        --json benchmarks/results/novelty_pairs_driving.json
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
from model.novelty import fit_density, fit_novelty, latent_of_scenes  # noqa: E402
from model.signal_quality import auroc  # noqa: E402
from storage.shards import iter_corpus  # noqa: E402

# one generator setting each, on top of the driving recipe's corpus config (curator.reference.DRIVING_CORPUS)
MOTION_SHIFTS = {
    "tracker": {"pos_noise_std": 0.3, "heading_noise_std": 0.06, "velocity_noise_std": 0.3},
    "slow traffic": {"speed_limit": (6.0, 9.0)},
    "rare behaviours": {"behaviour_rates": {"lane_keeping": 0.0}},
}
MOTION_SEEDS = {"tracker": 21, "slow traffic": 22, "rare behaviours": 23}
MOTION_SCENES = 200


def motion_corpora(work: Path) -> dict[str, Path]:
    """The three motion-kind corpora (seeded; generated once)."""
    from curator.corpus import generate_corpus
    from curator.reference import DRIVING_CORPUS
    from storage.synthetic import SyntheticConfig
    from storage.synthetic.config import DEFAULT_BEHAVIOUR_RATES

    out = {}
    for name, change in MOTION_SHIFTS.items():
        if "behaviour_rates" in change:  # the other behaviours keep their relative rates
            change = {"behaviour_rates": {**DEFAULT_BEHAVIOUR_RATES, **change["behaviour_rates"]}}
        path = work / name.replace(" ", "-")
        if not (path / "manifest.json").exists():
            cfg = SyntheticConfig(**{**DRIVING_CORPUS["synthetic"], **change})
            generate_corpus(path, scenarios=MOTION_SCENES, shards=1, seed=MOTION_SEEDS[name], config=cfg, force=True,
                            workers=1)
        out[name] = path
    return out


def latent(lm, corpus: Path) -> tuple[np.ndarray, np.ndarray]:
    """Pooled latent features of the agents present at the last observed step, and which are focal."""
    items = [build_features(s, lm.feature_config) for s in iter_corpus(corpus)]
    focal = np.concatenate([np.asarray(it.focal)[np.asarray(it.obs_valid)[:, -1]] for it in items])
    return latent_of_scenes(lm.model, items), focal


def candidates(train: np.ndarray, d: int):
    """(name, scorer) of the six fixed estimators, fitted on ``train`` ``[N, 3d]``."""
    local, glob = slice(0, d), slice(d, 3 * d)
    parts = {"local": (local, fit_density(train[:, local], components=32, dims=32)),
             "global": (glob, fit_density(train[:, glob], components=32, dims=64))}
    trained = {k: dens.novelty(train[:, sl]) for k, (sl, dens) in parts.items()}  # the training agents' own
    stats = {k: (sl, dens, trained[k].mean(), trained[k].std()) for k, (sl, dens) in parts.items()}
    knn = fit_novelty(train, "knn-l2-global")
    default = fit_density(train)
    yield "default (all parts)", default.novelty
    yield "local mixture", lambda q: parts["local"][1].novelty(q[:, local])
    yield "global mixture", lambda q: parts["global"][1].novelty(q[:, glob])
    yield "k-NN unit global", knn.novelty
    yield "per-part sum", lambda q: sum(dens.novelty(q[:, sl]) for sl, dens in parts.values())
    yield "per-part max", lambda q: np.max([(dens.novelty(q[:, sl]) - m) / s for sl, dens, m, s in stats.values()],
                                           axis=0)


def evaluate_pair(name: str, model: Path, train: Path, known: Path, new: Path) -> dict:
    lm = load_model(model)
    (tr, _), (kn, kf), (nw, nf) = latent(lm, train), latent(lm, known), latent(lm, new)
    q = np.concatenate([kn, nw])
    table, focal = {}, {}
    for cname, score in candidates(tr, lm.model_config.embed_dim):
        s = score(q)
        table[cname] = auroc(s[:len(kn)], s[len(kn):])
        # the focal agents only: a shift of the focal behaviour leaves the context agents as they were
        focal[cname] = auroc(s[:len(kn)][kf], s[len(kn):][nf])
    return {"pair": name, "model": str(model), "train_agents": len(tr), "known_agents": len(kn),
            "new_agents": len(nw), "auroc": table, "focal_known": int(kf.sum()), "focal_new": int(nf.sum()),
            "auroc_focal": focal}


def summary(pairs: list[dict]) -> dict:
    names = list(pairs[0]["auroc"])
    mean = {c: float(np.mean([p["auroc"][c] for p in pairs])) for c in names}
    return {"mean_auroc": mean, "best": max(mean, key=mean.get)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pair", nargs=5, action="append", default=[], metavar=("NAME", "MODEL", "TRAIN", "KNOWN", "NEW"))
    ap.add_argument("--motion-pairs", type=Path, help="generate the motion-kind corpora here and add their pairs")
    ap.add_argument("--driving-data", type=Path, help="the driving recipe's data (syn-train, syn-val)")
    ap.add_argument("--model", default="reference:driving", help="the motion pairs' model")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(1)
    pairs = [(n, Path(m), Path(t), Path(k), Path(w)) for n, m, t, k, w in args.pair]
    if args.motion_pairs:
        if args.driving_data is None:
            raise SystemExit("--motion-pairs needs --driving-data (the folder holding syn-train and syn-val)")
        from model.checkpoint import resolve_checkpoint

        model = Path(resolve_checkpoint(args.model))
        for name, path in motion_corpora(args.motion_pairs).items():
            pairs.append((name, model, args.driving_data / "syn-train", args.driving_data / "syn-val", path))
    rows = [evaluate_pair(*p) for p in pairs]
    res = {"pairs": rows, **summary(rows)}
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
