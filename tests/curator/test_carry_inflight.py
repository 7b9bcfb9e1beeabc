"""A training in flight kept in the records directory (``curator.experiment.carry``): taken only whole,
only by its identity, and only where this machine's own run is not as far already. (The end-to-end
case, a cancelled run resumed on a fresh ``out``, is in test_experiment.py.)"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from curator.experiment.carry import inflight_dir, resume_inflight, snapshot


def _write_run(out: Path, epochs: int, best_epochs: int, stopped: str | None = None) -> None:
    rows = [{"epoch": i, "val_minFDE": 3.0 - i} for i in range(epochs)]
    torch.save({"training_state": {"history": rows, "best": rows[-1]}}, out / "last.pt")
    torch.save({"meta": {"history": [{"epoch": i} for i in range(best_epochs)]}}, out / "model.pt")
    (out / "history.json").write_text(json.dumps({"history": rows, "best": rows[-1], "stopped_by": stopped}))


def test_a_training_in_flight_is_kept_and_taken_only_whole_and_by_its_identity(tmp_path):
    out, records = tmp_path / "machine-a", tmp_path / "records"
    out.mkdir()
    task = {"seed": 3, "name": "random+10", "out": str(out)}
    assert not snapshot(records, task, "id-1")  # no epoch yet
    _write_run(out, 2, 3)
    assert not snapshot(records, task, "id-1")  # model.pt already of the next epoch: wait for it
    _write_run(out, 2, 2)
    assert snapshot(records, task, "id-1")
    kept = inflight_dir(records, task)
    assert json.loads((kept / "identity.json").read_text())["epochs"] == 2
    _write_run(out, 3, 3, stopped="early stopping")
    assert not snapshot(records, task, "id-1")  # it ends now and is carried whole instead
    assert json.loads((kept / "identity.json").read_text())["epochs"] == 2

    fresh = {**task, "out": str(tmp_path / "machine-b")}
    assert resume_inflight(records, fresh, "id-2") == 0  # another training
    assert not Path(fresh["out"]).exists()
    assert resume_inflight(records, fresh, "id-1") == 2
    assert (Path(fresh["out"]) / "last.pt").read_bytes() == (kept / "last.pt").read_bytes()
    assert len(json.loads((Path(fresh["out"]) / "history.json").read_text())["history"]) == 2
    assert resume_inflight(records, fresh, "id-1") == 0  # as far already: its own files stay

    (kept / "identity.json").unlink()  # a snapshot cut off before its identity was written
    other = {**task, "out": str(tmp_path / "machine-c")}
    assert resume_inflight(records, other, "id-1") == 0 and not Path(other["out"]).exists()


class _Async:
    """What ``TrainingPool._submit`` returns, for a training that ends when the test says so."""

    def __init__(self):
        self.done = False

    def ready(self) -> bool:
        return self.done

    def get(self) -> None:
        return None


def test_the_pool_reports_the_epochs_of_a_training_running_beside_the_one_it_waits_for(tmp_path, monkeypatch):
    """Full from scratch runs on beside the Base: while the pool waits for the Base, each epoch Full
    from scratch finishes is handed to ``on_epoch`` (so it is kept in flight), and the Base's wait does
    not wait for it."""
    import threading

    from curator.experiment import ExperimentConfig
    from curator.experiment.progress import Progress
    from curator.experiment.training import TrainingPool

    base_out, scratch_out = tmp_path / "base", tmp_path / "scratch"
    base_out.mkdir()
    scratch_out.mkdir()
    base_run, scratch_run = _Async(), _Async()
    pool = TrainingPool(1, 1)
    monkeypatch.setattr(pool, "_submit", lambda task, features_from: base_run)
    base = {"seed": 0, "name": "base", "out": str(base_out), "init": None}
    beside = [(scratch_run, "train/full-scratch", {"seed": 0, "name": "full-scratch", "out": str(scratch_out)})]
    calls: list[tuple[str, int]] = []

    def on_epoch(step: str, task: dict) -> None:
        calls.append((step, len(json.loads((Path(task["out"]) / "history.json").read_text())["history"])))

    def trainings() -> None:  # the two trainings' epochs, as their processes would write them
        threading.Event().wait(1.0)  # after the pool has looked at where each stands
        for n in (1, 2):
            _write_run(scratch_out, n, n)
            threading.Event().wait(1.2)
        _write_run(base_out, 1, 1)
        threading.Event().wait(1.2)
        base_run.done = True

    finished: list[str] = []
    writer = threading.Thread(target=trainings)
    writer.start()
    pool.run([("train/base", base)], {}, ExperimentConfig.from_dict({"data": ["unused"]}), Progress(100),
             lambda step, task: finished.append(step), on_epoch=on_epoch, beside=beside)
    writer.join()
    assert [c for c in calls if c[0] == "train/full-scratch"] == [("train/full-scratch", 1), ("train/full-scratch", 2)]
    assert ("train/base", 1) in calls
    assert finished == ["train/base"] and not scratch_run.ready()  # the Base's wait is over, Full runs on
