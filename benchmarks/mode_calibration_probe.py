"""How the mode probabilities' calibration (ECE of the top mode) depends on the temperature, per model
and labelled set; prints JSON.

    .venv/bin/python benchmarks/mode_calibration_probe.py --models reference:pedestrian \
        reference:pedestrian-laplace --sets DATA/zara1-val DATA/zara1-test

For every model and set: the shipped probabilities' ECE, top-mode accuracy and mean confidence, the
ECE of softmax(mode logits / T) on a grid of T, and the temperatures fitted on the first set (the
validation set) by the best-mode NLL, with the best mode taken as training does (summed L2, what
``model.mode_calibration`` fits) and as the metrics do (final displacement), and by ECE itself.
"Correct" is the metrics' convention (``model.metrics.agent_metrics``: top mode == FDE-best mode).

``cross_fit`` decides between the two rules on the validation set alone: leave one validation
recording out, fit each rule on the others, read the held-out recording's ECE (agent-weighted mean).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from scipy.special import softmax

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from curator.training_data import load_scene_features  # noqa: E402
from model.checkpoint import load_model, resolve_checkpoint  # noqa: E402
from model.device import encode_decode  # noqa: E402
from model.features import collate  # noqa: E402
from model.losses import best_mode  # noqa: E402
from model.metrics import agent_metrics, expected_calibration_error  # noqa: E402
from model.mode_calibration import fit_temperature, top_mode_ece  # noqa: E402

T_GRID = (0.5, 0.75, 1.0, 1.25, 1.5, 2.0, 3.0)


@torch.no_grad()
def mode_outputs(model, items: list, batch_size: int = 64) -> dict[str, np.ndarray]:
    """Mode logits, shipped probabilities and both best-mode conventions of the agents with a full future."""
    cols: dict[str, list] = {"logits": [], "pi": [], "best_fde": [], "best_l2": []}
    for start in range(0, len(items), batch_size):
        b = collate(items[start:start + batch_size])
        out = encode_decode(model, b)[2]
        m = b.scored & b.y_valid.all(-1)
        if not m.any():
            continue
        am = agent_metrics(out.loc[m].numpy(), b.y[m].numpy(), b.y_valid[m].numpy(), out.pi[m].numpy())
        cols["logits"].append(out.mode_logits[m].numpy())
        cols["pi"].append(out.pi[m].numpy())
        cols["best_fde"].append(am["best_mode"])
        cols["best_l2"].append(best_mode(out.loc[m], b.y[m], b.y_valid[m]).numpy())
    return {k: np.concatenate(v) for k, v in cols.items()}


def ece(p: np.ndarray, best: np.ndarray) -> float:
    return round(expected_calibration_error(p.max(1), (p.argmax(1) == best).astype(np.float64)), 4)


def _recording(scenario_id: str) -> str:
    return scenario_id.rsplit("-", 1)[0]


def cross_fit(model, val_items: list) -> dict:
    """Leave-one-recording-out ECE of the "nll" and "ece" rules on the validation recordings."""
    recs = sorted({_recording(it.scenario_id) for it in val_items})
    outs = {r: mode_outputs(model, [it for it in val_items if _recording(it.scenario_id) == r]) for r in recs}
    per, weight = {"nll": [], "ece": []}, []
    for held in recs:
        rest = [outs[r] for r in recs if r != held]
        logits = np.concatenate([o["logits"] for o in rest])
        t = {"nll": fit_temperature(logits, np.concatenate([o["best_l2"] for o in rest]), "nll"),
             "ece": fit_temperature(logits, np.concatenate([o["best_fde"] for o in rest]), "ece")}
        for rule, temp in t.items():
            per[rule].append(top_mode_ece(outs[held]["logits"], outs[held]["best_fde"], temp))
        weight.append(len(outs[held]["best_fde"]))
    w = np.asarray(weight, np.float64) / sum(weight)
    return {"recordings": recs, "agents": weight,
            "held_out_ece": {rule: [round(v, 4) for v in vals] for rule, vals in per.items()},
            "mean_held_out_ece": {rule: round(float(np.dot(w, vals)), 4) for rule, vals in per.items()}}


def probe(model_name: str, sets: list[Path]) -> dict:
    lm = load_model(resolve_checkpoint(model_name))
    torch.set_num_threads(1)
    items = {s.name: load_scene_features(s, lm.feature_config) for s in sets}
    outs = {name: mode_outputs(lm.model, its) for name, its in items.items()}
    val = outs[sets[0].name]
    fitted = {"nll_l2_best": fit_temperature(val["logits"], val["best_l2"]),
              "nll_fde_best": fit_temperature(val["logits"], val["best_fde"]),
              "ece": fit_temperature(val["logits"], val["best_fde"], "ece")}
    rows = {}
    for name, o in outs.items():
        b = o["best_fde"]
        rows[name] = {"agents": len(b), "top_mode_accuracy": round(float((o["pi"].argmax(1) == b).mean()), 4),
                      "mean_confidence": round(float(o["pi"].max(1).mean()), 4), "ece_shipped": ece(o["pi"], b),
                      "ece_by_T": {str(t): ece(softmax(o["logits"] / t, axis=1), b) for t in T_GRID},
                      "ece_at_fitted_T": {k: ece(softmax(o["logits"] / t, axis=1), b) for k, t in fitted.items()}}
    return {"shipped_temperature": lm.model_config.mode_temperature, "head": lm.model_config.head,
            "fitted_on": sets[0].name, "fitted_T": {k: round(v, 3) for k, v in fitted.items()}, "sets": rows,
            "cross_fit_on_validation": cross_fit(lm.model, items[sets[0].name])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--models", nargs="+", default=["reference:pedestrian", "reference:pedestrian-laplace"])
    ap.add_argument("--sets", nargs="+", type=Path, required=True, help="labelled corpora; the first is validation")
    args = ap.parse_args()
    print(json.dumps({m: probe(m, args.sets) for m in args.models}, indent=1))


if __name__ == "__main__":
    main()
