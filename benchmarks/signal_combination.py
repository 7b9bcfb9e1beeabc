"""Does ranking by U and novelty together tell a new source better than either alone? Decided on a
validation pair of sources (as ``novelty_ablation.py``), so that the reported new-source AUROC (a
third source) is not a selection on test data; prints JSON.

    .venv/bin/python benchmarks/signal_combination.py --model runs/train-ablation/base \
        --train DATA/zara1-train --known DATA/zara1-val --new DATA/stanford

The run's ``model.pt`` is copied, its mode temperature fitted on ``--known`` and its density on
``--train`` (what training does today), then every present agent of both sets is scored; the
combination is the mean of the two signals' percentile ranks in the pooled set, the rule of the
``uncertainty-novelty`` strategy (``curator/select.py``).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
from scipy.stats import rankdata

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from curator.signal_report import _signal_columns  # noqa: E402
from curator.train import calibrate_modes_into, fit_novelty_into, load_scene_features  # noqa: E402
from model.checkpoint import load_model  # noqa: E402
from model.signal_quality import auroc  # noqa: E402
from storage.shards import iter_corpus  # noqa: E402

U_SIGNALS = ("u_agent", "u_top", "u_agent_prob")


def scenes(corpus: Path, cap: int | None, seed: int = 0) -> list:
    s = list(iter_corpus(corpus))
    if cap and len(s) > cap:
        s = [s[i] for i in sorted(np.random.default_rng(seed).choice(len(s), cap, replace=False))]
    return s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", type=Path, required=True, help="a training run directory (with model.pt)")
    ap.add_argument("--train", type=Path, required=True)
    ap.add_argument("--known", type=Path, required=True)
    ap.add_argument("--new", type=Path, required=True)
    ap.add_argument("--max-scenes", type=int, default=600, help="cap on the new set's scenes (seeded sample)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        mp = Path(tmp) / "model.pt"
        shutil.copyfile(args.model / "model.pt", mp)
        lm = load_model(mp)
        if lm.head == "evidential":
            calibrate_modes_into(mp, load_scene_features([args.known], lm.feature_config))
        fit_novelty_into(mp, load_scene_features([args.train], lm.feature_config), seed=0)
        lm = load_model(mp)
        a = _signal_columns(lm, scenes(args.known, None), 32)
        b = _signal_columns(lm, scenes(args.new, args.max_scenes), 32)
    n = len(a["novelty"])
    res: dict = {"model": str(args.model), "agents_known": n, "agents_new": len(b["novelty"]), "auroc": {}}
    for s in (*U_SIGNALS, "novelty"):
        if s in a:
            res["auroc"][s] = round(auroc(a[s], b[s]), 3)
    for u in U_SIGNALS:
        if u in a:
            r = (rankdata(np.concatenate([a[u], b[u]])) + rankdata(np.concatenate([a["novelty"], b["novelty"]]))) / 2
            res["auroc"][f"{u} + novelty"] = round(auroc(r[:n], r[n:]), 3)
    print(json.dumps(res))


if __name__ == "__main__":
    main()
