"""The timed model work behind the rows: single-model forward + U, MC Dropout / Deep Ensemble
sampling + clustering, and the Error Regression MLP.

Timing: wall clock of the model work on the pre-built batches, after one untimed warm-up batch.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np
import torch

from curator.evaluation.features import FeatureSet
from curator.evaluation.inputs import EvaluationInputError
from model.checkpoint import LoadedModel
from model.device import encode_decode
from model.error_regression import ErrorRegressor, ErrorRegressorConfig, pool_latent
from model.features import Batch
from model.metrics import agent_metrics
from model.sampling import cluster_from_outputs, mc_dropout_outputs
from model.uncertainty import compute_uncertainty


@torch.no_grad()
def run_single(lm: LoadedModel, fs: FeatureSet) -> dict:
    """Forward + uncertainty per batch (timed), latent features (timed separately)."""
    model = lm.model
    model.eval()
    compute_uncertainty(encode_decode(model, fs.batches[0])[2])  # warm-up, untimed
    loc, pi, u, up, lat, lat_all = [], [], [], [], [], []
    parts: dict[str, list[np.ndarray]] = {"u_top": [], "aleatoric": [], "epistemic": [], "u_cls": []}
    sec, sec_latent = 0.0, 0.0
    for b, m in zip(fs.batches, fs.masks):
        t0 = time.perf_counter()
        local, glob, out = encode_decode(model, b)  # == model(b), on the model's device
        unc = compute_uncertainty(out)
        t1 = time.perf_counter()
        z = pool_latent(local, glob, out.pi)
        t2 = time.perf_counter()
        sec += t1 - t0
        sec_latent += t2 - t1
        loc.append(out.loc[m].numpy())
        pi.append(out.pi[m].numpy())
        u.append(unc.u_agent[m].numpy())
        up.append(unc.u_agent_prob[m].numpy())
        parts["u_top"].append(unc.u_top[m].numpy())
        parts["aleatoric"].append(unc.aleatoric_mean[m].numpy())
        parts["epistemic"].append(unc.epistemic_mean[m].numpy())
        parts["u_cls"].append(unc.u_cls[m].numpy())
        lat.append(z[m].numpy())
        lat_all.append(z)
    return {
        "loc": np.concatenate(loc),
        "pi": np.concatenate(pi),
        "u": np.concatenate(u).astype(np.float64),
        "u_prob": np.concatenate(up).astype(np.float64),
        "latent": np.concatenate(lat),
        "latent_all": lat_all,
        "parts": {k: np.concatenate(v).astype(np.float64) for k, v in parts.items()},
        "seconds": sec,
        "seconds_latent": sec_latent,
    }


def alt_signals(lm: LoadedModel, base: dict) -> dict[str, np.ndarray]:
    """The single model's other per-agent signals: U's parts, and novelty when the model has a density."""
    alt = {"u_top": base["parts"]["u_top"], "u_agent_prob": base["u_prob"],
           **{k: v for k, v in base["parts"].items() if k != "u_top"}}
    if lm.novelty is not None:
        alt["novelty"] = lm.novelty.novelty(base["latent"])
    return alt


def _sampled_outputs(b: Batch, i: int, mc_model, passes: int, seed: int, members) -> list:
    if mc_model is not None:
        return mc_dropout_outputs(mc_model, b, passes, seed=seed + i)
    return [encode_decode(m, b)[2] for m in members]


@torch.no_grad()
def run_clustered(
    fs: FeatureSet, k: int, mc_model=None, passes: int = 5, seed: int = 0, members: Sequence | None = None
) -> dict:
    """MC Dropout (``mc_model``, ``passes``; masks seeded by ``seed`` + batch index) or Deep
    Ensemble (``members``) outputs + k-means clustering per batch (timed). For ensembles the
    latent features of member 0 are kept too (untimed), for the t-SNE. ``present`` holds the
    signals of every agent present at the last observed step (see :func:`clustered_present_signals`)."""
    for mm in members or []:
        mm.eval()
    cluster_from_outputs(_sampled_outputs(fs.batches[0], 0, mc_model, passes, seed, members), k=k)  # warm-up
    loc, pi, u, pv, lat, present = [], [], [], [], [], []
    sec = 0.0
    for i, (b, m) in enumerate(zip(fs.batches, fs.masks)):
        t0 = time.perf_counter()
        res = cluster_from_outputs(_sampled_outputs(b, i, mc_model, passes, seed, members), k=k)
        sec += time.perf_counter() - t0
        loc.append(res.loc[m].numpy())
        pi.append(res.pi[m].numpy())
        u.append(res.u_agent[m].numpy())
        pv.append(res.pass_var[m].numpy())
        present.append(_present_agents(res, b))
        if members:
            local, glob, out0 = encode_decode(members[0], b)
            lat.append(pool_latent(local, glob, out0.pi)[m].numpy())
    return {
        "loc": np.concatenate(loc),
        "pi": np.concatenate(pi),
        "u": np.concatenate(u).astype(np.float64),
        "pass_var": np.concatenate(pv).astype(np.float64),
        "seconds": sec,
        "latent": np.concatenate(lat) if lat else None,
        "present": _stack_present(present),
    }


def _present_agents(res, b: Batch) -> tuple[np.ndarray, np.ndarray]:
    """Cluster and slot variance of the agents present at the last observed step."""
    m = b.obs_valid[:, -1]
    return res.u_agent[m].numpy(), res.pass_var[m].numpy()


def _stack_present(parts: list[tuple[np.ndarray, np.ndarray]]) -> dict[str, np.ndarray]:
    cat = (lambda v: np.concatenate(v).astype(np.float64) if v else np.zeros(0))
    return {"cluster variance": cat([p[0] for p in parts]), "slot_variance": cat([p[1] for p in parts])}


@torch.no_grad()
def clustered_present_signals(
    batches: Sequence[Batch], k: int, mc_model=None, passes: int = 5, seed: int = 0, members: Sequence | None = None
) -> dict[str, np.ndarray]:
    """Cluster variance and slot variance of every agent present at the last observed step (the
    agents the single models' new-source detection uses), MC Dropout or Deep Ensemble as in
    :func:`run_clustered` (the same seeds per batch index)."""
    for mm in members or []:
        mm.eval()
    return _stack_present([
        _present_agents(cluster_from_outputs(_sampled_outputs(b, i, mc_model, passes, seed, members), k=k), b)
        for i, b in enumerate(batches)])


def _errors(loc, fs: FeatureSet, pi, target: str) -> np.ndarray:
    return agent_metrics(loc, fs.y, fs.y_valid, pi)[target]


def _cross_fit(base: dict, fs: FeatureSet, target: str, cfg: ErrorRegressorConfig, seed: int):
    """Seeded 2-fold cross-fitting over scenarios: each agent's prediction from the other half's MLP."""
    rng = np.random.default_rng(seed)
    fold_of_scene = np.empty(fs.num_scenes, np.int64)
    fold_of_scene[rng.permutation(fs.num_scenes)] = np.arange(fs.num_scenes) % 2
    fold = fold_of_scene[fs.scene]
    err = _errors(base["loc"], fs, base["pi"], target)
    pred = np.zeros(err.size)
    regs = []
    for f in (0, 1):
        fit_idx, pred_idx = np.flatnonzero(fold != f), np.flatnonzero(fold == f)
        if pred_idx.size == 0:
            continue
        if fit_idx.size < 2:
            raise EvaluationInputError(
                None,
                "error-regression cross-fitting needs evaluated agents in both "
                "halves of the data; pass --train-data",
            )
        reg = ErrorRegressor.fit(base["latent"][fit_idx], err[fit_idx], target, cfg)
        pred[pred_idx] = reg.predict(base["latent"][pred_idx])
        regs.append(reg)
    info = {
        "fit_on": "2-fold cross-fitting over the evaluation scenarios",
        "folds": 2,
        "fit_epochs": [len(r.history) for r in regs],
    }
    return pred, regs[0], info


def fit_error_regression(
    lm: LoadedModel, base: dict, fs: FeatureSet, train_fs: FeatureSet | None, target: str, seed: int
) -> tuple[np.ndarray, float, int, dict]:
    """Predicted error per evaluated agent, the MLP's timed seconds, its parameters, details."""
    cfg = ErrorRegressorConfig(seed=seed)
    if train_fs is not None:
        tr = run_single(lm, train_fs)
        err_tr = _errors(tr["loc"], train_fs, tr["pi"], target)
        reg = ErrorRegressor.fit(tr["latent"], err_tr, target, cfg)
        pred = reg.predict(base["latent"])
        info = {"fit_on": "train_data", "fit_agents": int(err_tr.size), "fit_epochs": len(reg.history)}
    else:
        pred, reg, info = _cross_fit(base, fs, target, cfg, seed)
    # time the MLP on every agent of every batch (what inference would do), on top of the model time
    reg.predict(base["latent_all"][0])
    t0 = time.perf_counter()
    for z in base["latent_all"]:
        reg.predict(z)
    sec = time.perf_counter() - t0 + base["seconds_latent"]
    return pred, sec, reg.num_parameters, info
