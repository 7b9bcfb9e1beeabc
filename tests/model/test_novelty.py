"""Novelty density: numpy scoring equals scikit-learn's on the same fit; it ranks shifted data higher;
it survives a checkpoint round trip."""

import numpy as np
import pytest
import torch

from model.checkpoint import attach_novelty, load_model, save_checkpoint
from model.features import FeatureConfig
from model.hivt import HiVT, ModelConfig
from model.novelty import NoveltyDensity, fit_density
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
