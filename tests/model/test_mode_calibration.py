"""Temperature scaling of the evidential mode probabilities (model.mode_calibration)."""

import numpy as np
import pytest
import torch

from model.decoder import MultiModalDecoder
from model.mode_calibration import best_mode_nll, fit_temperature
from model.metrics import expected_calibration_error


def _sample(n=4000, k=6, true_t=0.4, seed=0):
    """Logits whose calibrated probabilities are softmax(logits / true_t); the best mode drawn from them."""
    rng = np.random.default_rng(seed)
    logits = rng.normal(0, 1, (n, k))
    p = np.exp(logits / true_t)
    p /= p.sum(1, keepdims=True)
    best = np.array([rng.choice(k, p=row) for row in p])
    return logits, best


def test_fitted_temperature_is_the_nll_minimum_on_a_grid():
    logits, best = _sample()
    t = fit_temperature(logits, best)
    grid = np.exp(np.linspace(np.log(0.05), np.log(5), 4001))
    nll = [best_mode_nll(logits, best, g) for g in grid]
    assert t == pytest.approx(grid[int(np.argmin(nll))], rel=2e-3)
    assert t == pytest.approx(0.4, rel=0.1)  # recovers the temperature the data were drawn with


def test_nll_matches_a_hand_computation():
    logits = np.array([[0.0, np.log(3.0)]])  # softmax at T = 1: (1/4, 3/4)
    assert best_mode_nll(logits, np.array([1]), 1.0) == pytest.approx(-np.log(0.75))
    assert best_mode_nll(logits, np.array([0]), 1.0) == pytest.approx(-np.log(0.25))


def test_calibration_lowers_the_ece_of_flat_probabilities():
    logits, best = _sample(true_t=0.5, seed=1)
    flat = np.full(logits.shape, 1.0 / logits.shape[1]) + 1e-3 * logits  # alpha / S after evidence collapse
    conf_flat = flat.max(1) / flat.sum(1)
    correct = logits.argmax(1) == best
    t = fit_temperature(logits, best)
    cal = np.exp(logits / t)
    cal /= cal.sum(1, keepdims=True)
    assert expected_calibration_error(cal.max(1), correct) < 0.03 < expected_calibration_error(conf_flat, correct)


def test_decoder_uses_the_temperature_and_keeps_the_top_mode():
    torch.manual_seed(0)
    dec = MultiModalDecoder("evidential", 16, 5, 4).eval()
    local, glob = torch.randn(7, 16), torch.randn(4, 7, 16)
    raw = dec(local, glob)
    dec.mode_temperature = 0.3
    cal = dec(local, glob)
    torch.testing.assert_close(cal.pi, torch.softmax(raw.mode_logits / 0.3, -1))
    torch.testing.assert_close(cal.dirichlet_alpha, raw.dirichlet_alpha)  # U_cls = K / S unchanged
    assert torch.equal(cal.pi.argmax(-1), raw.pi.argmax(-1))
