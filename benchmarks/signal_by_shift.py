"""Which signal flags which shift: AUROC of new vs known data for U (``u_top``, the paper's
``u_agent``), ``novelty`` and the error itself (``minADE``), over all agents, over the focal agents
only, and over scenes (each scene's max over its scored agents: what curator ranks scenes by).

A shift of the focal behaviour leaves a scene's context agents as they were, so its agent-level
AUROC is diluted towards 0.5; the focal and scene levels are the ones to read for it.

    .venv/bin/python benchmarks/signal_by_shift.py --model reference:driving \
        --known /work/ref/refit-driving/data/syn-val \
        --new tracker=/work/ref/novelty-pairs/tracker --new rare=/work/ref/novelty-pairs/rare-behaviours \
        --json benchmarks/results/signal_by_shift_driving.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import pyarrow as pa
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from curator.predict import predict_tables  # noqa: E402
from model.checkpoint import load_model, resolve_checkpoint  # noqa: E402
from model.signal_quality import auroc  # noqa: E402
from storage.shards import iter_corpus  # noqa: E402

SIGNALS = ("u_top", "u_agent", "novelty", "minADE")


def agent_rows(lm, corpus: Path):
    cols = ["scenario_id", "scored", "focal", *SIGNALS]
    table = pa.concat_tables(predict_tables(lm, iter_corpus(corpus), include_modes=False))
    return table.select(cols).to_pandas()


def levels(known, new, signal: str) -> dict[str, float]:
    def scenes(df):
        return df[df.scored].groupby("scenario_id")[signal].max().to_numpy()

    return {"all agents": auroc(known[signal].to_numpy(), new[signal].to_numpy()),
            "focal agents": auroc(known[known.focal][signal].to_numpy(), new[new.focal][signal].to_numpy()),
            "scenes (max over scored)": auroc(scenes(known), scenes(new))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--known", type=Path, required=True)
    ap.add_argument("--new", action="append", required=True, metavar="NAME=CORPUS")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(1)
    lm = load_model(resolve_checkpoint(args.model))
    if lm.novelty is None:
        raise SystemExit(f"{args.model}: no novelty estimator in the checkpoint")
    known = agent_rows(lm, args.known)
    res = {"model": args.model, "known": str(args.known), "shifts": {}}
    for spec in args.new:
        name, _, path = spec.partition("=")
        new = agent_rows(lm, Path(path))
        res["shifts"][name] = {"corpus": path, "agents": [len(known), len(new)],
                               "focal": [int(known.focal.sum()), int(new.focal.sum())],
                               "auroc": {s: levels(known, new, s) for s in SIGNALS}}
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
