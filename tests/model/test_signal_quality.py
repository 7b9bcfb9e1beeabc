"""Ranking-signal metrics against independent computations (brute-force pair counts, hand ranks)."""

import math

import numpy as np
from scipy import stats
import pytest

from model.metrics import r_auc, r_auc_references
from model.signal_quality import auroc, auroc_interval, gap_closure, per_scenario, ranking_quality, ranking_warning, spearman


def _pearson_of_ranks(a, b):
    ra = np.argsort(np.argsort(a)).astype(float)  # no ties in these draws
    rb = np.argsort(np.argsort(b)).astype(float)
    return float(np.corrcoef(ra, rb)[0, 1])


def test_spearman_matches_pearson_of_ranks_and_ignores_nan():
    rng = np.random.default_rng(0)
    x = rng.normal(size=200)
    y = x + rng.normal(size=200)
    assert spearman(x, y) == pytest.approx(_pearson_of_ranks(x, y), abs=1e-12)
    x2, y2 = np.append(x, np.nan), np.append(y, 5.0)
    assert spearman(x2, y2) == pytest.approx(spearman(x, y), abs=1e-12)
    assert math.isnan(spearman(np.ones(10), y[:10]))  # constant signal: undefined, not 0


def test_auroc_equals_brute_force_pair_count_with_ties():
    rng = np.random.default_rng(1)
    known = rng.integers(0, 5, 60).astype(float)  # many ties
    new = rng.integers(2, 7, 40).astype(float)
    pairs = (new[:, None] > known[None, :]).mean() + 0.5 * (new[:, None] == known[None, :]).mean()
    assert auroc(known, new) == pytest.approx(pairs, abs=1e-12)
    assert auroc(known, known) == pytest.approx(0.5)
    assert auroc([0.0, 1.0], [2.0, 3.0]) == 1.0 and auroc([2.0, 3.0], [0.0, 1.0]) == 0.0


def test_auroc_interval_matches_pairwise_delong_and_covers_the_true_value():
    rng = np.random.default_rng(3)
    known = rng.integers(0, 6, 50).astype(float)  # ties
    new = rng.integers(2, 8, 30).astype(float)
    # DeLong by the O(n m) definition of the structural components
    psi = (new[:, None] > known[None, :]) + 0.5 * (new[:, None] == known[None, :])
    v_new, v_known = psi.mean(1), psi.mean(0)
    se = math.sqrt(v_new.var(ddof=1) / new.size + v_known.var(ddof=1) / known.size)
    r = auroc_interval(known, new)
    assert r["auroc"] == pytest.approx(psi.mean(), abs=1e-12) and r["se"] == pytest.approx(se, rel=1e-10)
    assert r["ci_low"] == pytest.approx(psi.mean() - 1.959964 * se, abs=1e-5)
    # Monte Carlo: two normals one sd apart, AUROC = Phi(1 / sqrt 2); few new agents, as in a real scene
    true = float(stats.norm.cdf(1.0 / math.sqrt(2.0)))
    hits = 0
    for _ in range(400):
        ci = auroc_interval(rng.normal(0.0, 1.0, 300), rng.normal(1.0, 1.0, 25))
        hits += ci["ci_low"] <= true <= ci["ci_high"]
    assert 0.91 <= hits / 400 <= 0.98
    assert math.isnan(auroc_interval([1.0], [2.0, 3.0])["se"])


def test_gap_closure_is_zero_for_random_one_for_oracle():
    rng = np.random.default_rng(2)
    err = rng.gamma(2.0, 1.0, 500)
    assert gap_closure(err, err) == pytest.approx(1.0)
    assert gap_closure(np.zeros_like(err), err) == pytest.approx(0.0, abs=1e-12)  # ties = random order
    u = err + rng.normal(scale=0.5, size=err.size)
    ref = r_auc_references(err)
    hand = (ref["random"] - r_auc(err, u)) / (ref["random"] - ref["oracle"])
    assert gap_closure(u, err) == pytest.approx(hand)
    assert gap_closure(-err, err) < -0.5  # an anti-ranking is worse than random


def test_per_scenario_max_signal_mean_error():
    ids = np.array(["b", "a", "b", "a", "c"])
    s_max, e_mean = per_scenario(ids, [1.0, 5.0, 3.0, 2.0, 0.5], [1.0, 2.0, 3.0, 4.0, 9.0])
    np.testing.assert_allclose(s_max, [5.0, 3.0, 0.5])  # a, b, c
    np.testing.assert_allclose(e_mean, [3.0, 2.0, 9.0])


def test_ranking_quality_and_warning():
    rng = np.random.default_rng(3)
    err = rng.gamma(2.0, 1.0, 300)
    q = ranking_quality(err + rng.normal(size=300), err, scenario_ids=np.arange(300) // 3, errors={"minFDE": err})
    assert set(q) == {"spearman_minADE", "gap_closure_minADE", "spearman_minFDE", "spearman_minADE_scenario",
                      "gap_closure_minADE_scenario"}
    assert q["spearman_minADE"] > 0.3 and ranking_warning(q["spearman_minADE"]) is None
    assert "does not rank errors" in ranking_warning(0.02)
    assert "unknown" in ranking_warning(float("nan"))
