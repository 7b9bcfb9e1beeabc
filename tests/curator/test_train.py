"""Training: learning, checkpoints, determinism, resume, warm start, subsets, CLI."""

import json
import re
import subprocess
import sys

import numpy as np
import pytest
import torch

from curator.select import read_subset_ids
from curator.train import TrainConfig, evaluate_features, load_scene_features, make_optimizer, param_groups, stopped_by, train
from curator.training_data import data_hash, training_items
from model.checkpoint import load_model
from model.features import FeatureConfig, build_features, collate
from model.losses import LossConfig
from storage.errors import DataError
from storage.shards import write_corpus
from tests.helpers import make_scenario, mirrored_scenario, without_u_turns


def smooth_scenario(i: int, n_agents: int = 5, observed: int = 20, future: int = 30):
    """Agents on smooth arcs (learnable), a small map."""
    scn = make_scenario(i, n_agents=n_agents, steps=observed + future, observed=observed)
    rng = np.random.default_rng(i)
    t = np.arange(observed + future)[None, :] * 0.1
    speed = rng.uniform(3, 12, (n_agents, 1))
    yaw0 = rng.uniform(-np.pi, np.pi, (n_agents, 1))
    rate = rng.uniform(-0.15, 0.15, (n_agents, 1))
    yaw = yaw0 + rate * t
    vel = np.stack([speed * np.cos(yaw), speed * np.sin(yaw)], -1)
    pos = np.cumsum(vel * 0.1, axis=1) + rng.uniform(-20, 20, (n_agents, 1, 2)) + 500.0
    scn.valid[:] = True
    scn.positions = pos
    scn.headings = yaw.repeat(1, 1) * np.ones_like(t)
    scn.velocities = vel
    scn.category[:] = 2
    scn.category[1] = 3
    return scn


@pytest.fixture(scope="module")
def small_corpus(tmp_path_factory):
    d = tmp_path_factory.mktemp("corpus")
    write_corpus(d, [smooth_scenario(i) for i in range(24)], source="test", shard_size=12)
    return d


FAST = dict(batch_size=8, threads=1, patience=1000)


@pytest.mark.parametrize("head", ["laplace", "evidential-reg", "evidential"])
def test_each_head_overfits_a_handful_of_scenes(small_corpus, head):
    """The network + head + loss can memorise a couple of scenes: best-mode error falls by >= 90%
    and the loss falls (NLL losses have no zero floor, so the error is the scale-free measure)."""
    from model.hivt import HiVT, ModelConfig
    from model.losses import TrajectoryLoss
    from model.metrics import agent_metrics

    torch.manual_seed(0)
    b = collate(load_scene_features(small_corpus, FeatureConfig())[:2])
    model = HiVT(ModelConfig(head=head, embed_dim=32, num_modes=2, dropout=0.0, num_observed=20, num_future=30))
    loss_fn = TrajectoryLoss(head)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)

    def error() -> float:
        with torch.no_grad():
            out = model(b)
        return float(agent_metrics(out.loc, b.y, b.y_valid, out.pi)["minADE"].mean())

    first, losses, errors = error(), [], []
    for step in range(500):
        loss = loss_fn(model(b), b.y, b.y_valid, epoch=step)["loss"]
        assert torch.isfinite(loss)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if step % 25 == 24:
            errors.append(error())
    assert min(errors) <= 0.1 * first, (first, errors)
    assert np.mean(losses[-25:]) < np.mean(losses[:25]) - 1.0


def test_checkpoint_round_trip_gives_identical_predictions(tmp_path, small_corpus):
    res = train(small_corpus, tmp_path / "run", head="evidential", config=TrainConfig(epochs=2, **FAST),
                model_overrides={"embed_dim": 32}, progress=False)
    lm = load_model(res.model_path)
    assert lm.head == "evidential" and lm.meta["num_train"] == res.num_train
    items = load_scene_features(small_corpus, lm.feature_config)[:6]
    b = collate(items)
    with torch.no_grad():
        a = lm.model(b)
        lm2 = load_model(tmp_path / "run")  # run directory works too
        c = lm2.model(b)
    torch.testing.assert_close(a.loc, c.loc, rtol=0, atol=0)
    torch.testing.assert_close(a.pi, c.pi, rtol=0, atol=0)
    assert (tmp_path / "run" / "config.json").exists()
    hist = json.loads((tmp_path / "run" / "history.json").read_text())
    assert len(hist["history"]) == 2
    assert hist["stopped_by"] == res.stopped_by == "epoch cap"  # patience 1000 never ends it


def test_model_pt_is_the_best_epoch_while_patience_counts_min_delta_gains(tmp_path, small_corpus):
    """A gain smaller than min_delta does not extend training, but its weights are the ones kept:
    with a min_delta no gain can reach, training stops after `patience` epochs past the first and
    model.pt holds the epoch of the lowest validation minFDE."""
    cfg = TrainConfig(epochs=12, batch_size=8, threads=1, patience=3, min_delta=100.0, lr=2e-3, schedule="constant",
                      novelty=False)
    res = train(small_corpus, tmp_path / "run", head="laplace", config=cfg, model_overrides={"embed_dim": 32},
                progress=False)
    fde = [r["val_minFDE"] for r in res.history]
    assert len(fde) == 4  # epoch 0, then three epochs without a 100 m gain
    assert [r["epochs_since_gain"] for r in res.history] == [0, 1, 2, 3]
    assert res.stopped_by == json.loads((tmp_path / "run" / "history.json").read_text())["stopped_by"] == "early stopping"
    best = int(np.argmin(fde))
    assert best > 0, fde  # a later epoch improved a little (otherwise the test shows nothing)
    lm = load_model(res.model_path)
    assert lm.meta["best"]["epoch"] == best and res.best["epoch"] == best
    items = load_scene_features(small_corpus, lm.feature_config)
    val_ids = set(lm.meta["val_ids"])
    again = evaluate_features(lm.model, [it for it in items if it.scenario_id in val_ids], cfg.eval_batch_size)
    assert again["minFDE"] == pytest.approx(fde[best], rel=1e-6)
    # the scenes a shipped model trained on are found again from its checkpoint alone (novelty refits use it)
    trained_on = training_items(items, lm.meta)
    assert len(trained_on) == res.num_train and not val_ids & {it.scenario_id for it in trained_on}
    assert data_hash(trained_on) == lm.meta["data_hash"]


def test_what_ended_a_training_is_read_from_its_history_rows():
    """Early stopping wins over the cap when both hold; neither (an interrupted run) is None; rows
    written before ``epochs_since_gain`` existed count from ``best_epoch``."""
    rows = [{"epoch": i, "best_epoch": 1, "epochs_since_gain": max(0, i - 1)} for i in range(5)]
    assert stopped_by(rows, epochs=10, patience=3) == "early stopping"  # 3 epochs after epoch 1
    assert stopped_by(rows, epochs=5, patience=3) == "early stopping"
    assert stopped_by(rows, epochs=5, patience=4) == "epoch cap"
    assert stopped_by(rows, epochs=10, patience=4) is None
    assert stopped_by([], epochs=10, patience=4) is None
    old = [{"epoch": i, "best_epoch": 0} for i in range(4)]
    assert stopped_by(old, epochs=10, patience=3) == "early stopping"
    assert stopped_by(old, epochs=10, patience=4) is None


def test_same_seed_gives_identical_training(tmp_path, small_corpus):
    cfg = TrainConfig(epochs=2, seed=7, **FAST)
    kw = dict(head="laplace", config=cfg, model_overrides={"embed_dim": 32}, progress=False)
    a = train(small_corpus, tmp_path / "a", **kw)
    b = train(small_corpus, tmp_path / "b", **kw)
    assert [r["train_loss"] for r in a.history] == [r["train_loss"] for r in b.history]
    sa, sb = load_model(a.model_path).model.state_dict(), load_model(b.model_path).model.state_dict()
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k
    c = train(small_corpus, tmp_path / "c", **{**kw, "config": TrainConfig(epochs=2, seed=8, **FAST)})
    assert [r["train_loss"] for r in c.history] != [r["train_loss"] for r in a.history]


def test_mirror_augmentation_trains_on_the_mirror_images(tmp_path):
    # every scene mirrored (p = 1) trains like the mirrored corpus itself with the same batch order
    # (p = 1e-12 draws the same random numbers and mirrors nothing): the augmentation reaches each
    # trained scene, and equals its independent construction from the raw scenarios
    scenes = [without_u_turns(smooth_scenario(i)) for i in range(16)]
    write_corpus(tmp_path / "c", scenes, source="test")
    write_corpus(tmp_path / "m", [mirrored_scenario(s) for s in scenes], source="test")
    kw = dict(head="evidential", model_overrides={"embed_dim": 16}, progress=False)
    runs = {name: train(tmp_path / corpus, tmp_path / name, **kw,
                        config=TrainConfig(epochs=2, seed=3, mirror=p, novelty=False, **FAST))
            for name, corpus, p in (("aug", "c", 1.0), ("mirrored", "m", 1e-12), ("plain", "c", 1e-12))}
    loss = {name: np.array([r["train_loss"] for r in res.history]) for name, res in runs.items()}
    np.testing.assert_allclose(loss["aug"], loss["mirrored"], rtol=1e-4)
    assert np.abs(loss["aug"] - loss["plain"]).max() > 1e-3  # the check above can fail


def test_resume_continues_where_it_stopped(tmp_path, small_corpus):
    kw = dict(head="evidential", model_overrides={"embed_dim": 32}, progress=False)
    full = train(small_corpus, tmp_path / "full", config=TrainConfig(epochs=4, **FAST), **kw)

    class Crash(Exception):
        pass

    def crash_after_epoch_1(row):
        if row["epoch"] == 1:
            raise Crash

    with pytest.raises(Crash):  # the process "dies" after epoch 1 was checkpointed
        train(small_corpus, tmp_path / "part", config=TrainConfig(epochs=4, **FAST), on_epoch=crash_after_epoch_1,
              **kw)
    # settings that change the optimisation are refused, naming what differs; nothing is overwritten
    before = (tmp_path / "part" / "last.pt").read_bytes()
    for cfg, kw2, what in ((TrainConfig(epochs=4, **{**FAST, "batch_size": 4}), {}, "batch_size: 8 -> 4"),
                           (TrainConfig(epochs=4, **FAST), {"loss_config": LossConfig(lambda3=0.5)}, "lambda3"),
                           (TrainConfig(epochs=4, **FAST), {"model_overrides": {"embed_dim": 32, "cv_prior": False}},
                            "cv_prior: True -> False")):
        with pytest.raises(DataError, match="cannot resume.*" + re.escape(what)):
            train(small_corpus, tmp_path / "part", config=cfg, resume=True, **{**kw, **kw2})
    assert (tmp_path / "part" / "last.pt").read_bytes() == before
    # the cap, the stopping rule and runtime settings may change
    resumed = train(small_corpus, tmp_path / "part", config=TrainConfig(epochs=4, **{**FAST, "patience": 999}),
                    resume=True, **kw)
    assert [r["epoch"] for r in resumed.history] == [0, 1, 2, 3]
    np.testing.assert_allclose([r["train_loss"] for r in resumed.history],
                               [r["train_loss"] for r in full.history], rtol=1e-5)


def test_warm_start_and_subset(tmp_path, small_corpus):
    base = train(small_corpus, tmp_path / "base", head="evidential", config=TrainConfig(epochs=1, **FAST),
                 model_overrides={"embed_dim": 32}, progress=False)
    ids = [f"test-{i:05d}" for i in range(0, 24, 2)]
    (tmp_path / "ids.txt").write_text("\n".join(ids))
    assert read_subset_ids(tmp_path / "ids.txt") == ids
    batches_seen: list[tuple[int, int]] = []
    res = train(small_corpus, tmp_path / "warm", head="evidential", config=TrainConfig(epochs=2, **FAST),
                init=base.model_path, subset=ids, progress=False, on_batch=lambda d, t: batches_seen.append((d, t)))
    parent_meta, meta = load_model(base.model_path).meta, load_model(res.model_path).meta
    assert meta["parent"] == str(base.model_path)
    # the retrained model is validated on its parent's validation scenes (not carved out of the subset),
    # so its validation numbers compare with the parent's
    assert parent_meta["val_source"] == "held out" and len(parent_meta["val_ids"]) == base.num_val > 0
    assert meta["val_source"] == "parent" and meta["val_ids"] == parent_meta["val_ids"]
    assert res.num_train == len(set(ids) - set(parent_meta["val_ids"]))
    # per-batch progress: every optimiser step, counting up to the epoch cap's total
    assert [d for d, _ in batches_seen] == list(range(1, len(batches_seen) + 1))
    assert len({t for _, t in batches_seen}) == 1 and batches_seen[-1][0] <= batches_seen[0][1]
    with pytest.raises(Exception, match="head"):
        train(small_corpus, tmp_path / "bad", head="laplace", config=TrainConfig(epochs=1, **FAST),
              init=base.model_path, progress=False)


def test_train_and_predict_cli(tmp_path, small_corpus):
    cli = [sys.executable, "-m", "curator.cli"]
    p = subprocess.run([*cli, "train", "--data", small_corpus, "--head", "evidential", "--out", tmp_path / "r",
                        "--epochs", "1", "--embed-dim", "32", "--batch-size", "8", "--novelty-estimator", "knn-l2-global"],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert load_model(tmp_path / "r/model.pt").novelty.to_dict()["format"] == "curator-novelty-knn-l2-v1"
    summary = json.loads(p.stdout)
    assert summary["parameters"] > 0 and "parameters:" in p.stderr
    p = subprocess.run([*cli, "predict", "--model", tmp_path / "r/model.pt", "--data", small_corpus, "--out",
                        tmp_path / "pred.parquet"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    import pyarrow.parquet as pq

    t = pq.read_table(tmp_path / "pred.parquet")
    assert t.num_rows == 24 * 5
    for col in ("u_agent", "u_agent_prob", "aleatoric", "epistemic", "u_cls", "mode_probs", "minADE", "modes_world",
                "novelty"):
        assert col in t.column_names
    assert np.isfinite(t.column("u_agent").to_numpy()).all() and np.isfinite(t.column("novelty").to_numpy()).all()
    p = subprocess.run([*cli, "train", "--data", small_corpus, "--out", tmp_path / "bad", "--epochs", "1",
                        "--novelty-estimator", "lof"], capture_output=True, text=True)
    assert p.returncode == 2 and "--novelty-estimator" in p.stderr and not (tmp_path / "bad").exists()
    p = subprocess.run([*cli, "predict", "--model", tmp_path / "nope.pt", "--data", small_corpus, "--out",
                        tmp_path / "x.parquet"], capture_output=True, text=True)
    assert p.returncode == 2 and "nope.pt" in p.stderr


def test_cli_retraining_registers_lineage_and_keeps_the_parents_cap(tmp_path, small_corpus):
    """A named catalogue registers CLI-trained models; a retraining names its parent and, without
    --epochs, takes the parent's epoch cap (said on stderr)."""
    cli = [sys.executable, "-m", "curator.cli", "--catalogue", f"sqlite:///{tmp_path / 'cat.db'}"]
    common = ["--data", small_corpus, "--head", "evidential", "--embed-dim", "16", "--batch-size", "8"]
    p = subprocess.run([*cli, "train", *common, "--out", tmp_path / "parent", "--epochs", "2"],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    parent = json.loads(p.stdout)
    assert parent["model_id"] is not None and "registered as model" in p.stderr
    (tmp_path / "ids.txt").write_text("\n".join(f"test-{i:05d}" for i in range(0, 24, 2)))
    p = subprocess.run([*cli, "train", *common, "--out", tmp_path / "child", "--init", tmp_path / "parent",
                        "--subset", tmp_path / "ids.txt"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    child = json.loads(p.stdout)
    assert "epochs: 2 (the parent's cap" in p.stderr and child["epochs_run"] <= 2
    assert "the parent checkpoint's validation scenes" in p.stderr
    assert f"(parent model {parent['model_id']})" in p.stderr
    p = subprocess.run([*cli, "models", "list"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    by_id = {m["id"]: m for m in json.loads(p.stdout)}
    assert by_id[child["model_id"]]["parent_id"] == parent["model_id"]


@pytest.mark.slow
def test_a_few_minutes_of_training_beats_constant_velocity(tmp_path):
    """Held-out synthetic scenes (20+30 steps at 10 Hz): minADE and minFDE below constant velocity."""
    from curator.corpus import generate_corpus
    from model.baselines import constant_velocity
    from model.metrics import agent_metrics
    from storage.shards import iter_corpus
    from storage.synthetic import SyntheticConfig

    cfg = SyntheticConfig(num_observed=20, num_future=30)
    generate_corpus(tmp_path / "train", 300, 2, seed=11, config=cfg)
    generate_corpus(tmp_path / "test", 80, 1, seed=12, config=cfg)
    res = train(tmp_path / "train", tmp_path / "run", head="evidential", progress=False,
                config=TrainConfig(epochs=4, batch_size=16, lr=1e-3, threads=1), model_overrides={"embed_dim": 32})
    lm = load_model(res.model_path)
    model = evaluate_features(lm.model, load_scene_features(tmp_path / "test", lm.feature_config))
    cv = []
    for scn in iter_corpus(tmp_path / "test"):
        s = scn.scored_mask
        am = agent_metrics(constant_velocity(scn)[s], scn.positions[s, scn.num_observed:],
                           scn.valid[s, scn.num_observed:], np.ones((s.sum(), 1)))
        cv.append(np.stack([am["minADE"], am["minFDE"]], 1))
    cv_ade, cv_fde = np.concatenate(cv).mean(0)
    assert model["minADE"] < 0.9 * cv_ade, (model, cv_ade)
    assert model["minFDE"] < 0.9 * cv_fde, (model, cv_fde)


def test_mode_temperature_is_fitted_by_the_configured_rule(tmp_path, small_corpus):
    from model.mode_calibration import fit_temperature, mode_logits_and_best, top_mode_ece
    from storage.errors import DataError

    temps, fitted_on = {}, {}
    for rule in ("ece", "nll"):  # the same seed and data: the same weights, only T differs
        res = train(small_corpus, tmp_path / rule, head="evidential", model_overrides={"embed_dim": 32},
                    config=TrainConfig(epochs=2, val_fraction=0.5, mode_calibration=rule, **FAST), progress=False)
        lm = load_model(res.model_path)
        assert lm.meta["mode_calibration"] == rule
        temps[rule] = lm.model_config.mode_temperature
        lm.model.decoder.mode_temperature = None  # the raw evidence logits, fitted again here
        val = [it for it in load_scene_features(small_corpus, lm.feature_config) if it.scenario_id in
               set(lm.meta["val_ids"])]
        logits, best = mode_logits_and_best(lm.model, val, best_by="fde" if rule == "ece" else "l2")
        assert temps[rule] == pytest.approx(fit_temperature(logits, best, rule), rel=1e-6)
        fitted_on[rule] = (logits, best)
    logits, best = fitted_on["ece"]  # the FDE-best convention the reported ECE uses
    assert top_mode_ece(logits, best, temps["ece"]) <= top_mode_ece(logits, best, temps["nll"]) + 1e-12
    with pytest.raises(DataError, match="mode_calibration.*brier|brier.*mode_calibration"):
        train(small_corpus, tmp_path / "bad", head="evidential", config=TrainConfig(epochs=1, mode_calibration="brier",
                                                                                   **FAST), progress=False)
    assert not (tmp_path / "bad" / "model.pt").exists()


def test_the_fused_optimizer_takes_the_same_steps_as_adamw() -> None:
    torch.manual_seed(0)
    nets = [torch.nn.Sequential(torch.nn.Linear(5, 7), torch.nn.LayerNorm(7), torch.nn.Linear(7, 2)) for _ in range(2)]
    nets[1].load_state_dict(nets[0].state_dict())
    start = nets[0][0].weight.detach().clone()
    fused = make_optimizer(param_groups(nets[0], 1e-2), lr=1e-2)
    plain = torch.optim.AdamW(param_groups(nets[1], 1e-2), lr=1e-2)
    assert fused.param_groups[0]["fused"] is True
    x = torch.randn(16, 5)
    for _ in range(20):
        for net, opt in zip(nets, (fused, plain)):
            opt.zero_grad()
            net(x).square().mean().backward()
            opt.step()
    for a, b in zip(nets[0].parameters(), nets[1].parameters()):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    assert (nets[0][0].weight - start).abs().max() > 0.05  # it did train
