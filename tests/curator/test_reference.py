"""Reference models: name resolution, shipping a finished run with its card, and (with the shared
data) the shipped pedestrian model reproducing its card on zara1/test."""

import json
import shutil
from pathlib import Path

import pytest
import torch

import curator.reference as ref
import model.checkpoint as ckpt
from curator.corpus import generate_corpus, ingest_corpus
from curator.evaluate import evaluate
from curator.train import TrainConfig, train
from model.checkpoint import load_model, resolve_checkpoint
from storage.errors import NotFoundError
from storage.synthetic import SyntheticConfig

TINY = {"embed_dim": 16, "num_modes": 3, "num_heads": 2, "num_temporal_layers": 1, "num_global_layers": 1}


def test_unknown_reference_name_is_a_clear_error():
    with pytest.raises(NotFoundError, match="unknown reference model 'nope'"):
        resolve_checkpoint("reference:nope")
    assert resolve_checkpoint("runs/x/model.pt") == Path("runs/x/model.pt")


def test_ship_a_finished_run_with_card(tmp_path, monkeypatch):
    torch.set_num_threads(1)
    cfg = SyntheticConfig(num_observed=20, num_future=30, max_agents=10)
    generate_corpus(tmp_path / "data", 10, 1, seed=3, config=cfg, workers=1)
    work = tmp_path / "work"
    train(tmp_path / "data", work / "run", head="evidential", model_overrides=TINY, progress=False,
          config=TrainConfig(epochs=2, batch_size=8, threads=1, novelty=False))
    (work / "recipe.json").write_text(json.dumps({"recipe": {}, "data": {
        "train": [str(tmp_path / "data")], "test": [str(tmp_path / "data")]}}))
    monkeypatch.setattr(ref, "REFERENCE_DIR", tmp_path / "shipped")
    monkeypatch.setattr(ckpt, "REFERENCE_DIR", tmp_path / "shipped")
    target = ref.ship_reference("driving", work, commit="abc1234")
    assert sorted(p.name for p in target.iterdir()) == ["card.md", "curve.png", "metrics.json", "model.pt"]
    card = (target / "card.md").read_text()
    assert "commit: abc1234" in card and "the epoch cap (2)" in card and "## U quality" in card
    assert str(tmp_path) not in card and "- test (data, " in card  # corpus names, not this machine's paths
    assert '- training (as trained): `{"epochs": 2, "batch_size": 8,' in card  # the run's values, not the recipe's
    assert "differs from the recipe in epochs 2 (recipe 300), batch_size 8 (recipe 16)" in card
    assert "- R-AUC minADE ranked by `u_agent`" in card and "curator ranks by `u_top`" in card
    lm = load_model("reference:driving")  # resolved through the (patched) shipped folder
    assert lm.novelty is not None  # fitted at ship time: the run was trained without it
    assert lm.model_config.mode_temperature > 0  # fitted at the end of training on its validation split
    metrics = json.loads((target / "metrics.json").read_text())
    assert metrics["epochs_run"] == 2 and metrics["test"]["agents"] > 0
    assert metrics["rauc_signal"] == "u_agent" and metrics["ranking_signal"] == "u_top"
    rauc = metrics["test"]
    gap = (rauc["minADE_RAUC_random"] - rauc["minADE_RAUC"]) / (rauc["minADE_RAUC_random"] - rauc["minADE_RAUC_oracle"])
    assert gap == pytest.approx(metrics["u_quality"]["u_agent"]["gap_closure_minADE"])  # the label is right
    assert metrics["test"]["gap_closure_minADE"] == metrics["u_quality"]["u_top"]["gap_closure_minADE"]
    # --recalibrate: the temperature fitted again on the validation data by the recipe's rule
    (work / "recipe.json").write_text(json.dumps({"recipe": {}, "data": {
        "train": [str(tmp_path / "data")], "val": [str(tmp_path / "data")], "test": [str(tmp_path / "data")]}}))
    ckpt.set_mode_temperature(work / "run" / "model.pt", 50.0, "stale")
    ref.ship_reference("driving", work, commit="abc1234", recalibrate=True)
    lm = load_model("reference:driving")
    assert lm.meta["mode_calibration"] == ref.RECIPES["driving"].train_config().mode_calibration
    assert lm.model_config.mode_temperature != 50.0
    assert f"T = {lm.model_config.mode_temperature:.3f} fitted" in (target / "card.md").read_text()


def _mini_pedestrian_sources(shared: Path, root: Path) -> Path:
    """The pedestrian recipe's source folders, each holding one small real recording."""
    one = shared / "eth_ucy" / "zara1" / "val" / "uni_examples_val.txt"
    for sub in ("eth_ucy/zara1/train", "eth_ucy/zara1/val", "eth_ucy/zara1/test", "trajnet/train/stanford",
                "trajnet/train/mot"):
        (root / sub).mkdir(parents=True)
        (root / sub / one.name).symlink_to(one)
    return root


def _ingest_stride(corpus: Path) -> int:  # read by hand, not by the code under test
    return json.loads((corpus / "manifest.json").read_text())["extra"]["ingest"]["stride"]


def test_pedestrian_data_is_ingested_again_when_the_recipe_stride_changes(shared_data, tmp_path):
    src = _mini_pedestrian_sources(shared_data, tmp_path / "shared")
    work = tmp_path / "work" / "data"
    data = ref.prepare_pedestrian_data(src, work, train_stride=4)
    assert [_ingest_stride(p) for p in data["train"]] == [4, 4]
    assert [_ingest_stride(p) for k in ("val", "test", "ood") for p in data[k]] == [1, 1, 1]
    windows4 = json.loads((work / "zara1-train" / "manifest.json").read_text())["totals"]["scenarios"]
    val_bytes = (work / "zara1-val" / "manifest.json").read_bytes()
    ref.prepare_pedestrian_data(src, work, train_stride=1)  # the recipe moved to stride 1
    assert [_ingest_stride(p) for p in data["train"]] == [1, 1]
    windows1 = json.loads((work / "zara1-train" / "manifest.json").read_text())["totals"]["scenarios"]
    assert windows1 > 3 * windows4  # every start instead of every fourth
    assert (work / "zara1-val" / "manifest.json").read_bytes() == val_bytes  # evaluation sets kept as they were
    train_bytes = (work / "zara1-train" / "manifest.json").read_bytes()
    ref.prepare_pedestrian_data(src, work, train_stride=4, keep_training_sets=True)  # shipping: keep its windows
    assert (work / "zara1-train" / "manifest.json").read_bytes() == train_bytes
    assert ref.ingest_stride(work / "stanford") == 1
    assert ref.RECIPES["pedestrian"].train_stride == ref.PEDESTRIAN_TRAIN_STRIDE


def _test_corpus(name: str, tmp_path: Path, shared: Path) -> Path:
    """The recipe's test set, made again from its source (ingest, or the seeded generator)."""
    test = tmp_path / f"{name}-test"
    if name == "pedestrian":
        ingest_corpus("eth-ucy", shared / "eth_ucy" / "zara1" / "test", test, shard_size=2000)
    else:
        spec = ref.DRIVING_CORPUS["test"]
        generate_corpus(test, spec["scenarios"], max(1, spec["scenarios"] // 1000), seed=spec["seed"],
                        config=SyntheticConfig(**ref.DRIVING_CORPUS["synthetic"]))
    return test


@pytest.mark.slow
@pytest.mark.parametrize("name", ["pedestrian", "driving"])
def test_shipped_reference_reproduces_its_card(name, shared_data, tmp_path):
    """`curator evaluate --model reference:<name>` on the recipe's test set gives the card's figures."""
    if name not in ref.shipped():
        pytest.fail(f"reference model {name} is not shipped")
    card = json.loads((ckpt.REFERENCE_DIR / name / "metrics.json").read_text())
    test = _test_corpus(name, tmp_path, shared_data)
    rep = evaluate(test, [Path(f"reference:{name}")], None, None, tmp_path / "eval", plots=False)
    row = rep["rows"][0]
    for k in ("minADE", "minFDE", "ECE", "spearman_minADE", "gap_closure_minADE"):
        assert row[k] == pytest.approx(card["test"][k], abs=1e-4), k
    assert row["agents"] == card["test"]["agents"]
    assert card["epochs_run"] < ref.RECIPES[name].train["epochs"]  # early stopping ended it, not the cap


def test_ship_picks_the_seed_with_the_lowest_validation_minfde_and_reports_every_seed(tmp_path, monkeypatch):
    torch.set_num_threads(1)
    cfg = SyntheticConfig(num_observed=20, num_future=30, max_agents=10)
    generate_corpus(tmp_path / "data", 12, 1, seed=4, config=cfg, workers=1)
    work = tmp_path / "work"
    for seed in (0, 1):
        train(tmp_path / "data", ref.run_dir(work, seed), head="evidential", model_overrides=TINY, progress=False,
              config=TrainConfig(epochs=2, batch_size=8, threads=1, novelty=False, seed=seed))
    assert (work / "run").is_dir() and (work / "run-seed1").is_dir()
    # an interrupted seed (1 of its 2 epochs, no early stop) is not a candidate
    shutil.copytree(work / "run-seed1", work / "run-seed2")
    hist = json.loads((work / "run-seed2" / "history.json").read_text())
    hist["history"] = hist["history"][:1]
    (work / "run-seed2" / "history.json").write_text(json.dumps(hist))
    conf = json.loads((work / "run-seed2" / "config.json").read_text())
    conf["train_config"]["seed"] = 2
    (work / "run-seed2" / "config.json").write_text(json.dumps(conf))
    assert [r.seed for r in ref.seed_runs(work)] == [0, 1]
    (work / "run-seed2" / "last.pt").rename(tmp_path / "last.pt")  # a kept checkpoint only: nothing to resume
    assert [r.seed for r in ref.seed_runs(work)] == [0, 1, 2]
    shutil.rmtree(work / "run-seed2")
    runs = ref.seed_runs(work)
    best = min(runs, key=lambda r: r.val_minFDE)
    (work / "recipe.json").write_text(json.dumps({"recipe": {}, "data": {
        "train": [str(tmp_path / "data")], "test": [str(tmp_path / "data")]}}))
    monkeypatch.setattr(ref, "REFERENCE_DIR", tmp_path / "shipped")
    target = ref.ship_reference("driving", work, commit="abc1234")
    metrics = json.loads((target / "metrics.json").read_text())
    seeds = metrics["seeds"]
    assert seeds["shipped_seed"] == best.seed and seeds["picked_by"] == "val_minFDE"
    assert [s["seed"] for s in seeds["runs"]] == [0, 1]
    shipped_ade = [s["test"]["minADE"] for s in seeds["runs"] if s["seed"] == best.seed][0]
    assert shipped_ade == pytest.approx(metrics["test"]["minADE"])  # the card's test row is the shipped seed's
    ades = [s["test"]["minADE"] for s in seeds["runs"]]
    spread = seeds["test_spread"]["minADE"]
    assert spread["mean"] == pytest.approx(sum(ades) / 2) and spread["n"] == 2
    assert spread["sd"] == pytest.approx(abs(ades[0] - ades[1]) / 2 ** 0.5)  # sample sd of two values
    card = (target / "card.md").read_text()
    assert "## Seeds" in card and f"| {best.seed} (shipped) |" in card
    assert f'"seed": {best.seed}' in card and ("--seed 1" in card) == (best.seed == 1)
    assert (target / "model.pt").read_bytes() == (best.path / "model.pt").read_bytes()
    assert ref.shipped_seed("driving") == {"seed": best.seed, "seeds_trained": 2, "picked_by": "val_minFDE"}
    other = 1 - best.seed
    ref.ship_reference("driving", work, commit="abc1234", seed=other)
    assert json.loads((target / "metrics.json").read_text())["seeds"]["picked_by"] == "given"
    assert (target / "model.pt").read_bytes() == (ref.run_dir(work, other) / "model.pt").read_bytes()
    with pytest.raises(NotFoundError, match="seed 2 has no finished run"):
        ref.ship_reference("driving", work, seed=2)


def test_reference_list_shows_each_shipped_models_seed_and_test_figures():
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "curator.cli", "reference", "list"], capture_output=True,
                         text=True, timeout=120, check=True).stdout
    rows = {r["name"]: r for r in json.loads(out)}
    assert set(rows) == set(ref.RECIPES)
    for name in ref.shipped():
        card = json.loads((ckpt.REFERENCE_DIR / name / "metrics.json").read_text())
        assert rows[name]["shipped"] and rows[name]["test"]["minADE"] == card["test"]["minADE"]
        assert rows[name]["test"]["agents"] == card["test"]["agents"]
        assert rows[name]["test"]["data"] == Path(card["test_data"]).name
    assert rows["pedestrian"]["train_stride"] == ref.RECIPES["pedestrian"].train_stride


def test_the_driving_recipe_trains_with_the_patience_protocol_v2_found_it_needs(tmp_path):
    """Protocol change 8 found driving trainings ending on a plateau under the reference schedule; the
    driving reference recipe trains with the same schedule as the experiment's driving trainings."""
    from curator.experiment.protocol_v2 import v2_config

    v2 = v2_config("driving", "shift", {k: tmp_path / k for k in ("pool", "val", "test")})
    for k in ("plateau_patience", "patience", "min_delta", "lr", "batch_size", "schedule"):
        assert ref.RECIPES["driving"].train[k] == v2[k], k
    assert ref.RECIPES["driving"].train["patience"] > ref.RECIPES["pedestrian"].train["patience"]


def test_every_recipe_keeps_the_mixture_novelty_and_unknown_estimators_are_refused_before_training():
    """docs/results/novelty-ablation.md, driving pair (2026-12-25): k-NN on unit global features beat the
    mixture on unseen map layouts but scored the real AV2 scene 0.37 against the mixture's 0.79, so no
    recipe changed estimator."""
    for name, recipe in ref.RECIPES.items():
        assert recipe.train_config().novelty_estimator == "gmm", name
    with pytest.raises(ValueError, match="novelty_estimator 'lof'"):
        TrainConfig(novelty_estimator="lof")  # refused before a training, not at its end


def test_refit_novelty_of_a_shipped_model_without_its_run(tmp_path, monkeypatch):
    import curator.reference_refit as refit
    from model.novelty import NoveltyDensity, NoveltyKNN
    from storage.errors import DataError

    torch.set_num_threads(1)
    cfg = SyntheticConfig(num_observed=20, num_future=30, max_agents=10)
    generate_corpus(tmp_path / "data", 10, 1, seed=3, config=cfg, workers=1)
    generate_corpus(tmp_path / "other", 6, 1, seed=9, config=cfg, workers=1)
    work = tmp_path / "work"
    train(tmp_path / "data", work / "run", head="evidential", model_overrides=TINY, progress=False,
          config=TrainConfig(epochs=1, batch_size=8, threads=1))  # its density: the default mixture
    data = {"train": [tmp_path / "data"], "test": [tmp_path / "data"], "ood": [tmp_path / "other"]}
    (work / "recipe.json").write_text(json.dumps({"recipe": {}, "data": {k: [str(p) for p in v] for k, v in data.items()}}))
    for module in (ref, ckpt):
        monkeypatch.setattr(module, "REFERENCE_DIR", tmp_path / "shipped")
    monkeypatch.setattr(refit, "REFERENCE_DIR", tmp_path / "shipped")
    target = ref.ship_reference("driving", work, commit="abc1234")  # the run has a density: kept as trained
    monkeypatch.setitem(ref.RECIPES["driving"].train, "novelty_estimator", "knn-l2-global")  # the estimator changes
    assert isinstance(load_model("reference:driving").novelty, NoveltyDensity)
    before = {n: (target / n).read_bytes() for n in ("model.pt", "metrics.json", "card.md")}
    shutil.rmtree(work / "run")  # the run is gone, as on a replaced machine

    monkeypatch.setattr(refit, "prepare_data", lambda *a, **k: {**data, "train": [tmp_path / "other"]})
    with pytest.raises(DataError, match="training data hash"):  # another data set: refused, nothing written
        refit.refit_shipped_novelty("driving", work, None, commit="def5678")
    assert {n: (target / n).read_bytes() for n in before} == before

    monkeypatch.setattr(refit, "prepare_data", lambda *a, **k: data)
    res = refit.refit_shipped_novelty("driving", work, None, commit="def5678")
    assert res["estimator"] == "knn-l2-global"
    lm = load_model("reference:driving")
    assert isinstance(lm.novelty, NoveltyKNN) and lm.novelty.fitted_on > 0
    old_metrics = json.loads(before["metrics.json"])
    metrics = json.loads((target / "metrics.json").read_text())
    assert metrics["novelty_estimator"] == {"name": "knn-l2-global", "refitted_at": "def5678"}
    assert metrics["test"] == old_metrics["test"] and metrics["epochs_run"] == old_metrics["epochs_run"]
    assert metrics["new_source"]["auroc"]["novelty"] == res["new_source_auroc"]["novelty"]
    assert metrics["u_quality"]["u_top"] == old_metrics["u_quality"]["u_top"]  # the same weights
    card = (target / "card.md").read_text()
    old_card = before["card.md"].decode()
    def head_without_note(c: str) -> str:
        return "\n".join(ln for ln in c.split("\n## U quality")[0].split("\n") if not ln.startswith("- novelty: `"))

    assert head_without_note(card) == head_without_note(old_card)  # the card's head unchanged but for the note
    assert "(the recipe's estimator), refitted on the training data at def5678" in card.split("![validation")[0]
    assert card.count("- novelty: `knn-l2-global`") == 1 and "## New-source detection" in card
    refit.refit_shipped_novelty("driving", work, None, commit="def5678")  # again: one note, not two
    assert (target / "card.md").read_text().count("- novelty: `") == 1
