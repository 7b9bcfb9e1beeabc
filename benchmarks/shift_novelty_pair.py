"""A validation pair of sources for the novelty estimator, taken from a protocol-v2 *shift* run.

A shift run's Base model was trained on the seed split, drawn from some locations only (driving:
the ``straight`` and ``three_way`` map layouts). The pool's other scenes at those locations are
then *known* data the model never trained on, and the pool's scenes at the other locations
(``four_way``, ``curve``) a *new* kind it never saw: the same question the reported new-source
AUROC asks (the real Argoverse 2 scene for driving), on data that is not that test.

Writes three corpora under ``--out`` (``train``: the seed split; ``known``; ``new``) for
``benchmarks/novelty_ablation.py --model RUN/seed-N/models/base/model.pt``:

    .venv/bin/python benchmarks/shift_novelty_pair.py --run /work/v2/driving-shift-c8 --seed 0 \
        --out /work/ref/novelty-drv
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from curator.experiment.splits import write_subset_corpus  # noqa: E402


def pair_ids(split: dict, seed_split: list[str], seed_locations: list[str]) -> dict[str, list[str]]:
    """``train`` (the seed split), ``known`` (the rest of the pool at the seed locations) and
    ``new`` (the pool at every other location)."""
    chosen = set(seed_split)
    at_seed = set(seed_locations)
    pool = split["pool"]
    return {"train": sorted(chosen),
            "known": sorted(i for i in pool if i not in chosen and split["locations"][i] in at_seed),
            "new": sorted(i for i in pool if split["locations"][i] not in at_seed)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, required=True, help="a protocol-v2 shift run's --out")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    cfg = json.loads((args.run / "config.json").read_text())
    if cfg.get("scenario") != "shift":
        raise SystemExit(f"{args.run / 'config.json'}: scenario is {cfg.get('scenario')!r}, not 'shift'")
    split = json.loads((args.run / "splits.json").read_text())
    seed_split = json.loads((args.run / f"seed-{args.seed}" / "split.json").read_text())["seed_split"]
    ids = pair_ids(split, seed_split, cfg["seed_locations"])
    args.out.mkdir(parents=True, exist_ok=True)
    res = {name: write_subset_corpus(cfg["data"], set(v), args.out / name, f"shift-pair/{name}", 1000)
           for name, v in ids.items()}
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
