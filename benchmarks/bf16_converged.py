"""Did a bf16 training converge like its float32 twin, and what did it cost? Reads two trainings'
``history.json`` (the same recipe, seed and data; one under ``train --mixed-precision``), prints
JSON and draws both validation curves.

    .venv/bin/python benchmarks/bf16_converged.py \
        --fp32 RUN/seed-0/models/full-scratch/history.json --bf16 ABL/bf16/history.json \
        --step-speedup 1.39 --png docs/results/bf16-converged.png

``--step-speedup`` is bf16's measured step-time ratio (docs/results/training-speed.md); the
epochs' own ``seconds`` are not compared, since the two ran at different loads on a shared box.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from curator.experiment.report import plot_validation_curves
from curator.experiment.results import lr_halved_epoch


def first_below(rows: list[dict], level: float) -> int | None:
    return next((r["epoch"] for r in rows if r.get("val_minFDE", float("inf")) < level), None)


def summary(history: dict) -> dict:
    rows = history["history"]
    return {"epochs": len(rows), "kept_epoch": history["best"]["epoch"],
            "kept_val_minFDE": round(history["best"]["val_minFDE"], 4), "stopped_by": history.get("stopped_by"),
            "first_epoch_below_3.5m": first_below(rows, 3.5), "first_epoch_below_2.0m": first_below(rows, 2.0),
            "first_lr_halving": lr_halved_epoch(rows)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fp32", type=Path, required=True)
    ap.add_argument("--bf16", type=Path, required=True)
    ap.add_argument("--step-speedup", type=float, required=True)
    ap.add_argument("--png", type=Path)
    args = ap.parse_args()
    hist = {k: json.loads(p.read_text()) for k, p in (("fp32", args.fp32), ("bf16", args.bf16))}
    out = {k: summary(h) for k, h in hist.items()}
    epochs_ratio = out["bf16"]["epochs"] / out["fp32"]["epochs"]
    # wall time of the bf16 training over the float32 one at equal load: more epochs, each faster
    out["bf16_over_fp32_epochs"] = round(epochs_ratio, 3)
    out["bf16_over_fp32_time_at_equal_load"] = round(epochs_ratio / args.step_speedup, 3)
    if args.png:
        plot_validation_curves([(f"{k} (seed 0)", k, {"0": h["history"]}) for k, h in hist.items()], args.png,
                               "Full from scratch, driving (1,500 scenes): float32 against bf16")
        out["png"] = str(args.png)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
