"""Novelty beside U: how far an agent's latent features lie from the training set's (DDU style,
Mukhoti et al.; REFERENCE section 6).

After training, the pooled latent features of the training agents (``pool_latent``: local embedding,
mean and probability-weighted global embeddings) are standardised, projected to a few principal
directions and a class-free Gaussian mixture is fitted (scikit-learn). ``novelty = -log p(z)`` of an
agent's projected features: high for agents unlike anything trained on. It is a property of the
data as the model sees it, not of the model's prediction, which is why it flags new sources that
the NIG uncertainty (largely aleatoric, Meinert et al. 2023) misses.

A second estimator, ``knn-l2-global``: the distance to the nearest training agent after scaling the
global parts of the features to unit length (Sun et al., ICML 2022, "Out-of-distribution detection
with deep nearest neighbors"). It tells unseen map layouts from seen ones better than the mixture on
a driving validation pair but misses the real driving scene, whose shift lives in the local part
(docs/results/novelty-ablation.md): no recipe uses it; ``TrainConfig.novelty_estimator`` picks it.

Either estimator is stored inside the checkpoint as plain arrays (``payload["novelty"]``) and scored
in numpy, so loading a checkpoint needs no scikit-learn pickle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy.special import logsumexp

from model.device import encode_decode
from model.error_regression import pool_latent
from model.features import SceneFeatures, collate

NOVELTY_FORMAT = "curator-novelty-gmm-v1"
KNN_FORMAT = "curator-novelty-knn-l2-v1"
ESTIMATORS = ("gmm", "knn-l2-global")  # fit_novelty's names


@dataclass
class NoveltyDensity:
    """Standardise -> project -> Gaussian mixture (full covariances, via precision Cholesky factors)."""

    center: np.ndarray  # [F]
    scale: np.ndarray  # [F]
    projection: np.ndarray  # [F, P]
    weights: np.ndarray  # [C]
    means: np.ndarray  # [C, P]
    precisions_cholesky: np.ndarray  # [C, P, P]
    fitted_on: int = 0  # agents

    def project(self, features: np.ndarray) -> np.ndarray:
        z = (np.asarray(features, np.float64) - self.center) / self.scale
        return z @ self.projection

    def log_density(self, features: np.ndarray) -> np.ndarray:
        """log p(z) per row, ``[N]``."""
        z = self.project(features)
        p = z.shape[1]
        per_comp = []
        for w, mu, chol in zip(self.weights, self.means, self.precisions_cholesky):
            y = (z - mu) @ chol
            log_det = np.log(np.diag(chol)).sum()
            per_comp.append(math.log(w) + log_det - 0.5 * (p * math.log(2 * math.pi) + (y * y).sum(1)))
        return logsumexp(np.stack(per_comp, 1), axis=1)

    def novelty(self, features: np.ndarray) -> np.ndarray:
        return -self.log_density(features)

    def to_dict(self) -> dict:
        return {"format": NOVELTY_FORMAT, "fitted_on": self.fitted_on,
                **{k: torch.from_numpy(np.ascontiguousarray(getattr(self, k))) for k in
                   ("center", "scale", "projection", "weights", "means", "precisions_cholesky")}}

    @classmethod
    def from_dict(cls, d: dict) -> NoveltyDensity:
        if d.get("format") != NOVELTY_FORMAT:
            raise ValueError(f"not a {NOVELTY_FORMAT} density")
        arrays = {k: np.asarray(d[k], np.float64) for k in
                  ("center", "scale", "projection", "weights", "means", "precisions_cholesky")}
        return cls(**arrays, fitted_on=int(d.get("fitted_on", 0)))


def fit_density(features: np.ndarray, components: int = 32, dims: int = 64, seed: int = 0) -> NoveltyDensity:
    """Fit the density on ``[N, F]`` training features.

    32 components on 64 principal directions: the best of 53 feature x estimator combinations on a
    validation pair of sources (AUROC 0.736 vs 0.699 for 8 on 32, k-NN 0.693;
    docs/results/novelty-ablation.md).
    Small training sets get fewer components (at least 4 x dims agents per component)."""
    from sklearn.decomposition import PCA
    from sklearn.mixture import GaussianMixture

    x = np.asarray(features, np.float64)
    if x.ndim != 2 or x.shape[0] < 2:
        raise ValueError(f"need [N >= 2, F] features to fit a density, got {x.shape}")
    center = x.mean(0)
    scale = x.std(0)
    scale = np.where(scale > 1e-8, scale, 1.0)
    z = (x - center) / scale
    dims = max(1, min(dims, z.shape[1], z.shape[0] - 1))
    pca = PCA(n_components=dims, random_state=seed).fit(z)
    zp = z @ pca.components_.T  # centred already: PCA's own mean is ~0 on standardised data
    components = max(1, min(components, zp.shape[0] // (4 * dims) or 1))
    gmm = GaussianMixture(n_components=components, covariance_type="full", reg_covar=1e-4,
                          random_state=seed, max_iter=200).fit(zp)
    return NoveltyDensity(center=center, scale=scale, projection=pca.components_.T.copy(),
                          weights=gmm.weights_.copy(), means=gmm.means_.copy(),
                          precisions_cholesky=gmm.precisions_cholesky_.copy(), fitted_on=int(x.shape[0]))


def unit_rows(x: np.ndarray, part: int | None = None) -> np.ndarray:
    """Rows scaled to unit L2 norm (each ``part``-wide block on its own when ``part`` is given)."""
    x = np.asarray(x, np.float32)
    if part:
        return np.concatenate([unit_rows(x[:, i:i + part]) for i in range(0, x.shape[1], part)], axis=1)
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


def kth_neighbour_distance(reference: np.ndarray, query: np.ndarray, k: int = 1, chunk: int = 2048) -> np.ndarray:
    """Euclidean distance from each query row to its ``k``-th nearest ``reference`` row (brute force,
    in chunks of queries: a few thousand reference rows need no index)."""
    ref = np.asarray(reference, np.float32)
    ref_sq = (ref * ref).sum(1)
    out = []
    for i in range(0, len(query), chunk):
        q = np.asarray(query[i:i + chunk], np.float32)
        d2 = (q * q).sum(1)[:, None] + ref_sq[None, :] - 2.0 * (q @ ref.T)
        out.append(np.sqrt(np.maximum(np.partition(d2, k - 1, axis=1)[:, k - 1], 0.0)))
    return np.concatenate(out) if out else np.zeros(0, np.float32)


@dataclass
class NoveltyKNN:
    """Distance to the ``k``-th nearest training agent, feature columns ``[start, stop)`` at unit length."""

    reference: np.ndarray  # [M, P] unit rows of the training agents' chosen features
    start: int  # the feature columns used: [start, stop)
    stop: int
    k: int = 1
    fitted_on: int = 0  # agents

    def novelty(self, features: np.ndarray) -> np.ndarray:
        q = unit_rows(np.asarray(features)[:, self.start:self.stop])
        return kth_neighbour_distance(self.reference, q, self.k).astype(np.float64)

    def to_dict(self) -> dict:
        # float16 halves the checkpoint's share (unit vectors: ~1e-3 rounding, far below neighbour gaps)
        return {"format": KNN_FORMAT, "fitted_on": self.fitted_on, "start": self.start, "stop": self.stop,
                "k": self.k, "reference": torch.from_numpy(self.reference.astype(np.float16))}

    @classmethod
    def from_dict(cls, d: dict) -> NoveltyKNN:
        if d.get("format") != KNN_FORMAT:
            raise ValueError(f"not a {KNN_FORMAT} estimator")
        return cls(reference=np.asarray(d["reference"], np.float32), start=int(d["start"]), stop=int(d["stop"]),
                   k=int(d["k"]), fitted_on=int(d.get("fitted_on", 0)))


Novelty = NoveltyDensity | NoveltyKNN


def novelty_from_dict(d: dict) -> Novelty:
    """The estimator a checkpoint stores, by its ``format``."""
    kinds = {NOVELTY_FORMAT: NoveltyDensity, KNN_FORMAT: NoveltyKNN}
    if d.get("format") not in kinds:
        raise ValueError(f"unknown novelty format {d.get('format')!r} (known: {', '.join(kinds)})")
    return kinds[d["format"]].from_dict(d)


def fit_novelty(features: np.ndarray, estimator: str = "gmm", seed: int = 0) -> Novelty:
    """Fit ``estimator`` (one of ``ESTIMATORS``) on ``[N, 3D]`` pooled latent features (``pool_latent``:
    local, mean global, probability-weighted global)."""
    x = np.asarray(features)
    if estimator == "gmm":
        return fit_density(x, seed=seed)
    if estimator == "knn-l2-global":
        if x.ndim != 2 or x.shape[0] < 1 or x.shape[1] % 3:
            raise ValueError(f"need [N >= 1, 3D] pooled latent features, got {x.shape}")
        start = x.shape[1] // 3  # the two global parts
        return NoveltyKNN(reference=unit_rows(x[:, start:]), start=start, stop=x.shape[1], k=1,
                          fitted_on=int(x.shape[0]))
    raise ValueError(f"unknown novelty estimator {estimator!r} (known: {', '.join(ESTIMATORS)})")


@torch.no_grad()
def latent_of_scenes(model: torch.nn.Module, items: list[SceneFeatures], batch_size: int = 64) -> np.ndarray:
    """Pooled latent features ``[N, 3D]`` of the agents present at the last observed step."""
    was = model.training
    model.eval()
    out: list[np.ndarray] = []
    try:
        for start in range(0, len(items), batch_size):
            b = collate(items[start:start + batch_size])
            local, glob, dec = encode_decode(model, b)
            pi = dec.pi
            out.append(pool_latent(local, glob, pi)[b.obs_valid[:, -1]].numpy())
    finally:
        model.train(was)
    return np.concatenate(out) if out else np.zeros((0, 0))


def fit_model_novelty(model: torch.nn.Module, items: list[SceneFeatures], max_agents: int = 20000,
                      seed: int = 0, batch_size: int = 64, estimator: str = "gmm") -> Novelty:
    """``estimator`` fitted on a trained model's training agents: scenes in a seeded order until about
    ``max_agents`` agents are collected (the fit costs a fraction of one epoch)."""
    order = np.random.default_rng(seed).permutation(len(items))
    picked, agents = [], 0
    for i in order:
        picked.append(items[i])
        agents += items[i].num_agents
        if agents >= max_agents:
            break
    return fit_novelty(latent_of_scenes(model, picked, batch_size), estimator, seed)


__all__ = ["ESTIMATORS", "KNN_FORMAT", "NOVELTY_FORMAT", "Novelty", "NoveltyDensity", "NoveltyKNN", "fit_density",
           "fit_model_novelty", "fit_novelty", "kth_neighbour_distance", "latent_of_scenes", "novelty_from_dict",
           "unit_rows"]
