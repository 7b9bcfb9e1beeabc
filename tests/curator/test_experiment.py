"""The importance-sampling experiment with real components at tiny sizes (the file runs in about a
minute on one thread): end to end, reproducibility of the selections, resume after a cancel
(mid-training), bad input, and the paired confidence interval against hand-worked numbers."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from curator.experiment import ExperimentConfig, paired_ci, run_importance_sampling
from curator.score import Cancelled
from storage.errors import DataError, EmptyInputError, ValueRangeError

TINY = {
    "seeds": 2, "epochs": 2, "patience": 5, "batch_size": 16, "lr": 1e-3, "test_fraction": 0.2, "val_fraction": 0.15,
    "model": {"embed_dim": 16, "num_temporal_layers": 1, "num_global_layers": 1, "num_heads": 2},
    "features": {"lane_radius": 25.0, "max_lane_vectors": 96}, "shard_size": 12, "score_batch_size": 16,
    "eval_batch_size": 16,
}


def _cfg(corpus: Path, **kw) -> ExperimentConfig:
    return ExperimentConfig.from_dict({"data": [str(corpus)], **TINY, **kw})


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> Path:
    from curator.corpus import generate_corpus
    from storage.synthetic import SyntheticConfig

    path = tmp_path_factory.mktemp("exp") / "corpus"
    generate_corpus(path, 60, 2, seed=7, config=SyntheticConfig(num_observed=20, num_future=30, min_agents=5,
                                                                 max_agents=8), workers=1)
    return path


@pytest.fixture(scope="module")
def finished(corpus, tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("exp") / "run"
    progress: list[float] = []
    res = run_importance_sampling(_cfg(corpus), out, on_progress=lambda f, m: progress.append(f))
    assert progress and progress == sorted(progress) and progress[-1] == pytest.approx(1.0)
    return out, res


# ------------------------------------------------------------------------------------------------
# statistics
# ------------------------------------------------------------------------------------------------
def test_paired_ci_matches_hand_worked_examples():
    # x - y = [0.5, 1.0, 1.5]: mean 1.0; sd = sqrt(((-0.5)^2 + 0^2 + 0.5^2) / 2) = 0.5;
    # se = 0.5 / sqrt(3) = 0.288675; t_{0.975, 2} = 4.302653 (t table); half width = 4.302653 * 0.288675
    # = 1.242069 -> [-0.242069, 2.242069]
    c = paired_ci([1.0, 2.0, 3.0], [0.5, 1.0, 1.5])
    assert c["n"] == 3 and c["mean"] == pytest.approx(1.0) and c["sd"] == pytest.approx(0.5)
    assert c["t_crit"] == pytest.approx(4.302653, abs=1e-6)
    assert c["ci_low"] == pytest.approx(-0.242069, abs=1e-6) and c["ci_high"] == pytest.approx(2.242069, abs=1e-6)
    # five seeds, d = [0.10, -0.05, 0.20, 0.05, 0.15]: mean 0.45 / 5 = 0.09; squared deviations
    # 0.0001 + 0.0196 + 0.0121 + 0.0016 + 0.0036 = 0.037, / 4 = 0.00925 -> sd 0.0961769;
    # se = 0.0961769 / sqrt(5) = 0.0430116; t_{0.975, 4} = 2.776445; half = 0.119419 -> [-0.029419, 0.209419]
    d = np.array([0.10, -0.05, 0.20, 0.05, 0.15])
    c = paired_ci(d + 1.0, np.ones(5))
    assert c["mean"] == pytest.approx(0.09) and c["sd"] == pytest.approx(0.0961769, abs=1e-6)
    assert c["ci_low"] == pytest.approx(-0.029419, abs=1e-6) and c["ci_high"] == pytest.approx(0.209419, abs=1e-6)
    one = paired_ci([1.0], [0.0])  # one seed: a difference but no interval
    assert one["mean"] == 1.0 and one["ci_low"] is None and one["ci_high"] is None


# ------------------------------------------------------------------------------------------------
# configuration / bad input
# ------------------------------------------------------------------------------------------------
def test_config_round_trips_and_names_the_bad_field(corpus):
    cfg = _cfg(corpus)
    d = json.loads(json.dumps(cfg.to_dict()))
    assert ExperimentConfig.from_dict(d) == cfg
    for key, value in (("seeds", 0), ("add_fraction", 0.0), ("seed_fraction", 1.0), ("strategies", ["magic"]),
                       ("epochs", "ten"), ("model", {"embed_dims": 8}), ("add_fraction", 0.6), ("bogus", 1),
                       ("full", ["sometimes"]), ("lr", float("nan"))):
        with pytest.raises(ValueRangeError) as e:
            ExperimentConfig.from_dict({**d, key: value})
        assert e.value.field == key, (key, str(e.value))


def test_pool_smaller_than_the_requested_fraction(corpus, tmp_path):
    from curator.corpus import generate_corpus
    from storage.synthetic import SyntheticConfig

    small = tmp_path / "small"
    generate_corpus(small, 10, 1, seed=3, config=SyntheticConfig(num_observed=20, num_future=30, max_agents=8),
                    workers=1)
    # 10 scenarios: 2 test, 1 validation, pool 7 -> seed split round(3.5) = 4, unlabelled 3 < round(3.5) = 4 added
    cfg = ExperimentConfig.from_dict({"data": [str(small)], **TINY, "val_fraction": 0.1, "seed_fraction": 0.5,
                                      "add_fraction": 0.5})
    with pytest.raises(DataError, match="fewer than the 4 requested") as e:
        run_importance_sampling(cfg, tmp_path / "out")
    assert e.value.field == "add_fraction"
    assert not list((tmp_path / "out").glob("seed-*"))  # nothing trained


def test_seed_split_without_scored_agents_is_a_clear_error(tmp_path):
    from storage.scenario import TrackCategory
    from storage.shards import write_corpus
    from tests.helpers import make_scenario

    scns = []
    for i in range(12):
        s = make_scenario(i, n_agents=4, steps=50, observed=20)
        s.category[:] = TrackCategory.UNSCORED
        scns.append(s)
    write_corpus(tmp_path / "c", scns, source="test", shard_size=6)
    cfg = ExperimentConfig.from_dict({"data": [str(tmp_path / "c")], **TINY})
    with pytest.raises(DataError, match="no scored agent") as e:
        run_importance_sampling(cfg, tmp_path / "out")
    assert e.value.field == "seed_split"


def test_a_different_config_in_the_same_out_is_refused(corpus, finished):
    out, _ = finished
    with pytest.raises(DataError, match="different configuration"):
        run_importance_sampling(_cfg(corpus, epochs=3), out)


def test_cli_bad_value_is_one_line_exit_2(corpus, tmp_path):
    p = subprocess.run([sys.executable, "-m", "curator.cli", "experiment", "importance-sampling", "--data",
                        str(corpus), "--out", str(tmp_path / "o"), "--add-fraction", "0.75"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    assert p.stderr.strip().count("\n") == 0 and "add_fraction" in p.stderr


# ------------------------------------------------------------------------------------------------
# the end-to-end run
# ------------------------------------------------------------------------------------------------
def test_end_to_end_report_has_every_row(finished):
    out, res = finished
    for f in ("report.md", "results.json", "table.md", "learning_curves.png", "behaviour_mix.png", "state.json",
              "catalogue.db"):
        assert (out / f).exists(), f
    on_disk = json.loads((out / "results.json").read_text())
    assert on_disk["row_order"] == ["Base (50%)", "Random 75%", "Error 75%", "Uncertainty 75%",
                                    "Uncertainty-diverse 75%", "Full 100% (scratch)", "Full 100% (from Base)"]
    for label in on_disk["row_order"]:
        for m in ("minADE", "wADE", "minFDE", "wFDE", "MR", "minADE_RAUC", "wADE_RAUC"):
            ms = on_disk["rows"][label]["metrics"][m]
            assert ms["n"] == 2 and math.isfinite(ms["mean"]) and math.isfinite(ms["std"]), (label, m)
    vr = on_disk["paired"]["vs Random"]
    assert set(vr) == set(on_disk["row_order"]) - {"Random 75%"}
    c = vr["Uncertainty 75%"]["minADE"]
    assert c["ci_low"] <= c["mean"] <= c["ci_high"]
    report = (out / "report.md").read_text()
    for label in on_disk["row_order"]:
        assert f"| {label} |" in report
    assert "Spearman" in report and "Behaviour mix" in report
    # behaviour mix against the pool, and the investigation numbers
    bm = on_disk["behaviour_mix"]
    assert bm and abs(sum(bm["pool"].values()) - 1.0) < 1e-6
    assert set(bm["selections"]) == {"random", "error", "uncertainty", "uncertainty-diverse"}
    assert on_disk["investigation"]["picks"]["error"]["overlap_with_error_picks"]["mean"] == pytest.approx(1.0)
    # the selections went through the catalogue, sized 25 % of the training pool
    from storage.catalogue import Catalogue

    n_add = on_disk["splits"]["n_add"]
    assert n_add == round(0.25 * on_disk["splits"]["n_pool"])
    with Catalogue(on_disk["catalogue"]) as cat:
        sels = cat.list_selections()
        assert len(sels) == 2 * 4 and all(s.count == n_add for s in sels)
        assert len(cat.list_runs()) == 2
    for seed in ("0", "1"):
        for strat, info in on_disk["per_seed"][seed]["selections"].items():
            man = json.loads((out / f"seed-{seed}" / "selections" / f"{strat}.json").read_text())
            assert man["content_sha256"] == info["content_sha256"]
            split = json.loads((out / f"seed-{seed}" / "split.json").read_text())
            assert set(man["scenario_ids"]) <= set(split["unlabelled"])  # never from the seed split ...
            splits = json.loads((out / "splits.json").read_text())
            assert not set(man["scenario_ids"]) & (set(splits["test"]) | set(splits["val"]))  # ... or held-out sets


def test_rerunning_a_finished_experiment_redoes_nothing(corpus, finished):
    out, res = finished
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*.pt")}
    state = json.loads((out / "state.json").read_text())
    assert {"version", "config", "steps", "created_at"} <= set(state) and state["version"] == 1  # the layout resumed
    assert "seed0/score" in state["steps"] and "seed1/select/uncertainty" in state["steps"]
    again = run_importance_sampling(_cfg(corpus), out)
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*.pt")} == before
    after = json.loads((out / "state.json").read_text())
    for step, info in state["steps"].items():
        if step != "report":
            assert after["steps"][step]["finished_at"] == info["finished_at"], step
    assert again["rows"] == res["rows"]


def test_a_run_carries_over_to_a_fresh_out_through_its_seed_records(corpus, finished, tmp_path):
    """Only the seeds' records (no models, shards, scores or state) -> the same results, nothing trained."""
    out, ref = finished
    records = tmp_path / "records"
    records.mkdir()
    for seed in (0, 1):
        shutil.copy(out / f"seed-{seed}" / "record.json", records / f"seed-{seed}.json")
    fresh = tmp_path / "fresh"
    res = run_importance_sampling(_cfg(corpus), fresh, records=records)
    assert not list(fresh.rglob("*.pt")) and not (fresh / "seed-0" / "models").exists()
    for key in ("rows", "paired", "investigation", "label_efficiency", "error_per_byte", "per_seed"):
        assert res[key] == ref[key], key
    assert (fresh / "seed-1" / "record.json").exists()  # copied into the new out too

    # an interim report from the seeds that have a record; nothing is trained
    partial = tmp_path / "partial"
    partial.mkdir()
    shutil.copy(records / "seed-0.json", partial / "seed-0.json")
    with pytest.raises(EmptyInputError, match="no seed record"):
        run_importance_sampling(_cfg(corpus), tmp_path / "none", records=tmp_path / "nothing", report_only=True)
    interim = run_importance_sampling(_cfg(corpus), tmp_path / "interim", records=partial, report_only=True)
    assert interim["seeds"] == [0] and interim["interim"] == {"seeds_missing": [1], "seeds_planned": [0, 1]}
    assert interim["per_seed"]["0"] == ref["per_seed"]["0"]
    assert "Interim report: 1 of the 2 planned seeds" in (tmp_path / "interim" / "report.md").read_text()
    assert not list((tmp_path / "interim").rglob("*.pt"))

    # a record is only used for its own configuration, splits and seed split
    with pytest.raises(DataError, match="another configuration.*lr"):
        run_importance_sampling(_cfg(corpus, lr=2e-3), tmp_path / "other-lr", records=records)
    rec = json.loads((records / "seed-1.json").read_text())
    rec["seed_ids"] = rec["seed_ids"][1:]
    (records / "seed-1.json").write_text(json.dumps(rec))
    with pytest.raises(DataError, match="seed split") as e:
        run_importance_sampling(_cfg(corpus), tmp_path / "tampered", records=records)
    assert "seed-1.json" in str(e.value)
    # ... and data: the same ids with other content is refused; a record from before the digest is not
    rec = json.loads((out / "seed-0" / "record.json").read_text())
    assert len(rec["data_sha256"]) == 64
    one = tmp_path / "one-record"
    one.mkdir()
    (one / "seed-0.json").write_text(json.dumps({**rec, "data_sha256": "0" * 64}))
    with pytest.raises(DataError, match="other data") as e:
        run_importance_sampling(_cfg(corpus), tmp_path / "other-data", records=one, report_only=True)
    assert e.value.field == "data_sha256"
    (one / "seed-0.json").write_text(json.dumps({k: v for k, v in rec.items() if k != "data_sha256"}))
    assert run_importance_sampling(_cfg(corpus), tmp_path / "old-record", records=one,
                                   report_only=True)["per_seed"]["0"] == ref["per_seed"]["0"]


def test_a_seed_in_progress_carries_over_to_a_fresh_machine(corpus, finished, tmp_path):
    """A run cancelled inside seed 1 leaves that seed's finished trainings in the records directory
    (the Base with its weights, every other row as JSON with its test evaluation); a fresh ``out``
    with only that directory takes them instead of training them and ends with the same figures."""
    from curator.experiment.carry import carry_dir, training_identity
    from curator.experiment.training import training_task

    _, ref = finished
    records = tmp_path / "records"
    stop = {"hit": False}

    def on_progress(frac, msg):
        stop["hit"] = stop["hit"] or "seed 1: uncertainty epoch 1/2" in msg

    with pytest.raises(Cancelled):
        run_importance_sampling(_cfg(corpus), tmp_path / "machine-a", records=records, on_progress=on_progress,
                                should_cancel=lambda: stop["hit"])
    partial = carry_dir(records, 1)
    assert (records / "seed-0.json").exists() and not carry_dir(records, 0).exists()  # seed 0 finished
    assert sorted(p.name for p in partial.iterdir()) == ["base", "base.json", "error.json", "random.json",
                                                         "uncertainty.inflight"]
    # the finished rows travel without weights; the Base with its own, the one in flight with its latest epoch
    assert sorted(str(p.relative_to(partial)) for p in partial.rglob("*.pt")) == [
        "base/model.pt", "uncertainty.inflight/last.pt", "uncertainty.inflight/model.pt"]
    assert json.loads((partial / "uncertainty.inflight/identity.json").read_text())["epochs"] == 1
    assert json.loads((partial / "random.json").read_text())["evaluation"]["metrics"]["random"]["minADE"] > 0
    first_epoch = json.loads((tmp_path / "machine-a/seed-1/models/uncertainty/history.json").read_text())["history"][0]
    _check_status_of_the_cancelled_run(tmp_path / "machine-a", records)

    fresh, said = tmp_path / "machine-b", []
    res = run_importance_sampling(_cfg(corpus), fresh, records=records, on_progress=lambda f, m: said.append(m))
    steps = json.loads((fresh / "state.json").read_text())["steps"]
    assert {n for n in ("base", "random", "error", "uncertainty", "full-base")
            if steps[f"seed1/train/{n}"].get("carried_from")} == {"base", "random", "error"}
    assert not (fresh / "seed-1/models/random/model.pt").exists()  # taken, not trained
    assert any("seed 1: uncertainty resumes after epoch 1" in m for m in said)  # not trained from epoch 0
    assert json.loads((fresh / "seed-1/models/uncertainty/history.json").read_text())["history"][0] == first_epoch
    assert not partial.exists() and (records / "seed-1.json").exists()  # the record replaces it
    for label in ref["row_order"]:
        for m, ms in ref["rows"][label]["metrics"].items():
            assert res["rows"][label]["metrics"][m]["values"] == pytest.approx(ms["values"], rel=1e-6, abs=1e-9), \
                (label, m)
    assert res["per_seed"]["1"]["trainings"] == ref["per_seed"]["1"]["trainings"]

    # the identity: other start weights, another learning rate or other training ids carry nothing
    base = fresh / "seed-1/models/base/model.pt"
    other = tmp_path / "machine-a/seed-0/models/base/model.pt"  # another Base
    task = lambda cfg, init, ids: training_task(cfg, tmp_path / "x", 1, "random", ids, init, "sel")  # noqa: E731
    ids, val = ["a", "b"], ["v"]
    mine = training_identity(task(_cfg(corpus), base, ids), val)
    assert mine == training_identity(task(_cfg(corpus), base, ids[::-1]), val)
    for other_task in (task(_cfg(corpus), other, ids), task(_cfg(corpus, lr=2e-3), base, ids), task(_cfg(corpus), base, ids[:1])):
        assert training_identity(other_task, val) != mine
    assert training_identity(task(_cfg(corpus), base, ids), ["w"]) != mine
    from storage.shards import iter_corpus, write_corpus

    scenes = list(iter_corpus(corpus))
    write_corpus(tmp_path / "rewritten", scenes, "synthetic", shard_size=7)  # same content, other files
    assert training_identity(task(_cfg(tmp_path / "rewritten"), base, ids), val) == mine
    scenes[3].positions = scenes[3].positions + 1e-9  # the same ids, one scenario's content different
    write_corpus(tmp_path / "nudged", scenes, "synthetic", shard_size=12)
    assert training_identity(task(_cfg(tmp_path / "nudged"), base, ids), val) != mine


def _check_status_of_the_cancelled_run(out: Path, records: Path) -> None:
    """``curator experiment status`` of a run cancelled in seed 1's Uncertainty: seed 0 from its record,
    seed 1's finished rows with their kept epoch, the one in flight with its epoch, the rest waiting."""
    from curator.experiment.status import run_status

    status = run_status(out, seeds=2, records=records)
    s0, s1 = ({r["row"]: r for r in p["rows"]} for p in status["seeds"])
    assert all(r["state"] == "done" and r["from"] == "record" for r in s0.values())
    assert {n for n, r in s1.items() if r["state"] == "done"} == {"base", "random", "error"}
    assert s1["uncertainty"]["state"] == "in flight" and s1["uncertainty"]["epochs"] == 1
    rest = [r for n, r in s1.items() if n not in ("base", "random", "error", "uncertainty")]
    assert {r["state"] for r in rest} == {"waiting"}
    history = json.loads((out / "seed-1/models/random/history.json").read_text())["history"]
    kept = min(history, key=lambda e: e["val_minFDE"])
    assert (s1["random"]["kept_epoch"], s1["random"]["val_minFDE"]) == (kept["epoch"], kept["val_minFDE"])
    assert s1["random"]["train_hours"] == round(sum(e["seconds"] for e in history) / 3600, 2)
    assert status["trainings"]["in flight"] == 1 and not status["report"]
    assert not any("history" in r for p in status["seeds"] for r in p["rows"])  # only when asked for
    # what is left: each row of seed 1 not done as seed 0's row of its name took, less what it spent
    left = sum(max(s0[n]["train_hours"] - (r.get("train_hours") or 0.0), 0.0)
               for n, r in s1.items() if r["state"] != "done")
    assert status["left"] == {"train_hours": round(left, 1), "wall_hours": round(left, 1), "workers": 1}
    assert run_status(out, seeds=2, records=records, workers=2)["left"]["wall_hours"] == round(left / 2, 1)

    from curator.experiment.status import plot_status

    with_curves = run_status(out, seeds=2, records=records, histories=True)
    rows = {r["row"]: r for r in with_curves["seeds"][1]["rows"]}
    assert rows["random"]["history"] == history and len(rows["uncertainty"]["history"]) == 1
    png = plot_status(with_curves, out / "curves.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_hours_left_takes_each_row_from_its_peers_then_its_budget_then_all_by_training_set_size():
    from curator.experiment.status import hours_left, row_sizes

    def seed(*rows):
        return {"rows": [{"row": n, "state": st, **({"train_hours": h} if h is not None else {})}
                         for n, st, h in rows]}

    assert hours_left([seed(("base", "in flight", 0.5), ("random+10", "waiting", None))]) is None
    per_seed = [seed(("base", "done", 1.0), ("random+10", "done", 2.0), ("error+10", "done", 4.0)),
                seed(("base", "done", 3.0), ("random+10", "in flight", 0.5), ("error+10", "waiting", None)),
                seed(("base", "in flight", 2.5), ("uncertainty+10", "waiting", None),
                     ("full-base", "waiting", None))]
    # random+10: its peer 2.0 - 0.5; error+10: its peer 4.0; base: median(1, 3) - 2.5 -> 0 (not below);
    # uncertainty+10: its budget's median(2, 4) = 3; full-base: no peer, no budget -> median of all, 2.5
    assert hours_left(per_seed, workers=2) == {"train_hours": 1.5 + 4.0 + 0.0 + 3.0 + 2.5,
                                               "wall_hours": round(11.0 / 2, 1), "workers": 2}
    # with training-set sizes (fractions of the pool) a row without peers is priced per unit of data:
    # median(1/0.3, 2/0.4, 4/0.4, 3/0.3) = 7.5 per pool, times full-base's 1.0
    sizes = {"base": 0.3, "random+10": 0.4, "error+10": 0.4, "uncertainty+10": 0.4, "full-base": 1.0}
    assert hours_left(per_seed, workers=1, sizes=sizes)["train_hours"] == 1.5 + 4.0 + 0.0 + 3.0 + 7.5
    # the sizes a run's configuration gives: the seed split, plus each budget, the whole pool for Full
    cfg = ExperimentConfig(data=["d"], seed_fraction=0.3, budgets=[0.1, 0.5], strategies=["random", "error"]).validate()
    assert row_sizes(cfg) == pytest.approx({"base": 0.3, "random+10": 0.4, "error+10": 0.4, "random+50": 0.8,
                                            "error+50": 0.8, "full-scratch": 1.0, "full-base": 1.0})


def test_experiment_status_of_a_finished_run_and_of_a_directory_that_is_none(corpus, finished, tmp_path):
    out, _ = finished
    run = [sys.executable, "-m", "curator.cli", "experiment", "status", "--out"]
    p = subprocess.run([*run, str(out), "--seeds", "2", "--json"], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stderr
    status = json.loads(p.stdout)
    assert status["report"] and status["trainings"] == {"done": 2 * status["rows_per_seed"], "in flight": 0,
                                                        "waiting": 0}
    from curator.experiment.runner import model_names

    assert [r["row"] for r in status["seeds"][0]["rows"]] == model_names(_cfg(corpus))
    table = subprocess.run([*run, str(out), "--seeds", "2"], capture_output=True, text=True,
                           timeout=120).stdout
    assert "seed 1: " in table and "| base | done |" in table
    p = subprocess.run([*run, str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "state.json" in p.stderr and p.stderr.strip().count("\n") == 0


def test_trainings_finished_before_carrying_was_on_are_carried_when_it_is(corpus, tmp_path):
    """A run started without a records directory, resumed with one: the trainings it had finished are
    carried then (with their evaluation), beside the ones that finish after."""
    from curator.experiment.carry import carry_dir

    out, records = tmp_path / "run", tmp_path / "records"
    for marker, recs in (("seed 1: uncertainty epoch 1/2", None), ("seed 1: uncertainty-diverse epoch 1/2", records)):
        stop = {"hit": False}

        def on_progress(frac, msg, marker=marker, stop=stop):
            stop["hit"] = stop["hit"] or marker in msg

        with pytest.raises(Cancelled):
            run_importance_sampling(_cfg(corpus), out, records=recs, on_progress=on_progress,
                                    should_cancel=lambda stop=stop: stop["hit"])
    assert sorted(p.name for p in carry_dir(records, 1).iterdir()) == [
        "base", "base.json", "error.json", "random.json", "uncertainty-diverse.inflight", "uncertainty.json"]
    steps = json.loads((out / "state.json").read_text())["steps"]
    assert {"seed1/eval/random", "seed1/eval/error", "seed1/eval/uncertainty"} <= set(steps)


@pytest.mark.slow
def test_full_from_scratch_kept_in_the_records_is_shared_on_a_fresh_machine(corpus, tmp_path):
    """The i.i.d. run's records keep its Full-from-scratch weights (seed-<s>.scratch/); the shift
    run takes the model from there, with no out directory of the other run in sight."""
    from curator.experiment.carry import scratch_dir

    records = tmp_path / "iid-records"
    run_importance_sampling(_cfg(corpus, seeds=1), tmp_path / "iid", records=records)
    kept = scratch_dir(records, 0)
    assert (kept / "model.pt").read_bytes() == (tmp_path / "iid/seed-0/models/full-scratch/model.pt").read_bytes()
    assert not (records / "seed-0.partial").exists() and (records / "seed-0.json").exists()
    shutil.rmtree(tmp_path / "iid")  # the other machine is gone; its records remain
    shift = {"scenario": "shift", "seed_locations": ["straight", "three_way"], "seeds": 1}
    run_importance_sampling(_cfg(corpus, **shift), tmp_path / "shift", share_scratch_from=records,
                            records=tmp_path / "shift-records")
    state = json.loads((tmp_path / "shift" / "state.json").read_text())["steps"]
    assert state["seed0/train/full-scratch"]["shared_from"] == str(kept)
    assert (tmp_path / "shift/seed-0/models/full-scratch/model.pt").read_bytes() == (kept / "model.pt").read_bytes()
    assert not scratch_dir(tmp_path / "shift-records", 0).exists()  # a taken model is not kept twice
    # another learning rate: not the same training, trained here
    run_importance_sampling(_cfg(corpus, **shift, lr=2e-3), tmp_path / "other", share_scratch_from=records)
    other = json.loads((tmp_path / "other" / "state.json").read_text())["steps"]
    assert "shared_from" not in other["seed0/train/full-scratch"]


def test_cancel_mid_training_then_resume_reproduces_the_uninterrupted_run(corpus, finished, tmp_path):
    """Same seed -> the same manifests (content_sha256); a cancel after the first epoch of seed 0's
    Random training, then a rerun that finishes without redoing the finished steps."""
    ref_out, ref = finished
    out = tmp_path / "run"
    flag = {"hit": False}

    def on_progress(frac, msg):
        if "random epoch 1/2" in msg:
            flag["hit"] = True

    with pytest.raises(Cancelled):
        run_importance_sampling(_cfg(corpus), out, on_progress=on_progress, should_cancel=lambda: flag["hit"])
    state = json.loads((out / "state.json").read_text())
    assert "seed0/train/base" in state["steps"] and "seed0/train/random" not in state["steps"]
    assert len(json.loads((out / "seed-0/models/random/history.json").read_text())["history"]) == 1
    for strat in ("random", "error", "uncertainty", "uncertainty-diverse"):  # reproducible selections
        a = json.loads((out / "seed-0" / "selections" / f"{strat}.json").read_text())
        b = json.loads((ref_out / "seed-0" / "selections" / f"{strat}.json").read_text())
        assert a["content_sha256"] == b["content_sha256"], strat
    base_mtime = (out / "seed-0/models/base/model.pt").stat().st_mtime_ns
    finished_at = {k: v["finished_at"] for k, v in state["steps"].items()}
    res = run_importance_sampling(_cfg(corpus), out)
    assert (out / "seed-0/models/base/model.pt").stat().st_mtime_ns == base_mtime
    after = json.loads((out / "state.json").read_text())["steps"]
    assert all(after[k]["finished_at"] == v for k, v in finished_at.items())
    assert len(json.loads((out / "seed-0/models/random/history.json").read_text())["history"]) == 2
    for label in ref["row_order"]:  # the resumed training continued exactly where it stopped
        for m, ms in ref["rows"][label]["metrics"].items():
            assert res["rows"][label]["metrics"][m]["values"] == pytest.approx(ms["values"], rel=1e-6, abs=1e-9), \
                (label, m)


@pytest.mark.slow
def test_two_training_processes_give_the_same_numbers(corpus, finished, tmp_path):
    """Two workers: the Base beside Full from scratch, the evaluation shared out; the same figures."""
    ref_out, ref = finished
    out = tmp_path / "par"
    res = run_importance_sampling(_cfg(corpus, workers=2), out)
    for label in ref["row_order"]:
        for metric in ("minADE", "minFDE", "ECE", "minADE_RAUC"):
            assert res["rows"][label]["metrics"][metric]["values"] == pytest.approx(
                ref["rows"][label]["metrics"][metric]["values"], rel=1e-6), (label, metric)
    def leaves(groups: dict) -> dict:  # {(model, kind, group, metric): value}
        return {(m, k, g, q): v for m, kinds in groups.items() for k, gs in kinds.items()
                for g, vals in gs.items() for q, v in vals.items()}

    for seed in ("0", "1"):
        a, b = leaves(res["per_seed"][seed]["groups"]), leaves(ref["per_seed"][seed]["groups"])
        assert a and a.keys() == b.keys() and a == pytest.approx(b, rel=1e-6)
    assert sorted(p.name for p in (out / "seed-0" / "eval").iterdir() if p.is_dir()) == ["share-0", "share-1"]
    # Full from scratch was started with the Base, not with the rows that continue from it: its training
    # began (config.json) before Full from Base's. (Not "before the Base ended": on a loaded box the
    # spawned worker can take as long to start as the tiny Base takes to train; seen once in CI.)
    models = out / "seed-0" / "models"
    started = {n: (models / n / "config.json").stat().st_mtime_ns for n in ("full-scratch", "full-base")}
    assert started["full-scratch"] < started["full-base"]


@pytest.mark.slow
def test_demo_runs_protocol_v2_at_a_tiny_size(tmp_path, capsys):
    from curator.demo import run_demo

    res = run_demo(tmp_path / "demo", fresh=True, seeds=2, workers=1, scenarios=40,
                   overrides={**{k: v for k, v in TINY.items() if k != "seeds"}, "epochs": 1})
    text = capsys.readouterr().out
    assert "| Uncertainty 55% |" in text and "| U+novelty 55% |" in text and "differs from Random?" in text
    assert "differ from Random with 95 % confidence" in text and "not distinguishable from Random" in text
    assert "serve --host 127.0.0.1 --port 8000" in text and "done in" in text
    assert (tmp_path / "demo" / "catalogue.db").exists()
    assert len(res["row_order"]) == 9  # Base, six strategies at +25 %, Full from scratch and from Base
    assert res["config"]["val_data"] and res["config"]["test_data"]  # separately seeded corpora


# ------------------------------------------------------------------------------------------------
# protocol v2: budgets (learning curve), the shift scenario, novelty rows, paired intervals vs Random
# ------------------------------------------------------------------------------------------------
V2 = {**TINY, "epochs": 1, "seed_fraction": 0.3, "budgets": [0.1, 0.25], "schedule": "plateau",
      "plateau_patience": 1, "min_delta": 5e-3, "strategies": ["random", "uncertainty", "novelty"], "full": ["base"],
      "scenario": "shift", "seed_locations": ["straight", "three_way"]}


def _map_kinds(corpus: Path) -> dict[str, str]:
    """Map layout of every scenario, read from the decoded scenarios (not the shard index the runner reads)."""
    from storage.shards import iter_corpus

    return {scn.scenario_id: scn.city.removeprefix("synth-") for scn in iter_corpus(corpus)}


def test_shift_seed_split_draws_only_from_the_allowed_locations(corpus):
    from curator.experiment.splits import plan_splits, seed_split

    kinds = _map_kinds(corpus)
    cfg = _cfg(corpus, **{k: V2[k] for k in ("seed_fraction", "budgets", "scenario", "seed_locations")})
    sp = plan_splits(cfg)
    assert set(kinds[i] for i in sp["pool"]) > {"straight", "three_way"}  # the pool holds the other maps too
    for seed in (0, 1, 2):
        seed_ids, unlabelled = seed_split(sp, seed)
        assert len(seed_ids) == sp["n_seed"] == round(0.3 * sp["n_pool"])
        assert {kinds[i] for i in seed_ids} <= {"straight", "three_way"}
        assert not set(seed_ids) & set(unlabelled) and set(seed_ids) | set(unlabelled) == set(sp["pool"])
        assert {kinds[i] for i in unlabelled} >= {"curve", "four_way"}
    assert seed_split(sp, 0) != seed_split(sp, 1)  # every seed draws its own seed split
    assert sp["n_adds"] == {"0.1": round(0.1 * sp["n_pool"]), "0.25": round(0.25 * sp["n_pool"])}
    iid = plan_splits(_cfg(corpus, seed_fraction=0.3, budgets=[0.1, 0.25]))
    seen = {kinds[i] for seed in range(3) for i in seed_split(iid, seed)[0]}
    assert seen > {"straight", "three_way"}  # i.i.d.: the seed split comes from every layout


def test_v2_config_errors_name_the_field(corpus):
    for bad, field in (({"budgets": [0.1, 0.8]}, "budgets"), ({"budgets": [0.0]}, "budgets"),
                       ({"scenario": "shift"}, "seed_locations"), ({"scenario": "drift"}, "scenario"),
                       ({"seed_locations": ["straight"]}, "seed_locations"), ({"schedule": "sawtooth"}, "schedule"),
                       ({"strategies": ["novelty", "magic"]}, "strategies")):
        with pytest.raises(ValueRangeError) as e:
            _cfg(corpus, seed_fraction=0.3, **bad)
        assert e.value.field == field, (bad, str(e.value))
    from curator.experiment.splits import plan_splits

    with pytest.raises(DataError, match="do not occur in the training pool") as e:
        plan_splits(_cfg(corpus, scenario="shift", seed_locations=["roundabout"]))
    assert e.value.field == "seed_locations"


def test_v2_driving_trains_with_the_longer_patience_of_protocol_change_8(tmp_path):
    from curator.experiment.protocol_v2 import v2_config

    data = {k: tmp_path / k for k in ("pool", "val", "test")}
    driving = ExperimentConfig.from_dict(v2_config("driving", "shift", data))
    pedestrian = ExperimentConfig.from_dict(v2_config("pedestrian", "shift", data))
    # the pedestrian runs (done, records committed) keep the reference schedule they ran with
    assert (pedestrian.plateau_patience, pedestrian.patience, pedestrian.min_delta) == (2, 6, 5e-3)
    assert (driving.plateau_patience, driving.patience, driving.min_delta) == (8, 20, 5e-3)
    assert (driving.schedule, driving.lr, driving.epochs) == (pedestrian.schedule, pedestrian.lr, pedestrian.epochs)


def test_reach_fraction_interpolates_the_learning_curve():
    from curator.experiment.efficiency import label_efficiency, reach_fraction

    # Base 2.0 at 0, 1.6 at +10 %, 1.2 at +25 %: the target 1.4 is crossed halfway between 10 and 25 %
    assert reach_fraction([(0.0, 2.0), (0.1, 1.6), (0.25, 1.2)], 1.4) == pytest.approx(0.175)
    assert reach_fraction([(0.0, 2.0), (0.1, 1.6)], 1.5) is None
    assert reach_fraction([(0.0, 1.0), (0.1, 1.6)], 1.5) == 0.0
    eff = label_efficiency(2.0, {"random": [(0.1, 1.9)], "uncertainty": [(0.1, 1.6), (0.25, 1.2)]}, 1.4, 0.3)
    assert not eff["random"]["reached"] and eff["random"]["best_minADE"] == 1.9
    assert eff["uncertainty"]["labelled_fraction"] == pytest.approx(0.475)


def test_random_at_equal_agents_interpolates_randoms_curve_per_seed():
    """Hand example: Random's per-seed curve in labelled agents, read at the row's agents; a row beyond
    the curve is not matched; the pairs' interval is scipy's paired t interval."""
    from scipy import stats

    from curator.experiment.efficiency import random_at_equal_agents

    rows = {"Base": {"agents": [100, 100, 100], "minADE": [2.0, 2.1, 1.9]},
            "Random +10": {"agents": [140, 150, 130], "minADE": [1.8, 1.8, 1.7]},
            "Random +25": {"agents": [200, 210, 190], "minADE": [1.5, 1.6, 1.4]},
            "U +10": {"agents": [170, 180, 160], "minADE": [1.6, 1.7, 1.5]},
            "U +25": {"agents": [260, 205, 185], "minADE": [1.3, 1.5, 1.35]}}
    eq = random_at_equal_agents(rows, ["Base", "Random +10", "Random +25"], ["U +10", "U +25"])
    # U +10, seed 0: 170 agents lies halfway between Random's 140 (1.8) and 200 (1.5): 1.65
    want = [1.65, 1.8 - 0.2 * 30 / 60, 1.7 - 0.3 * 30 / 60]
    got = [1.6, 1.7, 1.5]
    ci = stats.ttest_rel(got, want).confidence_interval(0.95)
    assert eq["U +10"]["mean"] == pytest.approx(np.mean(np.subtract(got, want)))
    assert (eq["U +10"]["ci_low"], eq["U +10"]["ci_high"]) == pytest.approx((ci.low, ci.high))
    assert eq["U +10"]["seeds_matched"] == 3 and eq["U +10"]["labelled_agents"] == pytest.approx(170)
    # U +25, seed 0 has 260 agents, beyond Random's 200: only seeds 1 and 2 are matched
    assert eq["U +25"]["seeds_matched"] == 2 and eq["U +25"]["n"] == 2
    # seed 1: 205 agents, 55/60 of the way from 150 (1.8) to 210 (1.6); seed 2: 185, from 130 (1.7) to 190 (1.4)
    assert eq["U +25"]["mean"] == pytest.approx(np.mean([1.5 - (1.8 - 0.2 * 55 / 60), 1.35 - (1.7 - 0.3 * 55 / 60)]))


@pytest.fixture(scope="module")
def v2_finished(corpus, tmp_path_factory) -> tuple[Path, dict, ExperimentConfig]:
    cfg = _cfg(corpus, **V2)
    out = tmp_path_factory.mktemp("exp") / "v2"
    return out, run_importance_sampling(cfg, out), cfg


def test_v2_every_strategy_adds_the_same_budget_and_is_paired_with_random(v2_finished):
    from scipy import stats

    out, res, cfg = v2_finished
    n_pool, n_seed = res["splits"]["n_pool"], res["splits"]["n_seed"]
    assert res["row_order"] == ["Base (30%)", "Random 40%", "Uncertainty 40%", "Novelty 40%", "Random 55%",
                                "Uncertainty 55%", "Novelty 55%", "Full 100% (from Base)"]
    for seed in ("0", "1"):
        split = json.loads((out / f"seed-{seed}" / "split.json").read_text())
        for budget in (0.1, 0.25):
            for strat in cfg.strategies:
                man = json.loads((out / f"seed-{seed}" / "selections" / f"{strat}+{100 * budget:g}.json").read_text())
                assert len(man["scenario_ids"]) == round(budget * n_pool)  # every row adds the same count
                assert set(man["scenario_ids"]) <= set(split["unlabelled"])
                assert res["per_seed"][seed]["trainings"][f"{strat}+{100 * budget:g}"]["num_train"] == \
                    n_seed + round(budget * n_pool)
    # the Novelty rows ranked by the Base's latent density, fitted into the Base checkpoint
    from model.checkpoint import load_model

    base = load_model(out / "seed-0" / "models" / "base" / "model.pt")
    assert base.novelty is not None
    assert base.meta["mode_calibration"] == "nll"  # the rule docs/protocol-v2.md fixed, not train's default
    man = json.loads((out / "seed-0" / "selections" / "novelty+10.json").read_text())
    assert "novelty" in json.dumps(man["inputs"])
    # paired 95 % intervals against Random at the same budget (Base / Full: at +25 %), checked
    # against scipy's own paired t test
    per_seed = [res["per_seed"][s]["metrics"] for s in ("0", "1")]
    for label, c in res["paired"]["vs Random"].items():
        row = res["rows"][label]
        partner = c["against"]
        assert partner == (f"random+{100 * row['budget']:g}" if row["strategy"] else "random+25")
        x = [m[row["model"]]["minADE"] for m in per_seed]
        y = [m[partner]["minADE"] for m in per_seed]
        ci = stats.ttest_rel(x, y).confidence_interval(0.95)
        assert c["minADE"]["ci_low"] == pytest.approx(ci.low, rel=1e-9, abs=1e-12)
        assert c["minADE"]["ci_high"] == pytest.approx(ci.high, rel=1e-9, abs=1e-12)
    # one epoch cap: every training is reported as capped, not as early-stopped
    assert all(r["training"]["capped"] == 2 for r in res["rows"].values())


def test_v2_reports_groups_efficiency_and_the_learning_curve(v2_finished, corpus):
    out, res, _ = v2_finished
    splits = json.loads((out / "splits.json").read_text())
    kinds = _map_kinds(corpus)
    base = res["rows"]["Base (30%)"]
    locs = base["groups"]["location"]
    assert set(locs) == {kinds[i] for i in splits["test"]}
    assert sum(g["agents"]["mean"] for g in locs.values()) == res["test_agents"]
    assert set(base["groups"]["behaviour"]) and "lane_keeping" in base["groups"]["behaviour"]
    assert set(res["label_efficiency"]) == {"random", "uncertainty", "novelty"}
    epb = res["error_per_byte"]
    assert epb["Random 55%"]["labelled_MB"] > epb["Random 40%"]["labelled_MB"] > epb["Base (30%)"]["labelled_MB"]
    assert res["location_mix"]["seed_split"]["four_way"] == 0.0 and res["location_mix"]["seed_split"]["curve"] == 0.0
    # labelled scored agents, counted again from the scenarios themselves
    from storage.shards import iter_corpus

    scored = {s.scenario_id: int(s.scored_mask.sum()) for s in iter_corpus(corpus)}
    recs = [json.loads(p.read_text()) for p in sorted(out.glob("seed-*/record.json"))]
    assert len(recs) == len(res["per_seed"])
    from curator.steps import git_commit

    assert all(r["written_at_commit"] == git_commit() for r in recs)
    for label, name in (("Uncertainty 55%", "uncertainty+25"), ("Random 40%", "random+10")):
        picks = [i for r in recs for i in r["manifests"][name]["scenario_ids"]]
        assert epb[label]["agents_per_added_scenario"] == pytest.approx(sum(scored[i] for i in picks) / len(picks))
        assert epb[label]["labelled_agents"] == pytest.approx(
            np.mean([sum(scored[i] for i in r["seed_ids"] + r["manifests"][name]["scenario_ids"]) for r in recs]))
    assert epb["Base (30%)"]["agents_per_added_scenario"] is None
    # each row's kept validation minFDE, seed by seed, is the lowest of that seed's recorded curve
    for label in ("Base (30%)", "Uncertainty 55%", "Full 100% (from Base)"):
        name = res["rows"][label]["model"]
        want = [min(e["val_minFDE"] for e in r["histories"][name]) for r in recs]
        assert res["rows"][label]["training"]["best_val_minFDE_per_seed"] == pytest.approx(want, rel=1e-12)
        assert res["rows"][label]["training"]["best_val_minFDE"]["mean"] == pytest.approx(np.mean(want))
    eq = res["at_equal_agents"]
    assert set(eq) == {"Uncertainty 40%", "Novelty 40%", "Uncertainty 55%", "Novelty 55%"}
    assert eq["Uncertainty 55%"]["labelled_agents"] == pytest.approx(epb["Uncertainty 55%"]["labelled_agents"])
    assert 0 <= eq["Uncertainty 55%"]["seeds_matched"] <= eq["Uncertainty 55%"]["seeds"] == len(recs)
    # per-group differences against Random (exploratory), checked against scipy's paired t test
    from scipy import stats

    loc = sorted(locs)[0]
    c = res["paired_groups"]["location"]["Uncertainty 40%"][loc]
    x = [res["per_seed"][sd]["groups"]["uncertainty+10"]["location"][loc]["minADE"] for sd in ("0", "1")]
    y = [res["per_seed"][sd]["groups"]["random+10"]["location"][loc]["minADE"] for sd in ("0", "1")]
    ci = stats.ttest_rel(x, y).confidence_interval(0.95)
    assert (c["ci_low"], c["ci_high"]) == pytest.approx((ci.low, ci.high), rel=1e-9, abs=1e-12)
    assert "Random 40%" not in res["paired_groups"]["location"] and "Base (30%)" not in res["paired_groups"]["location"]
    report = (out / "report.md").read_text()
    for head in ("differs from Random?", "validation minFDE (kept epoch)",
                 "Validation minFDE at the kept epoch, per seed", "Label efficiency", "Error per stored byte",
                 "scored agents per added scenario",
                 "At equal labelled agents (exploratory)",
                 "Test minADE per location",
                 "Test minADE per behaviour", "Location mix", "against Random per location (exploratory)",
                 "four_way (new)"):
        assert head in report, head
    assert (out / "learning_curves.png").stat().st_size > 0 and (out / "training_curves.png").stat().st_size > 0


def test_v2_shift_reports_how_well_each_signal_tells_the_new_locations_apart(v2_finished, corpus):
    import pandas as pd
    from sklearn.metrics import roc_auc_score

    out, res, _ = v2_finished
    kinds = _map_kinds(corpus)
    nl = res["investigation"]["new_location"]
    assert nl["locations"] == ["curve", "four_way"]  # the layouts the seed split was not drawn from
    for sd, r in res["per_seed"].items():
        got = r["investigation"]["new_location"]
        rows = pd.read_parquet(out / "scores" / f"run={r['scoring_run']}")
        rows = rows[rows.scored]
        new = rows.scenario_id.map(kinds).isin(["curve", "four_way"])
        scen = rows.groupby("scenario_id").agg(n=("u_agent", "size"), **{f: (f, "max") for f in ("u_top", "novelty")})
        scen_new = scen.index.map(kinds).isin(["curve", "four_way"])
        assert got["agents_per_scenario"]["new"] == pytest.approx(scen.n[scen_new].mean())
        for f in ("u_top", "u_agent", "novelty"):  # independent: scikit-learn on the score files
            assert got["auroc"][f]["agent"] == pytest.approx(roc_auc_score(new, rows[f]))
        for f in ("u_top", "novelty"):
            assert got["auroc"][f]["scenario"] == pytest.approx(roc_auc_score(scen_new, scen[f]))
    assert nl["auroc"]["novelty"]["agent"]["n"] == len(res["per_seed"])
    # each training's mode temperature, as its checkpoint holds it, beside the row's wADE
    from model.checkpoint import read_checkpoint

    temps = {}
    for sd, r in res["per_seed"].items():
        for name, t in r["trainings"].items():
            ck = read_checkpoint(out / f"seed-{sd}" / "models" / name / "model.pt")
            assert t["mode_temperature"] == ck["model_config"]["mode_temperature"] > 0
            temps.setdefault(name, []).append(t["mode_temperature"])
    assert res["rows"]["Random 40%"]["training"]["mode_temperature"]["values"] == temps["random+10"]
    assert "## Mode temperature (fitted on validation)" in (out / "report.md").read_text()
    assert "locations the seed split never saw (curve, four_way)" in " ".join(res["findings"])
    assert "New locations in the pool (curve, four_way" in (out / "report.md").read_text()


def test_locations_of_the_pedestrian_recordings_and_the_held_out_stanford_videos():
    from curator.experiment.locations import location_of
    from curator.experiment.protocol_v2 import SHIFT_LOCATIONS, stanford_test_videos

    for stem, loc in (("biwi_eth_train", "eth"), ("biwi_hotel_val", "hotel"), ("crowds_zara01", "zara"),
                      ("crowds_zara03_train", "zara"), ("students001_train", "univ"), ("uni_examples_val", "univ"),
                      ("bookstore_3", "bookstore"), ("deathCircle_0", "deathCircle"), ("nexus_10", "nexus")):
        assert location_of(f"eth-ucy/{stem}", "") == loc, stem
    assert location_of("synthetic", "synth-three_way") == "three_way"
    stanford = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "trajnet" / "train" / "stanford"
    if not stanford.exists():
        pytest.skip("../shared/data is absent")
    held = stanford_test_videos(stanford)
    scenes = [location_of(f"eth-ucy/{p.stem}", "") for p in held]
    assert len(scenes) == len(set(scenes))  # one video per scene ...
    assert "coupa" not in scenes  # ... except coupa, whose only video stays in the pool
    for video in held:  # the scene's (lower) median-size video
        sizes = [p.stat().st_size for p in stanford.glob(video.stem.rsplit("_", 1)[0] + "_*.txt")]
        m = (len(sizes) - 1) // 2
        assert sum(x < video.stat().st_size for x in sizes) <= m, video
        assert sum(x > video.stat().st_size for x in sizes) <= len(sizes) - 1 - m, video
    assert set(SHIFT_LOCATIONS["pedestrian"]) - {"eth", "hotel", "zara", "univ"} < set(scenes) | {"coupa"}


def test_experiment_run_refuses_an_unknown_data_set_in_one_line(tmp_path):
    p = subprocess.run([sys.executable, "-m", "curator.cli", "experiment", "run", "--protocol", "v2", "--dataset",
                        "boats", "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    assert p.stderr.strip().count("\n") == 0 and "dataset" in p.stderr and not (tmp_path / "o").exists()


def test_cancel_while_full_scratch_runs_beside_the_base_then_resume(corpus, finished, tmp_path):
    """Two workers: a cancel during (or right after) the Base terminates the pool with the background
    Full-scratch training in it; the rerun resumes and gives the one-process figures."""
    _, ref = finished
    out = tmp_path / "par"
    flag = {"hit": False}

    def on_progress(frac, msg):
        if "seed 0: base" in msg:  # an epoch or its end: the poll may see both epochs at once
            flag["hit"] = True

    with pytest.raises(Cancelled):
        run_importance_sampling(_cfg(corpus, workers=2), out, on_progress=on_progress,
                                should_cancel=lambda: flag["hit"])
    steps = json.loads((out / "state.json").read_text())["steps"]
    assert "seed0/select/random" not in steps
    res = run_importance_sampling(_cfg(corpus, workers=2), out)
    for label in ref["row_order"]:
        assert res["rows"][label]["metrics"]["minADE"]["values"] == pytest.approx(
            ref["rows"][label]["metrics"]["minADE"]["values"], rel=1e-6), label


def test_the_training_summary_keeps_each_seeds_lowest_validation_minFDE_in_seed_order() -> None:
    from curator.experiment.results import _training_summary

    curve = lambda *v: [{"epoch": i, "val_minFDE": x} for i, x in enumerate(v)]  # noqa: E731
    per_seed = [{"histories": {"random+10": curve(4.6, 4.5, 3.1, 3.2)}},  # crossed a knee, then rose
                {"histories": {}},  # a seed without the row
                {"histories": {"random+10": curve(4.7, 4.55, 4.58)}}]
    t = _training_summary("random+10", per_seed)
    assert t["best_val_minFDE_per_seed"] == [3.1, None, 4.55]
    assert t["best_val_minFDE"]["mean"] == pytest.approx((3.1 + 4.55) / 2) and t["best_val_minFDE"]["n"] == 2


def test_the_largest_trainings_are_handed_out_first() -> None:
    from curator.experiment.training import longest_first

    jobs = [(f"seed0/train/{name}", {"train_ids": list(range(n))})
            for name, n in [("random+10", 3), ("random+50", 10), ("error+25", 5), ("error+50", 10), ("full-base", 20)]]
    order = [step.rsplit("/", 1)[1] for step, _ in longest_first(jobs)]
    assert order == ["full-base", "random+50", "error+50", "error+25", "random+10"]  # ties keep their order


def _same_weights_and_curve(a: Path, b: Path) -> bool:
    """Two checkpoints hold the same weights and validation curve (timings aside)."""
    import torch

    from model.checkpoint import read_checkpoint

    ca, cb = read_checkpoint(a), read_checkpoint(b)
    curve = lambda c: [{k: v for k, v in row.items() if k not in ("seconds", "train_scenes_per_s")}  # noqa: E731
                       for row in c["meta"]["history"]]
    return (ca["state_dict"].keys() == cb["state_dict"].keys()
            and all(torch.equal(ca["state_dict"][k], cb["state_dict"][k]) for k in ca["state_dict"])
            and ca["model_config"] == cb["model_config"] and curve(ca) == curve(cb))


@pytest.mark.slow
def test_full_from_scratch_is_shared_with_the_other_scenario_only_when_it_is_the_same_training(
        corpus, finished, tmp_path):
    """Full from scratch reads neither the seed split nor a Base: a shift run takes the i.i.d. run's
    model (what it would have trained: bit for bit), and a run that differs in what the training
    reads does not."""
    from curator.experiment.training import shared_scratch, training_task

    donor, ref = finished
    shift = {"scenario": "shift", "seed_locations": ["straight", "three_way"], "seeds": 1}
    own = run_importance_sampling(_cfg(corpus, **shift), tmp_path / "own")
    progress: list[float] = []
    shared = run_importance_sampling(_cfg(corpus, **shift), tmp_path / "shared", share_scratch_from=donor,
                                     on_progress=lambda f, m: progress.append(f))
    assert progress == sorted(progress) and progress.index(1.0) == len(progress) - 1  # counted once, not twice
    model = "seed-0/models/full-scratch/model.pt"
    assert _same_weights_and_curve(tmp_path / "own" / model, donor / model)  # the same training, trained again
    assert (tmp_path / "shared" / model).read_bytes() == (donor / model).read_bytes()  # taken, not trained
    state = json.loads((tmp_path / "shared" / "state.json").read_text())["steps"]
    assert state["seed0/train/full-scratch"]["shared_from"] == str(donor / "seed-0" / "models" / "full-scratch")
    assert "shared_from" not in state["seed0/train/full-base"] and "shared_from" not in state["seed0/train/base"]
    label = "Full 100% (scratch)"
    assert shared["rows"][label]["metrics"]["minADE"]["values"][0] == pytest.approx(
        ref["rows"][label]["metrics"]["minADE"]["values"][0], rel=1e-9)
    assert shared["rows"][label]["metrics"]["minADE"]["values"] == own["rows"][label]["metrics"]["minADE"]["values"]
    from curator.experiment import summary_markdown

    row = [line for line in summary_markdown(shared).splitlines() if line.startswith(f"| {label} |")]
    stops_cell = row[0].split(" | ")[-2] if row else ""  # the "epochs (stop)" column
    assert stops_cell.endswith("; 1 shared with the other scenario's run)")
    assert "shared with" not in summary_markdown(own) and "shared with" in (tmp_path / "shared" / "report.md").read_text()
    # what the training reads differs (learning rate, seed, training ids): nothing is shared
    sp = json.loads((donor / "splits.json").read_text())
    ids = sp["pool"]
    base = _cfg(corpus, **shift)
    assert shared_scratch(donor, training_task(base, tmp_path / "x", 0, "full-scratch", ids, None, None), sp["val"])
    for cfg, seed, train_ids in ((_cfg(corpus, **shift, lr=2e-3), 0, ids), (base, 1 + 100, ids),
                                 (base, 0, ids[1:])):
        task = training_task(cfg, tmp_path / "x", seed, "full-scratch", train_ids, None, None)
        assert shared_scratch(donor, task, sp["val"]) is None
    assert shared_scratch(donor, training_task(base, tmp_path / "x", 0, "full-scratch", ids, None, None),
                          sp["val"][1:]) is None
