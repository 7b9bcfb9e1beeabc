"""Error Regression baseline: learns a synthetic error signal, seeded, latent feature shapes."""

import numpy as np
import pytest
import torch

from model.error_regression import ErrorRegressor, ErrorRegressorConfig, latent_features
from model.features import FeatureConfig, build_features, collate
from model.hivt import HiVT, ModelConfig
from model.metrics import r_auc, r_auc_references
from tests.helpers import make_scenario


def _synthetic(n, seed):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 10)).astype(np.float32)
    err = np.exp(0.8 * x[:, 0]) + 0.5 * x[:, 1] ** 2 + 0.1 * rng.random(n)  # metres, > 0
    return x, err


def test_learns_a_synthetic_error_signal_better_than_a_constant():
    x, e = _synthetic(2500, 0)
    xt, et = _synthetic(1000, 1)
    reg = ErrorRegressor.fit(x, e, "minADE", ErrorRegressorConfig(epochs=120, seed=3))
    pred = reg.predict(xt)
    mse = float(((pred - et) ** 2).mean())
    mse_const = float(((e.mean() - et) ** 2).mean())
    assert mse < 0.25 * mse_const, (mse, mse_const)
    # as an uncertainty it ranks errors far better than chance, close to the oracle
    refs = r_auc_references(et)
    ra = r_auc(et, pred)
    assert ra < refs["oracle"] + 0.25 * (refs["random"] - refs["oracle"]), (ra, refs)
    assert (pred >= 0).all()


def test_fit_is_seeded():
    x, e = _synthetic(400, 2)
    cfg = ErrorRegressorConfig(epochs=15, seed=7)
    a = ErrorRegressor.fit(x, e, "wADE", cfg).predict(x[:50])
    b = ErrorRegressor.fit(x, e, "wADE", cfg).predict(x[:50])
    np.testing.assert_array_equal(a, b)
    c = ErrorRegressor.fit(x, e, "wADE", ErrorRegressorConfig(epochs=15, seed=8)).predict(x[:50])
    assert not np.array_equal(a, c)


def test_bad_target_and_shapes():
    x, e = _synthetic(50, 0)
    with pytest.raises(ValueError, match="target"):
        ErrorRegressor.fit(x, e, "minFDE")
    with pytest.raises(ValueError):
        ErrorRegressor.fit(x, e[:10])


def test_latent_features_shape_and_frozen():
    torch.manual_seed(0)
    model = HiVT(
        ModelConfig(
            embed_dim=16,
            num_modes=3,
            num_heads=2,
            num_observed=20,
            num_future=10,
            num_temporal_layers=1,
            num_global_layers=1,
        )
    )
    model.train()
    b = collate([build_features(make_scenario(0, n_agents=4, steps=30, observed=20), FeatureConfig())])
    z1, z2 = latent_features(model, b), latent_features(model, b)
    assert z1.shape == (b.num_agents, 48) and not z1.requires_grad
    torch.testing.assert_close(z1, z2, rtol=0, atol=0)  # eval mode inside: deterministic
    assert model.training  # mode restored
