"""Typed job payloads: old rows parse, the queue refuses a payload that does not fit its kind, the
handlers and the worker share one context module (no import circle)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from jobs.context import JobContext
from jobs.payloads import (
    PAYLOADS,
    CurationRoundPayload,
    EvaluatePayload,
    RetrainPayload,
    ScorePayload,
    TrainPayload,
    check_data_path,
    parse,
    payload_json,
)
from jobs.queue import JOB_KINDS, JobQueue
from storage.catalogue import Catalogue
from storage.errors import NotFoundError, ValueRangeError

REPO = Path(__file__).resolve().parents[2]

# payloads as the routers of earlier versions stored them (field names must keep parsing)
OLD_ROWS = {
    "score": [{"run_id": 3, "batch_size": 32},
              {"run_id": 3, "batch_size": 8, "engine": "ray", "ray_address": "auto", "ray_actors": 2},
              {"model_id": 2, "shard_ids": [1, 2]}, {}],
    "train": [{"head": "evidential", "shard_ids": None, "init_model_id": None, "selection_ids": None, "epochs": 8,
               "batch_size": 32, "lr": 5e-4, "weight_decay": None, "patience": None, "seed": 0,
               "val_fraction": None, "threads": None, "model": {"embed_dim": 16}}, {}],
    "retrain": [{"head": "evidential", "init_model_id": 2, "selection_ids": [4, 5], "epochs": 4, "lr": 2e-4}],
    "evaluate": [{"data": "/data/test", "model_ids": [2], "baselines": ["mc-dropout"], "mc_passes": 5, "seed": 0},
                 {"data": "/data/test", "model_ids": [2]}],
    "curation-round": [{"round_id": 7}],
}


def test_every_kind_has_a_payload_model():
    assert set(PAYLOADS) == set(JOB_KINDS)


@pytest.mark.parametrize("kind", sorted(OLD_ROWS))
def test_old_rows_parse(kind):
    for row in OLD_ROWS[kind]:
        parse(PAYLOADS[kind], row)
        assert payload_json(kind, row) == row  # stored as given


def test_payload_fields_read_back():
    p = parse(ScorePayload, {"run_id": 3, "tag": "ignored"})
    assert (p.run_id, p.batch_size, p.engine, p.model_id) == (3, 32, "local", None)
    t = parse(TrainPayload, OLD_ROWS["train"][0])
    assert t.train_config_fields() == {"epochs": 8, "batch_size": 32, "lr": 5e-4, "seed": 0}
    assert parse(TrainPayload, {}).train_config_fields() == {}  # TrainConfig's own defaults apply
    e = parse(EvaluatePayload, OLD_ROWS["evaluate"][1])
    assert (e.baselines, e.mc_passes, e.seed) == ([], 5, 0)
    assert parse(CurationRoundPayload, {"round_id": "7"}).round_id == 7


def test_bad_payloads_name_the_field(catalogue):
    q = JobQueue(catalogue)
    cases = [("score", {"engine": "spark"}, "engine", "'spark'"),
             ("score", {"run_id": 0}, "run_id", "greater than or equal to 1"),
             ("train", {"epochs": "many"}, "epochs", "integer"),
             ("retrain", {"init_model_id": 2}, "payload", "needs init_model_id and selection_ids"),
             ("evaluate", {"model_ids": [1]}, "data", "required"),
             ("curation-round", {}, "round_id", "required"),
             ("score", [1, 2], "payload", "JSON object")]
    for kind, payload, field, words in cases:
        with pytest.raises(ValueRangeError, match=words) as err:
            q.submit(kind, payload)
        assert err.value.field == field and err.value.path is None, (kind, payload)
    assert q.list() == []  # nothing was queued
    with pytest.raises(ValueRangeError, match="importance-sampling|unknown field"):
        q.submit("importance-sampling", {"data": ["/x"], "no_such_knob": 1})


def test_queue_stores_the_payload_model_as_json(catalogue):
    q = JobQueue(catalogue)
    rec, _ = q.submit("retrain", RetrainPayload(init_model_id=2, selection_ids=[4], epochs=3))
    assert rec.payload["init_model_id"] == 2 and rec.payload["epochs"] == 3 and rec.payload["lr"] is None
    assert parse(RetrainPayload, q.get(rec.id).payload) == RetrainPayload(init_model_id=2, selection_ids=[4], epochs=3)


def test_check_data_path(tmp_path):
    (tmp_path / "corpus").mkdir()
    assert check_data_path(str(tmp_path / "corpus"), [tmp_path]) == (tmp_path / "corpus").resolve()
    assert check_data_path(str(tmp_path), None) == tmp_path.resolve()  # no roots: no restriction
    for raw, cls, words in [("relative/x", ValueRangeError, "absolute"), ("/a\x00b", ValueRangeError, "NUL"),
                            ("/etc", ValueRangeError, "outside the data roots"),
                            (str(tmp_path / "nope"), NotFoundError, "no such corpus")]:
        with pytest.raises(cls, match=words) as err:
            check_data_path(raw, [tmp_path], "val_data")
        assert err.value.field == "val_data"


def test_context_cancel_and_log(tmp_path):
    cat = Catalogue(f"sqlite:///{tmp_path / 'cat.db'}")
    q = JobQueue(cat)
    job, _ = q.submit("score", {"run_id": 1})
    job = q.claim("w1")
    ctx = JobContext(q, job, "w1", cat, tmp_path / "s", tmp_path / "r")
    ctx.log("one")
    ctx.log("two\n")
    assert ctx.take_log() == "one\ntwo\n" and ctx.take_log() is None
    assert not ctx.should_cancel()
    ctx.check_cancel()
    ctx.request_cancel()
    assert ctx.should_cancel()
    from storage.errors import Cancelled

    with pytest.raises(Cancelled, match=f"job {job.id} cancelled"):
        ctx.check_cancel()
    ctx.progress(0.5, "half", checkpoint={"run_id": 9})
    assert ctx.checkpoint == {"run_id": 9} and q.get(job.id).checkpoint == {"run_id": 9}
    cat.close()


def test_handlers_do_not_import_the_worker():
    """jobs.handlers and jobs.worker share jobs.context; the handlers never import the worker."""
    code = "import sys, jobs.handlers; print('jobs.worker' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
