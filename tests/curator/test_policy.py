"""Curation policies end to end: shards arrive in a watched directory, rounds run as jobs on a worker,
a better model is promoted and a deliberately worse one rejected; a scheduler restart neither skips
nor repeats a round (real SQLite catalogue, real shards, real training)."""

from __future__ import annotations

import time
from datetime import datetime, timedelta

import pytest

from curator.policy import ROUND_STEPS, PolicySpec, round_state, run_round
from curator.score import Cancelled, register_model
from curator.train import TrainConfig, train
from jobs.queue import JobQueue
from jobs.scheduler import PolicyScheduler, due_time
from jobs.worker import Worker
from storage.catalogue import Catalogue
from storage.errors import ValueRangeError
from storage.registry import (claim_round, create_policy, get_policy, list_rounds, model_events, production_model,
                              rollback, set_stage, update_policy)
from storage.shards import write_corpus, write_shard
from storage.synthetic import SyntheticConfig, generate_scenarios

CFG = SyntheticConfig(num_observed=20, num_future=30, min_agents=6, max_agents=10)


def _wait_round(cat, q, policy_id, n, timeout=400):
    t0 = time.time()
    while time.time() - t0 < timeout:
        rounds = list_rounds(cat, policy_id)
        if len(rounds) >= n and all(r.status in ("succeeded", "failed") for r in rounds[:n]):
            return rounds
        time.sleep(0.2)
    raise AssertionError(f"rounds not finished: {[(r.id, r.status) for r in list_rounds(cat, policy_id)]} "
                         f"{[(j.id, j.status, j.error) for j in q.list()]}")


def test_spec_validation_names_the_field():
    with pytest.raises(ValueRangeError, match="schedule"):
        PolicySpec.parse({"source": "/x", "gate": {"validation": "/v"}, "schedule": {}})
    with pytest.raises(ValueRangeError, match="cron"):
        PolicySpec.parse({"source": "/x", "gate": {"validation": "/v"}, "schedule": {"cron": "every day"}})
    with pytest.raises(ValueRangeError, match="retrain.epochs"):
        PolicySpec.parse({"source": "/x", "gate": {"validation": "/v"}, "schedule": {"interval_s": 5},
                          "retrain": {"epochs": 0}})


def test_a_flat_round_checkpoint_of_an_older_version_resumes_at_its_step():
    # before the step log, a round's checkpoint was flat: the results of every finished step and
    # `step`, the last one finished (the run id was saved before scoring finished)
    registered = {"shard_ids": [4, 5], "prod_id": 2, "step": "registered", "run_id": 9}
    assert round_state(registered) == {"steps": {"register": {"shard_ids": [4, 5], "prod_id": 2}},
                                       "partial": {"score": 9}}
    trained = {**registered, "step": "trained", "selection_id": 3, "model_id": 6, "train_scenarios": 40}
    assert round_state(trained) == {"steps": {"register": {"shard_ids": [4, 5], "prod_id": 2},
                                              "score": {"run_id": 9}, "select": {"selection_id": 3},
                                              "retrain": {"model_id": 6, "train_scenarios": 40}}}
    new = round_state(trained)
    assert round_state(new) == new and round_state(None) == {} and round_state({}) == {}


@pytest.mark.slow
def test_two_rounds_promote_then_reject_and_restart_neither_skips_nor_repeats(tmp_path):
    scen = list(generate_scenarios(150, seed=21, config=CFG))
    write_corpus(tmp_path / "base", scen[:30], source="synthetic", shard_size=30)
    write_corpus(tmp_path / "val", scen[30:60], source="synthetic", shard_size=30)
    incoming = tmp_path / "incoming"
    incoming.mkdir()
    cat = Catalogue(f"sqlite:///{tmp_path / 'cat.db'}")
    q = JobQueue(cat, lease_s=30)
    # the first production model: 1 epoch on 8 scenes, without the constant-velocity prior (so an
    # untrained model is far from good and retraining has room to improve)
    small = {"embed_dim": 16, "cv_prior": False}
    base = train(tmp_path / "base", tmp_path / "m0", head="evidential", progress=False,
                 subset=[s.scenario_id for s in scen[:8]],
                 config=TrainConfig(epochs=1, batch_size=8, threads=1), model_overrides=small)
    m0 = register_model(cat, base.model_path)
    set_stage(cat, m0.id, "production", "bootstrap", actor="test")
    spec = {"source": str(incoming), "strategy": "uncertainty", "budget": "0.5", "base_data": str(tmp_path / "base"),
            "retrain": {"init": "current", "epochs": 8, "batch_size": 8, "patience": 50, "lr": 5e-3},
            "gate": {"validation": str(tmp_path / "val"), "tolerances": {"minADE": 0.0}},
            "schedule": {"interval_s": 3600}}
    pol = create_policy(cat, "nightly", PolicySpec.parse(spec).model_dump())
    t0 = datetime.fromisoformat(pol.created_at)
    worker = Worker(cat, tmp_path / "scores", tmp_path / "runs", poll_s=0.1, lease_s=30).start()
    try:
        # night 1: 60 new scenes arrive; the round retrains for 8 epochs on base + half of them -> better
        write_shard(incoming / "day1", scen[60:120])
        s1 = PolicyScheduler(cat, q)
        assert s1.catch_up(now=t0 + timedelta(hours=1, seconds=5)) != []
        assert s1.catch_up(now=t0 + timedelta(hours=1, seconds=50)) == []  # same due time: not again
        r1 = _wait_round(cat, q, pol.id, 1)[0]
        assert r1.status == "succeeded", r1.error
        rep1 = r1.report
        assert rep1["arrived"]["scenarios"] == 60 and rep1["selection"]["count"] == 30
        assert rep1["decision"]["promoted"], rep1
        assert rep1["metrics"]["candidate"]["minADE"] <= rep1["metrics"]["production"]["minADE"]
        assert production_model(cat).id == rep1["candidate_model_id"]
        assert set(rep1["selection"]["behaviour_mix"]) and rep1["train_scenarios"] == 60
        new = cat.get_model(rep1["candidate_model_id"])  # lineage and gate metrics in the registry
        assert new.parent_id == m0.id and new.training_selection_id == rep1["selection"]["id"]
        assert new.metrics["validation:val"]["minADE"] == rep1["metrics"]["candidate"]["minADE"]

        # the scheduler process dies; night 2 (and 3) pass while it is down; a worse policy is configured:
        # from scratch, 1 epoch, on one scenario of the new arrivals -> must be rejected
        write_shard(incoming / "day2", scen[120:150])
        update_policy(cat, pol.id, {**get_policy(cat, pol.id).spec, "base_data": None, "budget": "1",
                                    "retrain": {"init": "scratch", "epochs": 1, "batch_size": 8, "patience": 50, "lr": 1e-4,
                                                "model": small}})
        s2 = PolicyScheduler(cat, q)  # the restart: one catch-up round for the latest due time
        assert len(s2.catch_up(now=t0 + timedelta(hours=3, seconds=7))) == 1
        assert PolicyScheduler(cat, q).catch_up(now=t0 + timedelta(hours=3, seconds=30)) == []
        rounds = _wait_round(cat, q, pol.id, 2)
        r2 = rounds[1]
        assert r2.status == "succeeded", r2.error
        assert [r.scheduled_for for r in rounds] == [(t0 + timedelta(hours=h)).replace(microsecond=0).isoformat()
                                                    for h in (1, 3)]  # 2 rounds: night 2 coalesced, none twice
        rep2 = r2.report
        assert rep2["arrived"]["scenarios"] == 30 and rep2["selection"]["count"] == 1
        assert not rep2["decision"]["promoted"] and "rejected: minADE" in rep2["decision"]["reason"]
        assert production_model(cat).id == rep1["candidate_model_id"]  # the better model stays
        rejected = cat.get_model(rep2["candidate_model_id"])
        assert rejected.stage == "archived" and rejected.parent_id == rep1["candidate_model_id"]
        reasons = [e.reason for e in model_events(cat, rejected.id)]
        assert any("rejected" in r for r in reasons)
    finally:
        worker.stop()
    # rollback over the registry: back to the bootstrap model, with the reason recorded
    back = rollback(cat, "test rollback", actor="test")
    assert back.id == m0.id and production_model(cat).id == m0.id
    assert model_events(cat, m0.id)[0].reason == "rollback: test rollback"


@pytest.mark.slow
def test_a_round_cancelled_after_selecting_resumes_from_its_checkpoint(tmp_path):
    scen = list(generate_scenarios(60, seed=5, config=CFG))
    write_corpus(tmp_path / "val", scen[:20], source="synthetic", shard_size=20)
    (tmp_path / "incoming").mkdir()
    write_shard(tmp_path / "incoming" / "day1", scen[20:60])
    cat = Catalogue(f"sqlite:///{tmp_path / 'cat.db'}")
    base = train(tmp_path / "val", tmp_path / "m0", head="evidential", progress=False,
                 config=TrainConfig(epochs=1, batch_size=8, threads=1), model_overrides={"embed_dim": 16})
    set_stage(cat, register_model(cat, base.model_path).id, "production", "bootstrap", actor="test")
    spec = {"source": str(tmp_path / "incoming"), "budget": "10", "retrain": {"epochs": 1, "batch_size": 8},
            "gate": {"validation": str(tmp_path / "val")}, "schedule": {"interval_s": 3600}}
    pol = create_policy(cat, "resumable", PolicySpec.parse(spec).model_dump())
    rnd = claim_round(cat, pol.id, datetime.fromisoformat(pol.created_at))
    saved, messages = [], []

    def run(should_cancel=None):
        return run_round(cat, pol, rnd.id, tmp_path / "scores", tmp_path / "work", saved[-1] if saved else None,
                         saved.append, lambda f, m: messages.append(m), should_cancel)

    with pytest.raises(Cancelled, match="cancelled after selected"):
        run(should_cancel=lambda: bool(messages) and messages[-1].endswith("selected"))
    assert list(saved[-1]["steps"]) == ["register", "score", "select"]
    runs, selections = len(cat.list_runs()), len(cat.list_selections())
    messages.clear()
    report = run()
    assert [m.split(": ")[1] for m in messages if "epoch" not in m] == ["trained", "evaluated", "decided"]
    assert (len(cat.list_runs()), len(cat.list_selections())) == (runs, selections)  # nothing scored or picked twice
    assert report["arrived"]["scenarios"] == 40 and report["selection"]["count"] == 10
    assert report["selection"]["id"] == saved[-1]["steps"]["select"]["selection_id"]
    assert report["decision"]["reason"].startswith(("promoted", "rejected"))
    assert list(saved[-1]["steps"]) == list(ROUND_STEPS)


def test_real_scheduler_fires_on_its_interval_without_duplicates(tmp_path):
    cat = Catalogue(f"sqlite:///{tmp_path / 'cat.db'}")
    spec = PolicySpec.parse({"source": str(tmp_path), "gate": {"validation": str(tmp_path)},
                             "schedule": {"interval_s": 1}}).model_dump()
    pol = create_policy(cat, "fast", spec)
    sched = PolicyScheduler(cat, sync_s=0.5).start()
    try:
        time.sleep(3.6)
    finally:
        sched.stop()
    rounds = list_rounds(cat, pol.id)
    times = [r.scheduled_for for r in rounds]
    assert 2 <= len(rounds) <= 5 and len(set(times)) == len(times)
    gaps = {(datetime.fromisoformat(b) - datetime.fromisoformat(a)).total_seconds() for a, b in zip(times, times[1:])}
    assert gaps <= {1.0, 2.0}  # one round per due time (a late fire may skip to the latest one)
    jobs = JobQueue(cat).list(kind="curation-round")
    assert sorted(j.payload["round_id"] for j in jobs) == sorted(r.id for r in rounds)
    assert due_time(get_policy(cat, pol.id), datetime.fromisoformat(pol.created_at) + timedelta(seconds=0.5)) is None
