"""Does averaging several seeds' own per-agent signals rank errors better than one seed's? Prints JSON.

    .venv/bin/python benchmarks/seed_average_signals.py --runs RUN0 RUN1 ... --data val=DIR test=DIR \
        [--out result.json]

For every labelled set and every signal (``u_top``, ``u_agent_prob``, ``u_agent``): Spearman of each
seed's signal with its own minADE, then of the seeds' mean rank with each seed's error, with the last
run's error (the shipped model, by convention) and with the mean error over seeds; and how far the
seeds agree on which agents are hard (pairwise Spearman of their minADE), the ceiling a signal
from one model's inputs could approach.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from scipy.stats import rankdata, spearmanr

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from curator.evaluation.features import feature_set  # noqa: E402
from curator.evaluation.inference import run_single  # noqa: E402
from curator.evaluation.inputs import read_corpus  # noqa: E402
from model.checkpoint import load_model  # noqa: E402
from model.metrics import agent_metrics  # noqa: E402
from model.signal_quality import gap_closure  # noqa: E402

SIGNALS = ("u_top", "u_agent_prob", "u_agent")


def _rho(a, b) -> float:
    return float(spearmanr(a, b)[0])


def signals_and_errors(runs: list[Path], data: Path) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """``{signal: [seeds, agents]}`` and minADE ``[seeds, agents]`` on the evaluable agents of ``data``."""
    scenarios = read_corpus(data, "evaluation")
    sig = {s: [] for s in SIGNALS}
    err, fs = [], None
    for run in runs:
        lm = load_model(run)
        fs = fs or feature_set(scenarios, lm.feature_config, 32)
        base = run_single(lm, fs)
        err.append(np.asarray(agent_metrics(base["loc"], fs.y, fs.y_valid, base["pi"])["minADE"], float))
        for s, v in (("u_top", base["parts"]["u_top"]), ("u_agent_prob", base["u_prob"]), ("u_agent", base["u"])):
            sig[s].append(np.asarray(v, float))
    return {s: np.array(v) for s, v in sig.items()}, np.array(err)


def compare(sig: dict[str, np.ndarray], err: np.ndarray) -> dict:
    n = len(err)
    out = {}
    for name, S in sig.items():
        mean_rank = np.mean([rankdata(s) for s in S], axis=0)
        own = [_rho(S[i], err[i]) for i in range(n)]
        out[name] = {"own_seed": own, "own_seed_mean": float(np.mean(own)),
                     "mean_rank_vs_each_seed_mean": float(np.mean([_rho(mean_rank, err[i]) for i in range(n)])),
                     "mean_rank_vs_last_run": _rho(mean_rank, err[-1]),
                     "mean_rank_gap_closure_last_run": float(gap_closure(mean_rank, err[-1])),
                     "mean_rank_vs_mean_error": _rho(mean_rank, err.mean(0))}
    out["error_agreement_pairwise"] = float(np.mean([_rho(err[i], err[j]) for i in range(n) for j in range(i + 1, n)]))
    out["other_seeds_mean_error_vs_last_run"] = _rho(err[:-1].mean(0), err[-1])
    out["agents"] = int(err.shape[1])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", nargs="+", type=Path, required=True, help="checkpoints or run dirs, shipped one last")
    ap.add_argument("--data", nargs="+", required=True, help="NAME=CORPUS_DIR (labelled)")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    result = {"runs": [str(r) for r in args.runs]}
    for spec in args.data:
        name, path = spec.split("=", 1)
        result[name] = compare(*signals_and_errors(args.runs, Path(path)))
    text = json.dumps(result, indent=1)
    if args.out:
        args.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
