"""benchmarks/driving_knee.py reads finished and partial seed records and finds each curve's knee."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from benchmarks.driving_knee import trainings

REPO = Path(__file__).resolve().parents[2]


def _hist(curve: list[float]) -> dict:
    return {"history": [{"epoch": i, "val_minFDE": v} for i, v in enumerate(curve)], "best": {}}


def test_knee_epochs_and_shares_from_finished_and_partial_seeds(tmp_path: Path):
    (tmp_path / "seed-0.json").write_text(json.dumps({"seed": 0, "histories": {
        "base": _hist([8.0, 6.5, 6.2]), "random+25": _hist([6.0, 4.6, 3.9, 3.1]),
        "uncertainty+25": _hist([6.0, 4.8, 4.7])}}))
    part = tmp_path / "seed-1.partial"
    part.mkdir()
    (part / "random+25.json").write_text(json.dumps({"history": _hist([5.0, 3.5])}))
    (part / "x.inflight").mkdir()  # in-flight snapshots are directories: not read
    assert sorted((s, r) for s, r, _ in trainings(tmp_path)) == [
        (0, "base"), (0, "random+25"), (0, "uncertainty+25"), (1, "random+25")]
    out = subprocess.run([sys.executable, str(REPO / "benchmarks" / "driving_knee.py"), "--records", str(tmp_path)],
                         capture_output=True, text=True, check=True, cwd=REPO).stdout
    got = json.loads(out)
    knees = {(t["seed"], t["row"]): t["knee_epoch"] for t in got["trainings"]}
    assert knees == {(0, "base"): None, (0, "random+25"): 2, (0, "uncertainty+25"): None, (1, "random+25"): 1}
    assert got["by_budget"]["25"] == {"before_knee": 1, "trainings": 3}
    assert got["by_budget"]["base"] == {"before_knee": 1, "trainings": 1}
    assert got["by_strategy"]["random"] == {"before_knee": 0, "trainings": 2}
    assert got["by_strategy"]["uncertainty"] == {"before_knee": 1, "trainings": 1}
