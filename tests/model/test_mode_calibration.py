"""Temperature scaling of the evidential mode probabilities (model.mode_calibration)."""

import numpy as np
import pytest
import torch

from model.decoder import MultiModalDecoder
from model.mode_calibration import best_mode_nll, fit_temperature, top_mode_ece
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


def _hand_top_ece(logits, best, t, bins=15):
    """Top-mode ECE written out independently: scipy softmax, per-bin loops over (lo, hi]."""
    from scipy.special import softmax
    p = softmax(np.asarray(logits) / t, axis=1)
    conf, correct = p.max(1), (p.argmax(1) == best)
    total = 0.0
    for i in range(bins):
        lo, hi = i / bins, (i + 1) / bins
        m = (conf > lo) & (conf <= hi) if i else (conf <= hi)
        if m.any():
            total += m.sum() / len(conf) * abs(correct[m].mean() - conf[m].mean())
    return total


def test_top_mode_ece_matches_an_independent_computation():
    logits, best = _sample(n=1500, seed=3)
    for t in (0.2, 0.4, 1.0, 3.0):
        assert top_mode_ece(logits, best, t) == pytest.approx(_hand_top_ece(logits, best, t), abs=1e-12)


def test_ece_rule_recovers_the_drawn_temperature_and_beats_a_miscalibrated_one():
    logits, best = _sample(n=20000, k=20, true_t=0.6, seed=4)  # K = 20 modes as the pedestrian model
    t = fit_temperature(logits, best, rule="ece")
    assert t == pytest.approx(0.6, rel=0.15)
    # ECE of perfectly calibrated draws is ~0.01 at this size (binning noise); T = 1.5 is 20x that
    assert top_mode_ece(logits, best, t) <= top_mode_ece(logits, best, 0.6) < 0.02 < 0.1 < top_mode_ece(logits, best, 1.5)
    held_out, best_out = _sample(n=20000, k=20, true_t=0.6, seed=5)  # and it holds on new draws
    assert top_mode_ece(held_out, best_out, t) < 0.02


def test_unknown_rule_is_refused_by_name():
    logits, best = _sample(n=50)
    with pytest.raises(ValueError, match="mode-calibration rule 'brier'"):
        fit_temperature(logits, best, rule="brier")
