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
