"""Novelty density: numpy scoring equals scikit-learn's on the same fit; it ranks shifted data higher;
it survives a checkpoint round trip; the k-NN estimator against scipy and a hand computation."""

import numpy as np
import pytest
import torch

from model.checkpoint import attach_novelty, load_model, save_checkpoint
from model.features import FeatureConfig
from model.hivt import HiVT, ModelConfig
from model.novelty import NoveltyDensity, NoveltyKNN, fit_density, fit_novelty, kth_neighbour_distance, novelty_from_dict
from model.signal_quality import auroc


MIXING = np.random.default_rng(42).normal(size=(6, 12))


def _data(n, shift=0.0, seed=0):
    rng = np.random.default_rng(seed)  # correlated features of one source (one mixing matrix) + noise
    return rng.normal(size=(n, 6)) @ MIXING + 0.1 * rng.normal(size=(n, 12)) + shift


def test_log_density_equals_sklearn_on_projected_features():
    from sklearn.mixture import GaussianMixture

    x = _data(2000)
    d = fit_density(x, components=3, dims=5, seed=0)
    z = d.project(x)
    gmm = GaussianMixture(n_components=3, covariance_type="full", reg_covar=1e-4, random_state=0, max_iter=200).fit(z)
    # same data and seed -> the same mixture; the numpy log density equals sklearn's score_samples
    np.testing.assert_allclose(d.log_density(x), gmm.score_samples(z), rtol=1e-6, atol=1e-6)


def test_single_gaussian_matches_scipy():
    from scipy.stats import multivariate_normal

    x = _data(3000, seed=4)
    d = fit_density(x, components=1, dims=4, seed=0)
    z = d.project(x)
    cov = np.linalg.inv(d.precisions_cholesky[0] @ d.precisions_cholesky[0].T)
    ref = multivariate_normal(mean=d.means[0], cov=cov).logpdf(z)
    np.testing.assert_allclose(d.log_density(x), ref, rtol=1e-8, atol=1e-8)


def test_shifted_source_scores_higher_novelty():
    train, same, shifted = _data(3000, seed=1), _data(500, seed=2), _data(500, shift=1.5, seed=3)
    d = fit_density(train)
    assert auroc(d.novelty(same), d.novelty(shifted)) > 0.9
    assert 0.35 < auroc(d.novelty(_data(500, seed=5)), d.novelty(same)) < 0.65  # same source: chance


def test_density_round_trips_through_a_checkpoint(tmp_path):
    cfg = ModelConfig(embed_dim=16, num_modes=3, num_heads=2, num_temporal_layers=1, num_global_layers=1,
                      num_observed=8, num_future=12)
    path = save_checkpoint(tmp_path / "model.pt", HiVT(cfg), cfg, FeatureConfig())
    assert load_model(path).novelty is None
    d = fit_density(_data(1000), components=2, dims=3)
    attach_novelty(path, d)
    back = load_model(path).novelty
    x = _data(50, seed=9)
    np.testing.assert_allclose(back.novelty(x), d.novelty(x))
    with pytest.raises(ValueError):
        NoveltyDensity.from_dict({"format": "other"})
    assert isinstance(torch.load(path, weights_only=False)["novelty"]["means"], torch.Tensor)


def test_kth_neighbour_distance_equals_scipy():
    from scipy.spatial import cKDTree

    ref, query = _data(700, seed=11), _data(90, seed=12)
    for k in (1, 3):
        want = cKDTree(ref).query(query, k=k)[0]
        want = want if k == 1 else want[:, -1]
        np.testing.assert_allclose(kth_neighbour_distance(ref, query, k, chunk=32), want, rtol=1e-4, atol=1e-4)


def _pooled(n, shift=0.0, seed=0):  # [N, 3D] like pool_latent: local | mean global | p-weighted global
    g = _data(n, shift, seed)
    return np.concatenate([np.random.default_rng(seed + 100).normal(size=(n, 6)), g[:, :6], g[:, 6:]], axis=1)


def test_knn_l2_global_scores_unit_global_features_by_their_nearest_training_agent():
    train, query = _pooled(800, seed=1), _pooled(40, seed=2)
    est = fit_novelty(train, "knn-l2-global")
    assert isinstance(est, NoveltyKNN) and (est.start, est.stop, est.k, est.fitted_on) == (6, 18, 1, 800)
    unit = lambda x: x / np.linalg.norm(x, axis=1, keepdims=True)  # noqa: E731
    by_hand = np.array([np.linalg.norm(unit(train[:, 6:]) - unit(q[None, 6:]), axis=1).min() for q in query])
    np.testing.assert_allclose(est.novelty(query), by_hand, rtol=1e-5, atol=1e-5)
    moved_local = query.copy()
    moved_local[:, :6] += 50.0  # the local embedding takes no part
    np.testing.assert_allclose(est.novelty(moved_local), est.novelty(query))
    shifted = _pooled(300, shift=1.5, seed=3)
    assert auroc(est.novelty(_pooled(300, seed=4)), est.novelty(shifted)) > 0.9


def test_knn_estimator_round_trips_through_a_checkpoint_and_unknown_names_are_refused(tmp_path):
    cfg = ModelConfig(embed_dim=16, num_modes=3, num_heads=2, num_temporal_layers=1, num_global_layers=1,
                      num_observed=8, num_future=12)
    path = save_checkpoint(tmp_path / "model.pt", HiVT(cfg), cfg, FeatureConfig())
    est = fit_novelty(_pooled(500), "knn-l2-global")
    attach_novelty(path, est)
    back = load_model(path).novelty
    assert isinstance(back, NoveltyKNN)
    x = _pooled(30, seed=8)
    np.testing.assert_allclose(back.novelty(x), est.novelty(x), atol=2e-3)  # stored as float16 unit rows
    assert torch.load(path, weights_only=False)["novelty"]["reference"].dtype == torch.float16
    with pytest.raises(ValueError, match="unknown novelty estimator 'lof'"):
        fit_novelty(_pooled(50), "lof")
    with pytest.raises(ValueError, match="unknown novelty format 'other'"):
        novelty_from_dict({"format": "other"})
