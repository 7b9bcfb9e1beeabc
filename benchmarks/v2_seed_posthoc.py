"""Post-hoc checks on one finished seed of a protocol-v2 run, from what is still on disk (its record,
its scoring run and its trained models), written as JSON so the figures quoted in the results page
have data behind them:

- the seed's investigation recomputed with today's code (``investigate``: among others the
  new-location detection of the shift scenario, which postdates the pedestrian records);
- the new-location detection again under a per-scenario mean (the protocol selects by max);
- every row's fitted mode temperature beside its recorded test wADE (and their Spearman), and each
  given row's test wADE / wFDE / ECE with its fitted temperature and with T = 1 (the temperature
  changes the probabilities only, so minADE / minFDE must not move).

    .venv/bin/python benchmarks/v2_seed_posthoc.py --out /work/v2/pedestrian-shift-r2 --seed 4 \
        --rows base random+25 full-scratch > posthoc-seed4.json
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from pathlib import Path

import torch
from scipy import stats

from curator.evaluate import evaluate
from curator.experiment.config import ExperimentConfig
from curator.experiment.investigation import _score_table, investigate, new_location_detection
from curator.steps import git_commit
from model.checkpoint import load_model, set_mode_temperature
from storage.scores import ScoreStore
from storage.uri import json_safe

FIGURES = ("minADE", "minFDE", "wADE", "wFDE", "ECE")


def temperature_check(model: Path, test: Path, work: Path) -> dict:
    """``model`` on ``test`` with its fitted mode temperature and with T = 1."""
    fitted = load_model(model).model_config.mode_temperature
    plain = work / f"{model.parent.name}-t1.pt"
    shutil.copyfile(model, plain)
    set_mode_temperature(plain, 1.0, "post-hoc check: T = 1")
    rep = evaluate(test, [model, plain], None, None, work / f"eval-{model.parent.name}", plots=False,
                   progress=False, seed=0)
    rows = rep["rows"]
    return {"fitted_T": fitted, "fitted": {k: rows[0].get(k) for k in FIGURES},
            "T1": {k: rows[1].get(k) for k in FIGURES}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True, help="the experiment's --out directory")
    ap.add_argument("--seed", type=int, required=True)
    ap.add_argument("--rows", nargs="*", default=[], help="rows whose mode temperature is checked")
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = ExperimentConfig.from_dict(json.loads((args.out / "config.json").read_text()))
    sp = json.loads((args.out / "splits.json").read_text())
    rec = json.loads((args.out / f"seed-{args.seed}" / "record.json").read_text())
    out = {"run": str(args.out), "seed": args.seed, "commit": git_commit(),
           "investigation": investigate(cfg, args.out / "scores", sp, rec)}
    with ScoreStore(args.out / "scores") as store:
        snap, t = _score_table(store, rec["run_id"])
        out["new_location_mean"] = new_location_detection(store, snap, t, sp.get("locations", {}), rec["seed_ids"],
                                                          "mean")
    models = args.out / f"seed-{args.seed}" / "models"
    temps = {row: load_model(models / row / "model.pt").model_config.mode_temperature
             for row in rec["metrics"] if (models / row / "model.pt").exists()}
    rows = [r for r in temps if temps[r] is not None]
    out["fitted_T"] = {r: {"T": temps[r], "test_wADE": rec["metrics"][r]["wADE"]} for r in rows}
    out["spearman_T_wADE"] = float(stats.spearmanr([temps[r] for r in rows],
                                                   [rec["metrics"][r]["wADE"] for r in rows]).statistic)
    with tempfile.TemporaryDirectory() as tmp:
        test = Path(sp["test_paths"][0])
        out["mode_temperature"] = {
            row: temperature_check(models / row / "model.pt", test, Path(tmp))
            for row in args.rows}
    print(json.dumps(json_safe(out), indent=1))


if __name__ == "__main__":
    main()
