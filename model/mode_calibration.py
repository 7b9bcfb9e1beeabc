"""Calibrated mode probabilities for the evidential head: temperature scaling (Guo et al. 2017).

The Dirichlet mean alpha / S is what the paper's head predicts, but its misleading-evidence KL
drives the mode evidence to ~0 on real data (docs/results/u-quality.md: S = K + 0.06), so every
mode gets ~1 / K while the top mode is the best one far more often: the probabilities are badly
under-confident (ECE 0.12 against the Laplace head's 0.05 on zara1 test). The evidence logits still
rank the modes, so one temperature T, fitted on validation data by the negative log-likelihood of
the best mode, turns them into calibrated probabilities softmax(logit / T). It is monotone: the
top mode, and with it u_top, does not change.

Two rules fit T (``RULES``). ``"nll"``: the best-mode negative log-likelihood, best mode as training
picks it (summed L2); the proper scoring rule, but with K = 20 near-duplicate modes the best index is
a noisy label and the fit flattens the top mode (zara1: ECE 0.081 on test, 0.070 on validation).
``"ece"``: the T on a log grid that minimises the top-mode ECE of the validation agents, best mode by
FDE as :func:`model.metrics.agent_metrics` scores it, i.e. the calibration the reports measure
(zara1: 0.045 test). Left out one validation recording at a time, the two rules tie (held-out ECE
0.080 vs 0.082; benchmarks/results/mode_calibration_pedestrian.json): the shift between recordings,
not the rule, sets the ECE, so "nll" stays the default.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.optimize import minimize_scalar
from scipy.special import log_softmax

from model.device import encode_decode
from model.features import SceneFeatures, collate
from model.losses import best_mode
from model.metrics import displacement_errors, expected_calibration_error

_LOG_T_BOUNDS = (np.log(1e-3), np.log(1e3))
# ECE is piecewise constant in T: a grid, 0.05..20, ~1.5 % apart
_ECE_GRID = np.exp(np.linspace(np.log(0.05), np.log(20.0), 401))
RULES = ("nll", "ece")


def best_mode_nll(logits: np.ndarray, best: np.ndarray, temperature: float) -> float:
    """Mean -log softmax(logits / T)[best] over rows.  logits ``[N, K]``, best ``[N]``."""
    lp = log_softmax(np.asarray(logits, np.float64) / temperature, axis=1)
    return float(-lp[np.arange(len(best)), best].mean())


def check_rule(rule: str) -> str:
    if rule not in RULES:
        raise ValueError(f"unknown mode-calibration rule {rule!r}; choose one of {', '.join(RULES)}")
    return rule


def top_mode_ece(logits: np.ndarray, best: np.ndarray, temperature: float, bins: int = 15) -> float:
    """ECE of the top mode's probability under softmax(logits / T) against "top mode == best"."""
    z = np.asarray(logits, np.float64) / temperature
    z -= z.max(1, keepdims=True)
    top = 1.0 / np.exp(z).sum(1)  # the top mode's exp(0) over the normaliser
    return expected_calibration_error(top, (np.argmax(z, 1) == best).astype(np.float64), bins)


def fit_temperature(logits: np.ndarray, best: np.ndarray, rule: str = "nll") -> float:
    """The T minimising ``rule``'s loss: "nll" in [1e-3, 1e3] (convex in 1 / T), "ece" on a log grid
    (the smallest T among equal minima)."""
    check_rule(rule)
    if len(best) == 0:
        raise ValueError("no agents to fit a temperature on")
    if rule == "ece":
        return float(_ECE_GRID[int(np.argmin([top_mode_ece(logits, best, t) for t in _ECE_GRID]))])
    res = minimize_scalar(lambda lt: best_mode_nll(logits, best, float(np.exp(lt))), bounds=_LOG_T_BOUNDS,
                          method="bounded", options={"xatol": 1e-6})
    return float(np.exp(res.x))


@torch.no_grad()
def mode_logits_and_best(model: torch.nn.Module, items: list[SceneFeatures], batch_size: int = 64,
                         best_by: str = "l2") -> tuple[np.ndarray, np.ndarray]:
    """Mode logits ``[N, K]`` and best-mode indices ``[N]`` of the scored agents with a full future;
    ``best_by`` "l2" as training picks the best mode, "fde" as the metrics do."""
    was = model.training
    model.eval()
    logits, best = [], []
    try:
        for start in range(0, len(items), batch_size):
            b = collate(items[start:start + batch_size])
            out = encode_decode(model, b)[2]  # on the CPU
            m = b.scored & b.y_valid.all(-1)
            if m.any():
                logits.append(out.mode_logits[m].numpy())
                if best_by == "fde":
                    best.append(np.argmin(displacement_errors(out.loc[m], b.y[m], b.y_valid[m])[1], axis=1))
                else:
                    best.append(best_mode(out.loc[m], b.y[m], b.y_valid[m]).numpy())
    finally:
        model.train(was)
    if not logits:
        return np.zeros((0, 0)), np.zeros(0, np.int64)
    return np.concatenate(logits), np.concatenate(best)


def fit_model_temperature(model: torch.nn.Module, val_items: list[SceneFeatures],
                          rule: str = "nll") -> float | None:
    """T for an evidential model from its validation scenes; None when there is nothing to fit on."""
    check_rule(rule)
    logits, best = mode_logits_and_best(model, val_items, best_by="fde" if rule == "ece" else "l2")
    return fit_temperature(logits, best, rule) if len(best) else None


__all__ = ["RULES", "best_mode_nll", "check_rule", "fit_model_temperature", "fit_temperature", "mode_logits_and_best",
           "top_mode_ece"]
