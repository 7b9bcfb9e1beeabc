"""``curator evaluate``: the paper's comparison table for trained models and baselines.

Rows:
* every ``--model`` checkpoint (or run directory) is one row: its own K modes, mode probabilities
  and ``U_agent`` (``model.uncertainty``; Laplace heads give their aleatoric U);
* a run directory holding ``ensemble.json`` (``curator train --ensemble N``) is the **Deep
  Ensemble** row: the N members' N*K candidates clustered back to K modes, cluster variance = U
  (``model.sampling``);
* ``mc-dropout``: one **MC Dropout** row per single model (dropout on at inference, ``mc_passes``
  seeded passes, clustered like the ensemble);
* ``error-regression``: one **Error Regression** row per single model: an MLP on the model's frozen
  latent features predicting its error (``error_target``: minADE or wADE) fitted on ``train_data``,
  or, without it, by seeded 2-fold cross-fitting over the scenarios of ``data`` (each agent's
  uncertainty comes from the MLP fitted on the other half), ``model.error_regression``. Its
  predictions are the model's; only U differs;
* ``ensemble``: asks for the Deep Ensemble row; it requires an ensemble run directory among the
  models (an error otherwise).

Evaluated agents: scored (or focal) agents present at the last observed step with all future steps
valid; the same agents for every row. Columns: minADE, wADE, minFDE, wFDE, MR (REFERENCE 3;
best mode by FDE), minADE / wADE R-AUC of the row's U (random and oracle references in
metrics.json), ECE (15 bins), inference seconds per scenario, parameters. Timing: wall clock of the
model work (forward, uncertainty, clustering / MLP) on the same pre-built batches for every row,
after one untimed warm-up batch, with the torch thread count fixed for the whole run (recorded);
feature building and collation are shared by all rows and not timed.

All argument problems (missing paths, horizons that differ from the data, a corpus without
evaluable agents, a baseline without the models it needs, unknown names) raise
:class:`storage.errors.DataError` subclasses before any feature building or inference.

Outputs in ``out``: metrics.json, table.md, table.csv and PNG figures (``curator.plots``), written
to a staging folder first and moved in at the end (no half-written report).
"""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from curator.signal_report import new_source_detection, quality_markdown, quality_warning, row_quality
from model.checkpoint import REFERENCE_PREFIX, LoadedModel, load_model, resolve_checkpoint
from model.error_regression import TARGETS, ErrorRegressor, ErrorRegressorConfig, pool_latent
from model.features import Batch, FeatureConfig, build_features, collate
from model.hivt import count_parameters
from model.metrics import agent_metrics, aggregate, r_auc
from model.sampling import cluster_from_outputs, mc_dropout_outputs
from model.uncertainty import compute_uncertainty
from storage.errors import DataError, EmptyInputError, NotFoundError, ValueRangeError
from storage.scenario import Scenario
from storage.shards import atomic_write_bytes, atomic_write_json, iter_corpus
from storage.uri import json_safe

BASELINES = ("mc-dropout", "ensemble", "error-regression")
TABLE_COLUMNS = (
    "minADE",
    "wADE",
    "minFDE",
    "wFDE",
    "MR",
    "minADE R-AUC",
    "wADE R-AUC",
    "ECE",
    "time/scenario (s)",
    "parameters",
)
NUM_GALLERY = 4


class EvaluationInputError(DataError):
    """Arguments of ``evaluate`` that cannot work together (a baseline without its models, ...)."""


class HorizonMismatchError(DataError):
    """A checkpoint trained for another observed / future horizon than the data."""


# ------------------------------------------------------------------------------------------------
# argument checking (cheap; everything here runs before any heavy work)
# ------------------------------------------------------------------------------------------------
@dataclass
class _Spec:
    path: Path
    label: str
    kind: str  # "single" | "ensemble"
    members: list[LoadedModel]

    @property
    def first(self) -> LoadedModel:
        return self.members[0]

    @property
    def head(self) -> str:
        return self.first.head

    @property
    def horizon(self) -> tuple[int, int]:
        c = self.first.model_config
        return c.num_observed, c.num_future

    @property
    def num_modes(self) -> int:
        return self.first.model_config.num_modes

    @property
    def feature_config(self) -> FeatureConfig:
        return self.first.feature_config

    @property
    def parameters(self) -> int:
        return sum(count_parameters(m.model) for m in self.members)


def _label(path: Path) -> str:
    path = Path(path)
    if path.is_dir() or path.name == "model.pt":
        return (path if path.is_dir() else path.parent).name or str(path)
    return path.stem


def parse_baselines(baselines: Sequence[str] | str | None) -> list[str]:
    """``["mc-dropout,ensemble"]``, ``"mc-dropout, ensemble"`` or a list -> validated, unique names."""
    if baselines is None:
        return []
    items = [baselines] if isinstance(baselines, str) else list(baselines)
    names: list[str] = []
    for it in items:
        for name in str(it).split(","):
            name = name.strip().lower()
            if not name:
                continue
            if name not in BASELINES:
                raise EvaluationInputError(
                    None, f"unknown baseline {name!r}; choose from {', '.join(BASELINES)}", "baselines"
                )
            if name not in names:
                names.append(name)
    return names


def _load_spec(path: Path) -> _Spec:
    label = _label(path) if not str(path).startswith(REFERENCE_PREFIX) else str(path)
    path = resolve_checkpoint(path)
    if not path.exists():
        raise NotFoundError(path, "model checkpoint or run directory does not exist")
    ens_file = path / "ensemble.json" if path.is_dir() else None
    if ens_file is not None and ens_file.exists():
        try:
            info = json.loads(ens_file.read_text())
            members = [path / m for m in info["members"]]
        except (ValueError, KeyError, TypeError) as exc:
            raise DataError(ens_file, f"not a readable ensemble description ({exc})") from None
        if not members:
            raise EvaluationInputError(ens_file, "ensemble has no members")
        lms = []
        for m in members:
            if not m.exists():
                raise NotFoundError(m, f"ensemble member listed in {ens_file} does not exist")
            lms.append(load_model(m))
        first = lms[0]
        for m, lm in zip(members[1:], lms[1:]):
            mc, fc = lm.model_config, first.model_config
            if (mc.num_observed, mc.num_future, mc.num_modes) != (
                fc.num_observed,
                fc.num_future,
                fc.num_modes,
            ):
                raise EvaluationInputError(m, "ensemble members differ in horizon or number of modes")
            if asdict(lm.feature_config) != asdict(first.feature_config):
                raise EvaluationInputError(
                    m, "ensemble members differ in feature configuration (agent frames would not agree)"
                )
        return _Spec(path=path, label=label, kind="ensemble", members=lms)
    return _Spec(path=path, label=label, kind="single", members=[load_model(path)])


def _read_corpus(path: Path, what: str) -> list[Scenario]:
    path = Path(path)
    if not path.exists():
        raise NotFoundError(path, f"{what} corpus does not exist")
    scenarios = list(iter_corpus(path))
    if not scenarios:
        raise EmptyInputError(path, f"{what} corpus holds no scenarios")
    h = (scenarios[0].num_observed, scenarios[0].num_future)
    for s in scenarios:
        if (s.num_observed, s.num_future) != h:
            raise ValueRangeError(
                path,
                f"scenarios differ in horizon: {s.scenario_id} has "
                f"{s.num_observed}+{s.num_future}, {scenarios[0].scenario_id} {h[0]}+{h[1]}",
            )
    return scenarios


def evaluable_mask(scn: Scenario) -> np.ndarray:
    """bool [N]: scored/focal agents present at the last observed step with a fully valid future."""
    obs = scn.num_observed
    return scn.scored_mask & scn.valid[:, obs - 1] & scn.valid[:, obs:].all(axis=1)


def _check_corpus(path: Path, scenarios: list[Scenario], specs: list[_Spec], what: str) -> int:
    obs, fut = scenarios[0].num_observed, scenarios[0].num_future
    for sp in specs:
        if sp.horizon != (obs, fut):
            raise HorizonMismatchError(
                sp.path,
                f"checkpoint horizon {sp.horizon[0]}+{sp.horizon[1]} steps does not "
                f"match the {what} corpus {path} ({obs}+{fut})",
            )
    n = int(sum(evaluable_mask(s).sum() for s in scenarios))
    if n == 0:
        raise EmptyInputError(
            path, f"{what} corpus has no scored agents with a full valid future to evaluate"
        )
    return n


# ------------------------------------------------------------------------------------------------
# features and batches (built once per feature configuration, shared by all rows)
# ------------------------------------------------------------------------------------------------
@dataclass
class _FeatureSet:
    batches: list[Batch]
    masks: list[torch.Tensor]  # evaluated agents per batch
    scene: np.ndarray  # [N] global scenario index of each evaluated agent
    agent_row: np.ndarray  # [N] row in its Scenario
    y: np.ndarray  # [N, T, 2] agent frame
    y_valid: np.ndarray  # [N, T]
    theta: np.ndarray  # [N] frame parameters (world transform)
    anchor: np.ndarray  # [N, 2]
    origin: np.ndarray  # [N, 2]
    rotation: np.ndarray  # [N]
    num_scenes: int
    batch_scene_offset: list[int] = field(default_factory=list)


def _feature_set(scenarios: list[Scenario], fcfg: FeatureConfig, batch_size: int) -> _FeatureSet:
    batches, masks = [], []
    cols: dict[str, list] = {
        k: [] for k in ("scene", "agent_row", "y", "y_valid", "theta", "anchor", "origin", "rotation")
    }
    offsets = []
    for start in range(0, len(scenarios), batch_size):
        chunk = scenarios[start : start + batch_size]
        b = collate([build_features(s, fcfg) for s in chunk])
        m = b.scored & b.y_valid.all(-1)
        batches.append(b)
        masks.append(m)
        offsets.append(start)
        bi = b.batch[m].numpy()
        cols["scene"].append(bi + start)
        cols["agent_row"].append(b.agent_index[m].numpy())
        cols["y"].append(b.y[m].numpy())
        cols["y_valid"].append(b.y_valid[m].numpy())
        cols["theta"].append(b.theta[m].numpy().astype(np.float64))
        cols["anchor"].append(b.anchor[m].numpy().astype(np.float64))
        cols["origin"].append(b.origin.numpy()[bi])
        cols["rotation"].append(b.rotation.numpy()[bi])
    cat = {k: np.concatenate(v) for k, v in cols.items()}
    return _FeatureSet(
        batches=batches, masks=masks, num_scenes=len(scenarios), batch_scene_offset=offsets, **cat
    )


def _fcfg_key(fcfg: FeatureConfig) -> str:
    return json.dumps(asdict(fcfg), sort_keys=True)


def _rotate(v: np.ndarray, ang: np.ndarray) -> np.ndarray:
    c, s = np.cos(ang), np.sin(ang)
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)


def _to_world(loc: np.ndarray, fs: _FeatureSet, idx: np.ndarray) -> np.ndarray:
    """Agent-frame ``[n, K, T, 2]`` of evaluated agents ``idx`` -> world (as ``features.to_world``)."""
    loc = np.asarray(loc, np.float64)
    scene = _rotate(loc, fs.theta[idx][:, None, None]) + fs.anchor[idx][:, None, None, :]
    return _rotate(scene, fs.rotation[idx][:, None, None]) + fs.origin[idx][:, None, None, :]


# ------------------------------------------------------------------------------------------------
# running the rows
# ------------------------------------------------------------------------------------------------
@dataclass
class _RowData:
    name: str
    method: str
    spec: _Spec
    loc: np.ndarray  # [N, K, T, 2] agent frame
    pi: np.ndarray  # [N, K]
    u: np.ndarray  # [N]
    seconds: float
    parameters: int
    uncertainty: str
    alt_u: dict[str, np.ndarray] = field(default_factory=dict)
    latent: np.ndarray | None = None
    extra: dict = field(default_factory=dict)


def _clustered_row(
    name: str, method: str, spec: _Spec, res: dict, latent: np.ndarray | None, extra: dict
) -> _RowData:
    """A row from ``_run_clustered`` output (MC Dropout or Deep Ensemble: cluster variance as U)."""
    return _RowData(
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
    )


@torch.no_grad()
def _run_single(lm: LoadedModel, fs: _FeatureSet) -> dict:
    """Forward + uncertainty per batch (timed), latent features (timed separately)."""
    model = lm.model
    model.eval()
    compute_uncertainty(model(fs.batches[0]))  # warm-up, untimed
    loc, pi, u, up, lat, lat_all = [], [], [], [], [], []
    parts: dict[str, list[np.ndarray]] = {"aleatoric": [], "epistemic": [], "u_cls": []}
    sec, sec_latent = 0.0, 0.0
    for b, m in zip(fs.batches, fs.masks):
        t0 = time.perf_counter()
        local, glob = model.encode(b)
        out = model.decode(b, local, glob)  # == model(b)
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


def _alt_signals(lm: LoadedModel, base: dict) -> dict[str, np.ndarray]:
    """The single model's other per-agent signals: U's parts, and novelty when the model has a density."""
    alt = {"u_agent_prob": base["u_prob"], **base["parts"]}
    if lm.novelty is not None:
        alt["novelty"] = lm.novelty.novelty(base["latent"])
    return alt


def _sampled_outputs(b: Batch, i: int, mc_model, passes: int, seed: int, members) -> list:
    if mc_model is not None:
        return mc_dropout_outputs(mc_model, b, passes, seed=seed + i)
    return [m(b) for m in members]


@torch.no_grad()
def _run_clustered(
    fs: _FeatureSet, k: int, mc_model=None, passes: int = 5, seed: int = 0, members: Sequence | None = None
) -> dict:
    """MC Dropout (``mc_model``, ``passes``; masks seeded by ``seed`` + batch index) or Deep
    Ensemble (``members``) outputs + k-means clustering per batch (timed). For ensembles the
    latent features of member 0 are kept too (untimed), for the t-SNE."""
    for mm in members or []:
        mm.eval()
    cluster_from_outputs(_sampled_outputs(fs.batches[0], 0, mc_model, passes, seed, members), k=k)  # warm-up
    loc, pi, u, pv, lat = [], [], [], [], []
    sec = 0.0
    for i, (b, m) in enumerate(zip(fs.batches, fs.masks)):
        t0 = time.perf_counter()
        res = cluster_from_outputs(_sampled_outputs(b, i, mc_model, passes, seed, members), k=k)
        sec += time.perf_counter() - t0
        loc.append(res.loc[m].numpy())
        pi.append(res.pi[m].numpy())
        u.append(res.u_agent[m].numpy())
        pv.append(res.pass_var[m].numpy())
        if members:
            local, glob = members[0].encode(b)
            lat.append(pool_latent(local, glob, members[0].decoder(local, glob).pi)[m].numpy())
    return {
        "loc": np.concatenate(loc),
        "pi": np.concatenate(pi),
        "u": np.concatenate(u).astype(np.float64),
        "pass_var": np.concatenate(pv).astype(np.float64),
        "seconds": sec,
        "latent": np.concatenate(lat) if lat else None,
    }


def _errors(loc, fs: _FeatureSet, pi, target: str) -> np.ndarray:
    return agent_metrics(loc, fs.y, fs.y_valid, pi)[target]


def _fit_error_regression(
    lm: LoadedModel, base: dict, fs: _FeatureSet, train_fs: _FeatureSet | None, target: str, seed: int
) -> tuple[np.ndarray, float, int, dict]:
    """Predicted error per evaluated agent, the MLP's timed seconds, its parameters, details."""
    cfg = ErrorRegressorConfig(seed=seed)
    if train_fs is not None:
        tr = _run_single(lm, train_fs)
        err_tr = _errors(tr["loc"], train_fs, tr["pi"], target)
        reg = ErrorRegressor.fit(tr["latent"], err_tr, target, cfg)
        pred = reg.predict(base["latent"])
        info = {"fit_on": "train_data", "fit_agents": int(err_tr.size), "fit_epochs": len(reg.history)}
        regs = [reg]
    else:  # seeded 2-fold cross-fitting over scenarios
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
        reg = regs[0]
        info = {
            "fit_on": "2-fold cross-fitting over the evaluation scenarios",
            "folds": 2,
            "fit_epochs": [len(r.history) for r in regs],
        }
    # time the MLP on every agent of every batch (what inference would do), on top of the model time
    reg.predict(base["latent_all"][0])
    t0 = time.perf_counter()
    for z in base["latent_all"]:
        reg.predict(z)
    sec = time.perf_counter() - t0 + base["seconds_latent"]
    return pred, sec, reg.num_parameters, info


# ------------------------------------------------------------------------------------------------
# the report
# ------------------------------------------------------------------------------------------------
def _fmt_params(n: int) -> str:
    return f"{n / 1e6:.2f}M" if n >= 1e6 else f"{n / 1e3:.1f}K" if n >= 1e3 else str(n)


def _table_rows(rows: list[dict]) -> list[list[str]]:
    out = []
    for r in rows:
        out.append(
            [
                r["name"],
                f"{r['minADE']:.3f}",
                f"{r['wADE']:.3f}",
                f"{r['minFDE']:.3f}",
                f"{r['wFDE']:.3f}",
                f"{r['MR']:.3f}",
                f"{r['minADE_RAUC']:.3f}",
                f"{r['wADE_RAUC']:.3f}",
                f"{r['ECE']:.3f}",
                f"{r['time_per_scenario_s']:.2e}",
                _fmt_params(r["parameters"]),
            ]
        )
    return out


def _markdown(report: dict) -> str:
    rows = report["rows"]
    head = ["method", *TABLE_COLUMNS]
    lines = [
        f"# Evaluation: {report['data']}",
        "",
        (
            f"{report['num_agents']} evaluated agents (scored, full future) in {report['num_scenarios']} "
            f"scenarios; torch threads {report['threads']}, batch {report['batch_size']}, "
            f"seed {report['seed']}."
        ),
        "",
        "| " + " | ".join(head) + " |",
        "|" + "|".join(["---"] + ["---:"] * len(TABLE_COLUMNS)) + "|",
    ]
    lines += ["| " + " | ".join(r) + " |" for r in _table_rows(rows)]
    lines += [
        "",
        "R-AUC references (same errors as the row): random = mean error / 2, oracle = uncertainty = error.",
        "",
        "| method | uncertainty | minADE R-AUC (random / oracle) | wADE R-AUC (random / oracle) |",
        "|---|---|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['name']} | {r['uncertainty']} | {r['minADE_RAUC']:.3f} ({r['minADE_RAUC_random']:.3f} / "
            f"{r['minADE_RAUC_oracle']:.3f}) | {r['wADE_RAUC']:.3f} ({r['wADE_RAUC_random']:.3f} / "
            f"{r['wADE_RAUC_oracle']:.3f}) |"
        )
    lines += quality_markdown(rows)
    if report.get("plots"):
        lines += ["", "Figures: " + ", ".join(f"[{p}]({p})" for p in report["plots"])]
    return "\n".join(lines) + "\n"


def _csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    keys = [
        "minADE",
        "wADE",
        "minFDE",
        "wFDE",
        "MR",
        "minADE_RAUC",
        "wADE_RAUC",
        "ECE",
        "time_per_scenario_s",
        "parameters",
        "minADE_RAUC_random",
        "minADE_RAUC_oracle",
        "wADE_RAUC_random",
        "wADE_RAUC_oracle",
        "brier_minFDE",
        "agents",
        "method",
        "head",
        "num_modes",
    ]
    w.writerow(["name", *keys])
    for r in rows:
        w.writerow([r["name"], *[r[k] for k in keys]])
    return buf.getvalue()


def _primary(rows: list[_RowData]) -> _RowData:
    for pred in (
        lambda r: r.method == "model" and r.spec.head == "evidential",
        lambda r: r.method == "model",
        lambda r: r.latent is not None,
    ):
        for r in rows:
            if pred(r):
                return r
    return rows[0]


def _gallery_entries(
    row: _RowData, order: np.ndarray, fs: _FeatureSet, scenarios: list[Scenario], err: np.ndarray, what: str
) -> list:
    from curator.plots import _percentile_rank

    entries, seen, seen_tracks = [], set(), set()
    pct = _percentile_rank(row.u)
    for i in order:
        s = int(fs.scene[i])
        # one panel per scene and per track: overlapping ETH/UCY windows (stride 0.4 s) would
        # otherwise show the same pedestrian several times
        track = (scenarios[s].source, scenarios[s].city, str(scenarios[s].track_ids[int(fs.agent_row[i])]))
        if s in seen or track in seen_tracks:
            continue
        seen.add(s)
        seen_tracks.add(track)
        idx = np.flatnonzero(fs.scene == s)
        pred = {
            "agent_index": fs.agent_row[idx],
            "modes": _to_world(row.loc[idx], fs, idx),
            "probs": row.pi[idx],
            "uncertainty": row.u[idx],
            "error": err[idx],
        }
        scn = scenarios[s]
        a = int(fs.agent_row[i])
        caption = (
            f"{what} #{len(entries) + 1}: {scn.scenario_id} / {scn.track_ids[a]} - U {row.u[i]:.3g} "
            f"(pct {pct[i]:.0f}), minADE {err[i]:.2f} m"
        )
        entries.append((scn, pred, a, caption))
        if len(entries) == NUM_GALLERY:
            break
    return entries


def _make_plots(
    rows: list[_RowData],
    fs_by_row: dict[str, _FeatureSet],
    scenarios: list[Scenario],
    staging: Path,
    seed: int,
) -> list[str]:
    from curator import plots

    files = []
    prim = _primary(rows)
    fs = fs_by_row[prim.name]
    m = agent_metrics(prim.loc, fs.y, fs.y_valid, prim.pi)
    err = m["minADE"]
    err_max = float(np.quantile(err, 0.99)) if err.size else 1.0
    for fname, order, what in (
        ("trajectories_uncertain.png", np.argsort(-prim.u, kind="stable"), "most uncertain"),
        ("trajectories_error.png", np.argsort(-err, kind="stable"), "highest error"),
    ):
        entries = _gallery_entries(prim, order, fs, scenarios, err, what)
        plots.plot_agent_gallery(entries, staging / fname, f"{prim.name}: {what} agents", prim.u, err_max)
        files.append(fname)
    lat_row = prim if prim.latent is not None else next((r for r in rows if r.latent is not None), None)
    if lat_row is not None:
        plots.plot_tsne(
            lat_row.latent,
            lat_row.u,
            staging / "tsne.png",
            seed=seed,
            title=f"t-SNE of latent features, {lat_row.name}",
        )
        files.append("tsne.png")
    methods, rel = {}, {}
    for r in rows:
        fr = fs_by_row[r.name]
        mm = agent_metrics(r.loc, fr.y, fr.y_valid, r.pi)
        methods[r.name] = {"minADE": mm["minADE"], "wADE": mm["wADE"], "uncertainty": r.u}
        if r.method != "error-regression":  # it shares its model's probabilities (same curve)
            rel[r.name] = {"confidence": mm["confidence"], "correct": mm["correct"]}
    plots.plot_rejection_curves(methods, staging / "rejection_curves.png")
    plots.plot_reliability(rel, staging / "reliability.png")
    files += ["rejection_curves.png", "reliability.png"]
    return files


def _unique(name: str, used: set[str]) -> str:
    base, i = name, 2
    while name in used:
        name = f"{base} #{i}"
        i += 1
    used.add(name)
    return name


def evaluate(
    data: Path,
    models: list[Path],
    baselines: list[str] | str | None,
    train_data: Path | None,
    out: Path,
    mc_passes: int = 5,
    error_target: str = "minADE",
    seed: int = 0,
    batch_size: int = 32,
    threads: int | None = None,
    plots: bool = True,
    progress: bool = False,
    ood_data: Path | None = None,
) -> dict:
    """Evaluate ``models`` (+ ``baselines``) on corpus ``data``; write the report into ``out``.

    Args:
        data: corpus directory (or shard) to evaluate on.
        models: checkpoints / run directories; an ensemble run directory is the Deep Ensemble row.
        baselines: names from ``BASELINES`` (a list, or comma-separated strings as the CLI passes).
        train_data: corpus to fit Error Regression on (None: 2-fold cross-fitting over ``data``).
        out: report directory (created; metrics.json, table.md, table.csv, PNGs).
        mc_passes: MC Dropout passes N (>= 2).
        error_target: Error Regression target, ``"minADE"`` or ``"wADE"``.
        seed: seeds MC Dropout masks, the Error Regression MLP / split and the t-SNE.
        batch_size: scenes per batch (the same batches for every row).
        threads: torch intra-op threads during the run (None: keep the current setting); recorded.
        plots: write the figures.
        progress: print one line per row to stderr.
        ood_data: a corpus from another source: every single model's signals (U and its parts,
            novelty) get the AUROC for telling its agents from the evaluation set's.
    Returns:
        the metrics.json content (plus ``"out"``).
    """
    t_start = time.perf_counter()
    # -- 1. arguments: all checks before heavy work
    names = parse_baselines(baselines)
    if error_target not in TARGETS:
        raise EvaluationInputError(
            None, f"error target must be one of {', '.join(TARGETS)}, got {error_target!r}", "error_target"
        )
    if int(mc_passes) < 2:
        raise EvaluationInputError(None, f"MC Dropout needs at least 2 passes, got {mc_passes}", "mc_passes")
    if int(batch_size) < 1:
        raise EvaluationInputError(None, f"batch size must be >= 1, got {batch_size}", "batch_size")
    if out is None:
        raise EvaluationInputError(None, "no output directory given", "out")
    models = [Path(m) for m in (models or [])]
    if not models:
        raise EvaluationInputError(None, "no model to evaluate (give at least one --model)", "model")
    data = Path(data)
    if not data.exists():
        raise NotFoundError(data, "evaluation corpus does not exist")
    if train_data is not None and not Path(train_data).exists():
        raise NotFoundError(train_data, "training corpus for error-regression does not exist")
    if ood_data is not None and not Path(ood_data).exists():
        raise NotFoundError(ood_data, "new-source corpus (--ood-data) does not exist")
    specs = [_load_spec(p) for p in models]
    singles = [s for s in specs if s.kind == "single"]
    ensembles = [s for s in specs if s.kind == "ensemble"]
    if "ensemble" in names and not ensembles:
        raise EvaluationInputError(
            None,
            "the ensemble baseline needs an ensemble run directory among --model "
            "(one with ensemble.json, from `curator train --ensemble N`)",
            "baselines",
        )
    for b in ("mc-dropout", "error-regression"):
        if b in names and not singles:
            raise EvaluationInputError(
                None,
                f"the {b} baseline needs at least one single-model checkpoint among "
                f"--model (ensemble directories do not count)",
                "baselines",
            )
    if "mc-dropout" in names:
        for s in singles:
            if s.first.model_config.dropout <= 0:
                raise EvaluationInputError(
                    s.path, "model has dropout 0: MC Dropout passes would be identical"
                )
    if train_data is not None and "error-regression" not in names:
        train_data = None  # not needed
    scenarios = _read_corpus(data, "evaluation")
    n_eval = _check_corpus(data, scenarios, specs, "evaluation")
    train_scenarios = None
    if "error-regression" in names:
        if train_data is not None:
            train_scenarios = _read_corpus(Path(train_data), "training")
            _check_corpus(Path(train_data), train_scenarios, singles, "training")
        elif sum(1 for s in scenarios if evaluable_mask(s).any()) < 2:
            raise EvaluationInputError(
                data,
                "error-regression without --train-data cross-fits over the scenarios and "
                "needs at least 2 scenarios with evaluated agents",
            )
    ood_scenarios = None
    if ood_data is not None:
        ood_scenarios = _read_corpus(Path(ood_data), "new-source")
        _check_corpus(Path(ood_data), ood_scenarios, singles, "new-source")
    out = Path(out)

    # -- 2. heavy work
    prev_threads = torch.get_num_threads()
    if threads:
        torch.set_num_threads(int(threads))
    used_threads = torch.get_num_threads()
    try:
        fsets: dict[str, _FeatureSet] = {}
        train_fsets: dict[str, _FeatureSet] = {}

        def fs_for(spec: _Spec) -> _FeatureSet:
            key = _fcfg_key(spec.feature_config)
            if key not in fsets:
                fsets[key] = _feature_set(scenarios, spec.feature_config, batch_size)
            return fsets[key]

        rows: list[_RowData] = []
        fs_by_row: dict[str, _FeatureSet] = {}
        used: set[str] = set()

        def log(msg: str) -> None:
            if progress:
                print(f"[evaluate {time.perf_counter() - t_start:7.1f}s] {msg}", file=sys.stderr, flush=True)

        def add(row: _RowData, fs: _FeatureSet) -> None:
            row.name = _unique(row.name, used)
            rows.append(row)
            fs_by_row[row.name] = fs
            log(f"{row.name}: {row.seconds:.2f}s")

        for spec in specs:
            fs = fs_for(spec)
            if fs.y.shape[0] != n_eval:
                raise RuntimeError(
                    f"evaluated agents from features ({fs.y.shape[0]}) != from scenarios ({n_eval})"
                )
            if spec.kind == "single":
                lm = spec.first
                base = _run_single(lm, fs)
                add(
                    _RowData(
                        name=f"{lm.head} ({spec.label})",
                        method="model",
                        spec=spec,
                        loc=base["loc"],
                        pi=base["pi"],
                        u=base["u"],
                        seconds=base["seconds"],
                        parameters=spec.parameters,
                        uncertainty="u_agent",
                        alt_u=_alt_signals(lm, base),
                        latent=base["latent"],
                    ),
                    fs,
                )
                if "mc-dropout" in names:
                    res = _run_clustered(fs, spec.num_modes, mc_model=lm.model, passes=mc_passes, seed=seed)
                    add(
                        _clustered_row(
                            f"MC Dropout N={mc_passes} ({spec.label})", "mc-dropout", spec, res,
                            latent=None, extra={"passes": mc_passes},
                        ),
                        fs,
                    )
                if "error-regression" in names:
                    tfs = None
                    if train_scenarios is not None:
                        key = _fcfg_key(spec.feature_config)
                        if key not in train_fsets:
                            train_fsets[key] = _feature_set(train_scenarios, spec.feature_config, batch_size)
                        tfs = train_fsets[key]
                    pred, sec, n_mlp, info = _fit_error_regression(lm, base, fs, tfs, error_target, seed)
                    add(
                        _RowData(  # the model's predictions; only U (and the cost of the MLP) differ
                            name=f"Error Regression {error_target} ({spec.label})",
                            method="error-regression",
                            spec=spec,
                            loc=base["loc"],
                            pi=base["pi"],
                            u=pred,
                            seconds=base["seconds"] + sec,
                            parameters=spec.parameters + n_mlp,
                            uncertainty=f"predicted {error_target}",
                            extra={**info, "mlp_parameters": n_mlp, "target": error_target},
                        ),
                        fs,
                    )
            else:
                members = [m.model for m in spec.members]
                res = _run_clustered(fs, spec.num_modes, members=members)
                add(
                    _clustered_row(
                        f"Deep Ensemble N={len(members)} {spec.head} ({spec.label})", "ensemble", spec, res,
                        latent=res["latent"], extra={"members": [m.path for m in spec.members]},
                    ),
                    fs,
                )

        # -- 3. metrics
        report_rows = []
        for r in rows:
            fs = fs_by_row[r.name]
            per = agent_metrics(r.loc, fs.y, fs.y_valid, r.pi)
            agg = aggregate(per, r.u)
            alt = {}
            for k, v in r.alt_u.items():
                alt[k] = {"minADE_RAUC": r_auc(per["minADE"], v), "wADE_RAUC": r_auc(per["wADE"], v)}
            quality = row_quality({r.uncertainty: r.u, **r.alt_u}, per["minADE"], per["minFDE"], fs.scene)
            signal_extra = {"u_quality": quality, "u_warning": quality_warning(quality, r.uncertainty),
                            "spearman_minADE": quality[r.uncertainty]["spearman_minADE"],
                            "gap_closure_minADE": quality[r.uncertainty]["gap_closure_minADE"]}
            if ood_scenarios is not None and r.method == "model":
                log(f"{r.name}: new-source detection on {ood_data}")
                signal_extra["new_source"] = new_source_detection(r.spec.first, scenarios, ood_scenarios, batch_size)
            report_rows.append(
                {
                    "name": r.name,
                    "method": r.method,
                    "head": r.spec.head,
                    "num_modes": int(r.loc.shape[1]),
                    "models": [m.path for m in r.spec.members],
                    **agg,
                    "time_per_scenario_s": r.seconds / max(fs.num_scenes, 1),
                    "seconds_total": r.seconds,
                    "parameters": int(r.parameters),
                    "uncertainty": r.uncertainty,
                    "alt_uncertainty": alt,
                    **signal_extra,
                    **r.extra,
                }
            )
        report = {
            "data": str(data),
            "num_scenarios": len(scenarios),
            "num_agents": n_eval,
            "evaluated_agents": "scored/focal agents present at the last observed step with a fully valid "
            "future",
            "threads": used_threads,
            "batch_size": batch_size,
            "seed": seed,
            "mc_passes": mc_passes,
            "error_target": error_target,
            "baselines": names,
            "train_data": str(train_data) if train_data else None,
            "ood_data": str(ood_data) if ood_data else None,
            "ece_bins": 15,
            "rows": report_rows,
        }

        # -- 4. write (staging folder, then move in)
        out.mkdir(parents=True, exist_ok=True)
        umask = os.umask(0)
        os.umask(umask)
        staging = out / f".partial-{os.getpid()}"
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir()
        try:
            report["plots"] = _make_plots(rows, fs_by_row, scenarios, staging, seed) if plots else []
            report["seconds"] = round(time.perf_counter() - t_start, 2)
            atomic_write_json(staging / "metrics.json", json_safe(report))
            atomic_write_bytes(staging / "table.md", _markdown(report).encode())
            atomic_write_bytes(staging / "table.csv", _csv(report_rows).encode())
            for f in sorted(staging.iterdir()):
                os.chmod(f, 0o666 & ~umask)  # temp-file writers create 0600 files
                os.replace(f, out / f.name)
        finally:
            shutil.rmtree(staging, ignore_errors=True)
    finally:
        torch.set_num_threads(prev_threads)
    report["out"] = str(out)
    return report


__all__ = [
    "BASELINES",
    "EvaluationInputError",
    "HorizonMismatchError",
    "evaluable_mask",
    "evaluate",
    "parse_baselines",
]
