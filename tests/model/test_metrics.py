"""Metrics on hand-worked examples (expected values computed by hand in the comments)."""

import numpy as np
import pytest

from model.baselines import constant_velocity
from model.metrics import agent_metrics, aggregate, expected_calibration_error, r_auc, rejection_curve
from tests.helpers import make_scenario


def test_displacement_metrics_hand_worked():
    # one agent, K=2 modes, T=2 steps; gt = (0,0),(0,2)
    gt = np.array([[[0.0, 0.0], [0.0, 2.0]]])
    pred = np.array([[
        [[0.0, 1.0], [0.0, 2.0]],   # mode 0: errors 1, 0 -> ADE 0.5, FDE 0
        [[0.0, 0.0], [3.0, 2.0]],   # mode 1: errors 0, 3 -> ADE 1.5, FDE 3
    ]])
    valid = np.ones((1, 2), bool)
    pi = np.array([[0.25, 0.75]])
    m = agent_metrics(pred, gt, valid, pi)
    assert m["minFDE"][0] == pytest.approx(0.0)
    assert m["minADE"][0] == pytest.approx(0.5)          # ADE of the min-FDE mode
    assert m["wADE"][0] == pytest.approx(0.25 * 0.5 + 0.75 * 1.5)   # = 1.25
    assert m["wFDE"][0] == pytest.approx(0.25 * 0 + 0.75 * 3)       # = 2.25
    assert m["brier_minFDE"][0] == pytest.approx(0.0 + (1 - 0.25) ** 2)  # = 0.5625
    assert m["miss"][0] == 0.0
    assert m["correct"][0] == 0.0  # argmax pi = mode 1, best = mode 0


def test_fde_uses_last_valid_step():
    gt = np.array([[[0.0, 0.0], [1.0, 0.0], [9.0, 9.0]]])
    pred = np.array([[[[0.0, 0.0], [4.0, 4.0], [0.0, 0.0]]]])
    valid = np.array([[True, True, False]])
    m = agent_metrics(pred, gt, valid, np.ones((1, 1)))
    # step 1 error = |(4,4)-(1,0)| = 5; ADE over 2 valid steps = (0 + 5)/2
    assert m["minFDE"][0] == pytest.approx(5.0)
    assert m["minADE"][0] == pytest.approx(2.5)
    assert m["miss"][0] == 1.0


def test_ece_hand_worked():
    # 4 samples, 15 bins: confidences 0.9, 0.9 (bin 13), 0.3, 0.3 (bin 4)
    # bin 13: acc = 1/2, conf 0.9 -> |0.5-0.9| = 0.4, weight 2/4
    # bin 4: acc = 0/2, conf 0.3 -> 0.3, weight 2/4 ; ECE = 0.2 + 0.15 = 0.35
    conf = np.array([0.9, 0.9, 0.3, 0.3])
    correct = np.array([1, 0, 0, 0])
    assert expected_calibration_error(conf, correct) == pytest.approx(0.35)


def test_rejection_curve_and_r_auc_hand_worked():
    err = np.array([3.0, 1.0, 2.0])
    unc = np.array([0.9, 0.1, 0.5])  # ascending uncertainty order: err 1, 2, 3
    # curve at f = 0, 1/3, 2/3, 1: 0, 1/3, (1+2)/3, (1+2+3)/3 = 0, 0.333, 1, 2
    np.testing.assert_allclose(rejection_curve(err, unc), [0, 1 / 3, 1, 2])
    assert r_auc(err, unc) == pytest.approx((0 + 1 / 3 + 1 + 2) / 4)
    # the worst ordering (uncertainty = -error) is worse than the oracle (uncertainty = error)
    assert r_auc(err, -err) > r_auc(err, err)


def test_random_r_auc_is_half_the_mean_error():
    rng = np.random.default_rng(0)
    err = rng.exponential(size=20000)
    agg = aggregate(agent_metrics(np.zeros((1, 1, 1, 2)), np.zeros((1, 1, 2)), np.ones((1, 1), bool),
                                  np.ones((1, 1))))
    assert agg["agents"] == 1
    assert r_auc(err, rng.random(err.size)) == pytest.approx(err.mean() / 2, rel=0.02)


def test_constant_velocity_extrapolates_a_straight_track():
    scn = make_scenario(0, n_agents=3)
    t = np.arange(scn.num_steps)
    scn.positions[2] = np.stack([2.0 * t, 0.5 * t], -1)  # 2 m/step in x, 0.5 in y
    scn.valid[2] = True
    pred = constant_velocity(scn)
    np.testing.assert_allclose(pred[2, 0], scn.positions[2, scn.num_observed:], atol=1e-9)


def test_tied_uncertainty_gives_the_random_curve():
    from model.metrics import r_auc_references

    err = np.array([4.0, 0.0, 2.0, 2.0])
    const = np.zeros(4)
    # all tied -> every retained error counts as the mean 2: curve 0, .5, 1, 1.5, 2 -> R-AUC 1 = mean/2
    np.testing.assert_allclose(rejection_curve(err, const), [0, 0.5, 1.0, 1.5, 2.0])
    assert r_auc(err, const) == pytest.approx(1.0)
    assert r_auc(err[::-1], const) == pytest.approx(1.0)  # independent of the data order
    # partial ties: u = (1, 0, 1, 0): group {0.0, 2.0} (mean 1) first, then {4.0, 2.0} (mean 3)
    np.testing.assert_allclose(rejection_curve(err, [1, 0, 1, 0]), [0, 0.25, 0.5, 1.25, 2.0])
    refs = r_auc_references(err)
    assert refs["random"] == pytest.approx(1.0)  # exactly mean / 2
    # oracle: sorted 0, 2, 2, 4 -> curve 0, 0, .5, 1, 2 -> mean 0.7
    assert refs["oracle"] == pytest.approx(0.7)


def test_reliability_bins_hand_worked():
    from model.metrics import reliability_bins

    rb = reliability_bins([0.9, 0.9, 0.3, 0.3, 1.0], [1, 0, 0, 0, 1], bins=15)
    assert rb["count"][13] == 2 and rb["count"][4] == 2 and rb["count"][14] == 1
    assert rb["accuracy"][13] == pytest.approx(0.5) and rb["confidence"][4] == pytest.approx(0.3)
    assert np.isnan(rb["accuracy"][0])


def test_aggregate_reports_r_auc_and_references():
    gt = np.zeros((3, 1, 2))
    pred = np.array([[[[1.0, 0.0]]], [[[2.0, 0.0]]], [[[3.0, 0.0]]]])  # errors 1, 2, 3
    agg = aggregate(agent_metrics(pred, gt, np.ones((3, 1), bool), np.ones((3, 1))), uncertainty=[3, 2, 1])
    # worst ordering: curve 0, 1, 5/3, 2 -> mean 7/6 ; random = 1 ; oracle: 0, 1/3, 1, 2 -> 5/6
    assert agg["minADE_RAUC"] == pytest.approx(7 / 6)
    assert agg["minADE_RAUC_random"] == pytest.approx(1.0)
    assert agg["minADE_RAUC_oracle"] == pytest.approx(5 / 6)
    assert agg["ECE"] == pytest.approx(0.0)  # K=1: confidence 1, always correct
