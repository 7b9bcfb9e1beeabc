"""Which protocol-v2 trainings crossed the driving model's "knee", from the committed seed records.

Every driving training's validation minFDE falls to a plateau near 4.5 m and then, within a few
epochs, to ~3 m (the knee). A training that early stopping ends before the knee is a model of
another regime. Prints, per training: seed, row, training scenes, epochs, best validation minFDE and
the first epoch below ``--knee`` m (null when none), then the share that never got there by
training-set size and by strategy, as JSON.

    python benchmarks/driving_knee.py --records docs/results/importance-sampling-v2/driving-shift-plateau2
"""
from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path


def _curve(history) -> list[float]:
    rows = history["history"] if isinstance(history, dict) else history
    return [r["val_minFDE"] for r in rows]


def trainings(records: Path):
    """(seed, row, curve) of every training in the finished seed records and the partial seeds."""
    for path in sorted(records.glob("seed-*.json")):
        rec = json.loads(path.read_text())
        for row, hist in rec["histories"].items():
            yield rec["seed"], row, _curve(hist)
    for part in sorted(records.glob("seed-*.partial")):
        seed = int(part.name.split("-")[1].split(".")[0])
        for path in sorted(part.glob("*.json")):
            yield seed, path.stem, _curve(json.loads(path.read_text())["history"])


def budget_of(row: str) -> str:
    return row.split("+")[1] if "+" in row else row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--records", type=Path, required=True)
    ap.add_argument("--knee", type=float, default=4.0, help="validation minFDE (m) that counts as past the knee")
    args = ap.parse_args()
    rows, by_budget, by_strategy = [], defaultdict(lambda: [0, 0]), defaultdict(lambda: [0, 0])
    for seed, row, curve in trainings(args.records):
        knee = next((i for i, v in enumerate(curve) if v < args.knee), None)
        rows.append({"seed": seed, "row": row, "epochs": len(curve), "best_val_minFDE": round(min(curve), 3),
                     "knee_epoch": knee})
        for table, key in ((by_budget, budget_of(row)), (by_strategy, row.split("+")[0] if "+" in row else None)):
            if key is not None:
                table[key][0] += knee is None
                table[key][1] += 1
    share = lambda t: {k: {"before_knee": a, "trainings": n} for k, (a, n) in sorted(t.items())}
    print(json.dumps({"knee_m": args.knee, "by_budget": share(by_budget), "by_strategy": share(by_strategy),
                      "trainings": rows}, indent=1))


if __name__ == "__main__":
    main()
