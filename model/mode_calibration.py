"""Calibrated mode probabilities for the evidential head: temperature scaling (Guo et al. 2017).

The Dirichlet mean alpha / S is what the paper's head predicts, but its misleading-evidence KL
drives the mode evidence to ~0 on real data (docs/results/u-quality.md: S = K + 0.06), so every
mode gets ~1 / K while the top mode is the best one far more often: the probabilities are badly
under-confident (ECE 0.12 against the Laplace head's 0.05 on zara1 test). The evidence logits still
rank the modes, so one temperature T, fitted on validation data by the negative log-likelihood of
the best mode, turns them into calibrated probabilities softmax(logit / T). It is monotone: the
top mode, and with it u_top, does not change.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.optimize import minimize_scalar
from scipy.special import log_softmax

from model.device import encode_decode
from model.features import SceneFeatures, collate
from model.losses import best_mode

_LOG_T_BOUNDS = (np.log(1e-3), np.log(1e3))


def best_mode_nll(logits: np.ndarray, best: np.ndarray, temperature: float) -> float:
    """Mean -log softmax(logits / T)[best] over rows.  logits ``[N, K]``, best ``[N]``."""
    lp = log_softmax(np.asarray(logits, np.float64) / temperature, axis=1)
    return float(-lp[np.arange(len(best)), best].mean())


def fit_temperature(logits: np.ndarray, best: np.ndarray) -> float:
    """The T in [1e-3, 1e3] minimising ``best_mode_nll`` (the NLL is convex in 1 / T)."""
    if len(best) == 0:
        raise ValueError("no agents to fit a temperature on")
    res = minimize_scalar(lambda lt: best_mode_nll(logits, best, float(np.exp(lt))), bounds=_LOG_T_BOUNDS,
                          method="bounded", options={"xatol": 1e-6})
    return float(np.exp(res.x))


@torch.no_grad()
def mode_logits_and_best(model: torch.nn.Module, items: list[SceneFeatures],
                         batch_size: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """Mode logits ``[N, K]`` and best-mode indices ``[N]`` of the scored agents with a full future."""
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
                best.append(best_mode(out.loc[m], b.y[m], b.y_valid[m]).numpy())
    finally:
        model.train(was)
    if not logits:
        return np.zeros((0, 0)), np.zeros(0, np.int64)
    return np.concatenate(logits), np.concatenate(best)


def fit_model_temperature(model: torch.nn.Module, val_items: list[SceneFeatures]) -> float | None:
    """T for an evidential model from its validation scenes; None when there is nothing to fit on."""
    logits, best = mode_logits_and_best(model, val_items)
    return fit_temperature(logits, best) if len(best) else None


__all__ = ["best_mode_nll", "fit_temperature", "fit_model_temperature", "mode_logits_and_best"]
