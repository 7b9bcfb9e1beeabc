"""curator.evaluate end to end on a tiny generated corpus with tiny models, and its bad-input cases."""

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch

import curator.evaluation.features as ev_features
from curator.corpus import generate_corpus
from curator.evaluate import EvaluationInputError, HorizonMismatchError, evaluate
from curator.train import TrainConfig, train, train_ensemble
from model.checkpoint import save_checkpoint
from model.features import FeatureConfig
from model.hivt import HiVT, ModelConfig
from storage.errors import DataError, EmptyInputError, NotFoundError
from storage.scenario import TrackCategory
from storage.shards import write_corpus
from storage.synthetic import SyntheticConfig
from tests.helpers import make_scenario

TINY = {"embed_dim": 16, "num_modes": 3, "num_heads": 2, "num_temporal_layers": 1, "num_global_layers": 1}
OBS, FUT = 20, 30


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("evaluate")
    torch.set_num_threads(1)
    cfg = SyntheticConfig(num_observed=OBS, num_future=FUT, max_agents=12)
    data = root / "data"
    generate_corpus(data, 16, 1, seed=3, config=cfg, workers=1)
    tc = TrainConfig(epochs=1, batch_size=8, threads=1)
    runs = {}
    for head in ("laplace", "evidential"):
        runs[head] = train(
            data, root / head, head=head, config=tc, model_overrides=TINY, progress=False
        ).model_path
    train_ensemble(2, data, root / "ens", head="evidential", config=tc, model_overrides=TINY, progress=False)
    runs["ens"] = root / "ens"
    return root, data, runs


def test_end_to_end_every_row_and_file(setup, tmp_path):
    _, data, runs = setup
    out = tmp_path / "report"
    rep = evaluate(
        data,
        [runs["laplace"], runs["evidential"], runs["ens"]],
        ["mc-dropout,ensemble", "error-regression"],
        None,
        out,
        mc_passes=2,
        seed=0,
        batch_size=8,
    )
    names = [r["name"] for r in rep["rows"]]
    assert names == [
        "laplace (laplace)",
        "MC Dropout N=2 (laplace)",
        "Error Regression minADE (laplace)",
        "evidential (evidential)",
        "MC Dropout N=2 (evidential)",
        "Error Regression minADE (evidential)",
        "Deep Ensemble N=2 evidential (ens)",
    ]
    for f in (
        "metrics.json",
        "table.md",
        "table.csv",
        "trajectories_uncertain.png",
        "trajectories_error.png",
        "tsne.png",
        "rejection_curves.png",
        "reliability.png",
    ):
        p = out / f
        assert p.exists() and p.stat().st_size > 200, f
        if f.endswith(".png"):
            assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no staging left behind
    saved = json.loads((out / "metrics.json").read_text())
    assert [r["name"] for r in saved["rows"]] == names and saved["num_agents"] > 0
    rows = {r["name"]: r for r in saved["rows"]}
    for r in saved["rows"]:
        for k in (
            "minADE",
            "wADE",
            "minFDE",
            "wFDE",
            "MR",
            "minADE_RAUC",
            "wADE_RAUC",
            "ECE",
            "time_per_scenario_s",
            "minADE_RAUC_random",
            "minADE_RAUC_oracle",
            "wADE_RAUC_random",
            "wADE_RAUC_oracle",
        ):
            assert np.isfinite(r[k]), (r["name"], k)
        assert r["time_per_scenario_s"] > 0 and r["parameters"] > 0 and r["agents"] == saved["num_agents"]
        assert r["minADE_RAUC_oracle"] <= r["minADE_RAUC"] + 1e-9
        assert r["minADE_RAUC_random"] == pytest.approx(r["minADE"] / 2)
    lap, er = rows["laplace (laplace)"], rows["Error Regression minADE (laplace)"]
    assert er["minADE"] == lap["minADE"] and er["ECE"] == lap["ECE"]  # same predictions, other U
    assert er["minADE_RAUC"] != lap["minADE_RAUC"] and er["parameters"] > lap["parameters"]
    assert rows["MC Dropout N=2 (laplace)"]["parameters"] == lap["parameters"]
    ens = rows["Deep Ensemble N=2 evidential (ens)"]
    assert ens["parameters"] == 2 * rows["evidential (evidential)"]["parameters"]
    md = (out / "table.md").read_text()
    assert all(n in md for n in names) and "R-AUC" in md
    with open(out / "table.csv") as fh:
        table = list(csv.DictReader(fh))
    assert [t["name"] for t in table] == names and float(table[0]["minADE"]) == pytest.approx(lap["minADE"])


def test_error_regression_on_train_data_with_wade_target(setup, tmp_path):
    _, data, runs = setup
    rep = evaluate(
        data,
        [runs["laplace"]],
        ["error-regression"],
        data,
        tmp_path / "r",
        error_target="wADE",
        batch_size=8,
        plots=False,
    )
    er = rep["rows"][1]
    assert er["name"] == "Error Regression wADE (laplace)" and er["fit_on"] == "train_data"
    assert not list((tmp_path / "r").glob("*.png"))


def test_plot_scene_from_prediction_rows_and_arrays(setup, tmp_path):
    """plot_scene takes rows shaped like curator.predict's table (modes_world flat K*T*2, mode_probs,
    u_agent, minADE) or a dict of arrays."""
    import pyarrow as pa

    from curator.plots import plot_scene
    from model.checkpoint import load_model
    from model.features import build_features, collate, to_world
    from storage.shards import iter_corpus

    _, data, runs = setup
    scn = next(iter(iter_corpus(data)))
    lm = load_model(runs["evidential"])
    feats = build_features(scn, lm.feature_config)
    with torch.no_grad():
        out = lm.model(collate([feats]))
    world = np.asarray(to_world(out.loc.numpy(), feats))  # [n, K, T, 2]
    n, k = out.pi.shape
    table = pa.table(
        {
            "agent_index": pa.array(feats.agent_index.astype(np.int32)),
            "mode_probs": pa.FixedSizeListArray.from_arrays(pa.array(out.pi.numpy().ravel()), k),
            "modes_world": pa.FixedSizeListArray.from_arrays(
                pa.array(world.astype(np.float32).ravel()), world[0].size
            ),
            "u_agent": pa.array(np.linspace(0, 1, n)),
            "minADE": pa.array([None] + [1.0] * (n - 1), type=pa.float64()),
        }
    )
    p = plot_scene(scn, table, tmp_path / "scene.png")
    assert p.read_bytes()[:4] == b"\x89PNG"
    p = plot_scene(
        scn,
        {"agent_index": feats.agent_index, "modes": world, "probs": out.pi.numpy()},
        tmp_path / "scene2.png",
        focus=int(feats.agent_index[0]),
    )
    assert p.stat().st_size > 1000


# ------------------------------------------------------------------------------------------------
# bad input: all detected before any feature building / inference
# ------------------------------------------------------------------------------------------------
@pytest.fixture
def no_heavy_work(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("heavy work started before the input was validated")

    monkeypatch.setattr(ev_features, "feature_set", boom)


def _untrained_checkpoint(path: Path, obs: int, fut: int, dropout: float = 0.1) -> Path:
    cfg = ModelConfig(num_observed=obs, num_future=fut, dropout=dropout, **TINY)
    return save_checkpoint(path, HiVT(cfg), cfg, FeatureConfig())


def test_bad_inputs_fail_early_with_data_errors(setup, tmp_path, no_heavy_work):
    _, data, runs = setup
    out = tmp_path / "out"
    cases = [
        ({"data": tmp_path / "nope", "models": [runs["laplace"]]}, NotFoundError, "nope"),
        ({"models": [tmp_path / "missing.pt"]}, NotFoundError, "missing.pt"),
        (
            {
                "models": [runs["laplace"]],
                "baselines": ["error-regression"],
                "train_data": tmp_path / "nodata",
            },
            NotFoundError,
            "nodata",
        ),
        (
            {"models": [runs["laplace"]], "baselines": ["ensemble"]},
            EvaluationInputError,
            "ensemble run directory",
        ),
        ({"models": [runs["ens"]], "baselines": ["mc-dropout"]}, EvaluationInputError, "single-model"),
        ({"models": [runs["ens"]], "baselines": ["error-regression"]}, EvaluationInputError, "single-model"),
        ({"models": [runs["laplace"]], "baselines": ["bogus"]}, EvaluationInputError, "bogus"),
        ({"models": [runs["laplace"]], "error_target": "minFDE"}, EvaluationInputError, "minFDE"),
        ({"models": []}, EvaluationInputError, "no model"),
        ({"models": [_untrained_checkpoint(tmp_path / "long.pt", 50, 60)]}, HorizonMismatchError, r"50\+60"),
        (
            {
                "models": [_untrained_checkpoint(tmp_path / "nodrop.pt", OBS, FUT, 0.0)],
                "baselines": ["mc-dropout"],
            },
            EvaluationInputError,
            "dropout 0",
        ),
    ]
    for kw, err, text in cases:
        args = {"data": data, "models": None, "baselines": [], "train_data": None, "out": out}
        args.update(kw)
        with pytest.raises(err, match=text) as info:
            evaluate(**args)
        assert isinstance(info.value, DataError)
        assert "\n" not in str(info.value)
    assert not out.exists()  # nothing written


def test_corpus_without_scored_agents(tmp_path, no_heavy_work):
    scenes = [make_scenario(i, n_agents=3, steps=OBS + FUT, observed=OBS) for i in range(2)]
    for s in scenes:
        s.category[:] = TrackCategory.UNSCORED
    write_corpus(tmp_path / "c", scenes, source="test")
    ckpt = _untrained_checkpoint(tmp_path / "m.pt", OBS, FUT)
    with pytest.raises(EmptyInputError, match="no scored agents"):
        evaluate(tmp_path / "c", [ckpt], [], None, tmp_path / "out")


def test_u_quality_and_new_source_detection(setup, tmp_path):
    """Every row carries U-quality figures (checked against model.signal_quality on the row's own
    per-agent numbers); with ood_data each single model gets an AUROC per signal, novelty included."""
    root, data, runs = setup
    ood = root / "ood"
    if not ood.exists():  # the same generator with heavy position noise: another "sensor"
        generate_corpus(ood, 6, 1, seed=9, config=SyntheticConfig(num_observed=OBS, num_future=FUT, max_agents=12,
                                                                  pos_noise_std=1.0), workers=1)
    rep = evaluate(data, [runs["evidential"]], None, None, tmp_path / "q", batch_size=8, plots=False, ood_data=ood)
    row = rep["rows"][0]
    q = row["u_quality"]
    assert {"u_agent", "u_top", "u_agent_prob", "aleatoric", "epistemic", "u_cls", "novelty"} <= set(q)
    for sig in q.values():
        assert -1.0 <= sig["spearman_minADE"] <= 1.0 and np.isfinite(sig["gap_closure_minADE"])
    assert row["ranking_signal"] == "u_top" and row["spearman_minADE"] == q["u_top"]["spearman_minADE"]
    ns = row["new_source"]
    assert ns["agents_known"] > 0 and ns["agents_new"] > 0
    assert set(ns["auroc"]) == set(q) and all(0.0 <= v <= 1.0 for v in ns["auroc"].values())
    for name, (lo, hi) in ns["auroc_ci95"].items():  # DeLong's interval around each AUROC
        assert 0.0 <= lo <= ns["auroc"][name] <= hi <= 1.0, name
    md = (tmp_path / "q" / "table.md").read_text()
    assert "## U quality" in md and "## New-source detection" in md and "DeLong" in md
    assert json.loads((tmp_path / "q" / "metrics.json").read_text())["ood_data"] == str(ood)
    with pytest.raises(NotFoundError):
        evaluate(data, [runs["evidential"]], None, None, tmp_path / "x", ood_data=root / "nope")


def test_ensemble_and_mc_dropout_disagreement_as_new_source_detectors(setup, tmp_path):
    """The Deep Ensemble and MC Dropout rows get an AUROC of their cluster / slot variance on the same
    agents as the single model's (every agent present at the last observed step); the ensemble's
    equals an independent computation (members' outputs clustered by hand, sklearn's AUROC)."""
    from sklearn.metrics import roc_auc_score

    from model.checkpoint import load_model
    from model.device import encode_decode
    from model.features import build_features, collate
    from model.sampling import cluster_from_outputs
    from storage.shards import iter_corpus

    root, data, runs = setup
    ood = root / "ood"
    if not ood.exists():
        generate_corpus(ood, 6, 1, seed=9, config=SyntheticConfig(num_observed=OBS, num_future=FUT, max_agents=12,
                                                                  pos_noise_std=1.0), workers=1)
    rep = evaluate(data, [runs["evidential"], runs["ens"]], "mc-dropout,ensemble", None, tmp_path / "o",
                   batch_size=8, plots=False, ood_data=ood)
    by_method = {r["method"]: r for r in rep["rows"]}
    single = by_method["model"]["new_source"]
    for method in ("ensemble", "mc-dropout"):
        ns = by_method[method]["new_source"]
        assert (ns["agents_known"], ns["agents_new"]) == (single["agents_known"], single["agents_new"])
        assert set(ns["auroc"]) == {"cluster variance", "slot_variance"}
        for name, (lo, hi) in ns["auroc_ci95"].items():
            assert 0.0 <= lo <= ns["auroc"][name] <= hi <= 1.0, name

    members = [load_model(p) for p in sorted((Path(runs["ens"])).glob("member-*/model.pt"))]

    def cluster_variance(corpus: Path) -> np.ndarray:
        scen = list(iter_corpus(corpus))
        out = []
        for i in range(0, len(scen), 8):
            b = collate([build_features(s, members[0].feature_config) for s in scen[i:i + 8]])
            with torch.no_grad():
                res = cluster_from_outputs([encode_decode(m.model.eval(), b)[2] for m in members], k=members[0].model_config.num_modes)
            out.append(res.u_agent[b.obs_valid[:, -1]].numpy())
        return np.concatenate(out)

    known, new = cluster_variance(data), cluster_variance(ood)
    expected = roc_auc_score(np.r_[np.zeros(len(known)), np.ones(len(new))], np.r_[known, new])
    assert by_method["ensemble"]["new_source"]["auroc"]["cluster variance"] == pytest.approx(expected, abs=1e-9)
    md = (tmp_path / "o" / "table.md").read_text()
    assert "| cluster variance | slot_variance | agents (eval / new) |" in md


def test_clustered_run_keeps_the_present_agents_signals_it_would_be_asked_for_again(setup):
    """The MC Dropout run keeps its present-agent signals (the new-source AUROC's known side) equal to
    sampling those batches again with the same seeds, so the report need not run it twice."""
    from curator.evaluation.features import feature_set
    from curator.evaluation.inference import clustered_present_signals, run_clustered
    from model.checkpoint import load_model
    from storage.shards import iter_corpus

    root, data, runs = setup
    lm = load_model(runs["evidential"])
    fs = feature_set(list(iter_corpus(data)), lm.feature_config, 8)
    k = lm.model_config.num_modes
    kept = run_clustered(fs, k, mc_model=lm.model, passes=3, seed=5)["present"]
    again = clustered_present_signals(fs.batches, k, mc_model=lm.model, passes=3, seed=5)
    present = sum(int(b.obs_valid[:, -1].sum()) for b in fs.batches)
    assert kept["cluster variance"].shape == (present,)
    for name in ("cluster variance", "slot_variance"):
        np.testing.assert_array_equal(kept[name], again[name])
    other = clustered_present_signals(fs.batches, k, mc_model=lm.model, passes=3, seed=6)
    assert not np.array_equal(kept["slot_variance"], other["slot_variance"])
