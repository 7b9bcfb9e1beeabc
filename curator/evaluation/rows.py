"""The rows of the table: every single model, its MC Dropout and Error Regression rows, and every
Deep Ensemble, run in the order of the ``models`` argument on shared feature sets."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from curator.evaluation.features import FeatureCache, FeatureSet
from curator.evaluation.inference import alt_signals, fit_error_regression, run_clustered, run_single
from curator.evaluation.inputs import ModelSpec
from curator.evaluation.request import EvaluationPlan


@dataclass
class RowData:
    name: str
    method: str
    spec: ModelSpec
    loc: np.ndarray  # [N, K, T, 2] agent frame
    pi: np.ndarray  # [N, K]
    u: np.ndarray  # [N]
    seconds: float
    parameters: int
    uncertainty: str
    alt_u: dict[str, np.ndarray] = field(default_factory=dict)
    latent: np.ndarray | None = None
    extra: dict = field(default_factory=dict)
    # clustered rows: their signals on every agent present at the last observed step (new-source AUROC)
    present_signals: dict[str, np.ndarray] | None = None


@dataclass
class RowSet:
    """The rows in table order, each with the feature set it was evaluated on (names made unique)."""

    log: Callable[[str], None]
    rows: list[RowData] = field(default_factory=list)
    features: dict[str, FeatureSet] = field(default_factory=dict)  # row name -> its feature set
    _used: set[str] = field(default_factory=set)

    def add(self, row: RowData, fs: FeatureSet) -> None:
        row.name = _unique(row.name, self._used)
        self.rows.append(row)
        self.features[row.name] = fs
        self.log(f"{row.name}: {row.seconds:.2f}s")


def _unique(name: str, used: set[str]) -> str:
    base, i = name, 2
    while name in used:
        name = f"{base} #{i}"
        i += 1
    used.add(name)
    return name


def clustered_row(
    name: str, method: str, spec: ModelSpec, res: dict, latent: np.ndarray | None, extra: dict
) -> RowData:
    """A row from ``run_clustered`` output (MC Dropout or Deep Ensemble: cluster variance as U)."""
    return RowData(
        name=name,
        method=method,
        spec=spec,
        loc=res["loc"],
        pi=res["pi"],
        u=res["u"],
        seconds=res["seconds"],
        parameters=spec.parameters,
        uncertainty="cluster variance",
        alt_u={"slot_variance": res["pass_var"]},
        latent=latent,
        extra=extra,
        present_signals=res["present"],
    )


def _model_row(spec: ModelSpec, base: dict) -> RowData:
    lm = spec.first
    return RowData(
        name=f"{lm.head} ({spec.label})",
        method="model",
        spec=spec,
        loc=base["loc"],
        pi=base["pi"],
        u=base["u"],
        seconds=base["seconds"],
        parameters=spec.parameters,
        uncertainty="u_agent",
        alt_u=alt_signals(lm, base),
        latent=base["latent"],
    )


def _error_regression_row(
    spec: ModelSpec, base: dict, fs: FeatureSet, train_fs: FeatureSet | None, target: str, seed: int
) -> RowData:
    pred, sec, n_mlp, info = fit_error_regression(spec.first, base, fs, train_fs, target, seed)
    return RowData(  # the model's predictions; only U (and the cost of the MLP) differ
        name=f"Error Regression {target} ({spec.label})",
        method="error-regression",
        spec=spec,
        loc=base["loc"],
        pi=base["pi"],
        u=pred,
        seconds=base["seconds"] + sec,
        parameters=spec.parameters + n_mlp,
        uncertainty=f"predicted {target}",
        extra={**info, "mlp_parameters": n_mlp, "target": target},
    )


def _single_rows(
    plan: EvaluationPlan, spec: ModelSpec, fs: FeatureSet, train: FeatureCache | None, out: RowSet
) -> None:
    req = plan.request
    base = run_single(spec.first, fs)
    out.add(_model_row(spec, base), fs)
    if "mc-dropout" in plan.names:
        res = run_clustered(
            fs, spec.num_modes, mc_model=spec.first.model, passes=req.mc_passes, seed=req.seed
        )
        out.add(
            clustered_row(
                f"MC Dropout N={req.mc_passes} ({spec.label})", "mc-dropout", spec, res,
                latent=None, extra={"passes": req.mc_passes},
            ),
            fs,
        )
    if "error-regression" in plan.names:
        train_fs = train.get(spec.feature_config) if train is not None else None
        out.add(_error_regression_row(spec, base, fs, train_fs, req.error_target, req.seed), fs)


def _ensemble_row(spec: ModelSpec, fs: FeatureSet) -> RowData:
    members = [m.model for m in spec.members]
    res = run_clustered(fs, spec.num_modes, members=members)
    return clustered_row(
        f"Deep Ensemble N={len(members)} {spec.head} ({spec.label})", "ensemble", spec, res,
        latent=res["latent"], extra={"members": [m.path for m in spec.members]},
    )


def run_rows(plan: EvaluationPlan, log: Callable[[str], None]) -> RowSet:
    """Every row of the plan, in order; features are built once per feature configuration."""
    features = FeatureCache(plan.scenarios, plan.request.batch_size)
    train = None
    if plan.train_scenarios is not None:
        train = FeatureCache(plan.train_scenarios, plan.request.batch_size)
    out = RowSet(log=log)
    for spec in plan.specs:
        fs = features.get(spec.feature_config)
        if fs.y.shape[0] != plan.num_agents:
            raise RuntimeError(
                f"evaluated agents from features ({fs.y.shape[0]}) != from scenarios ({plan.num_agents})"
            )
        if spec.kind == "single":
            _single_rows(plan, spec, fs, train, out)
        else:
            out.add(_ensemble_row(spec, fs), fs)
    return out
