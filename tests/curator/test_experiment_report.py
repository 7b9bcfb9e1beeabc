"""Report sections built from the committed protocol-v2 seed records (no training, no shared data)."""
import json
from pathlib import Path

import pytest

from curator.experiment.report_sections import temperature_lines, validation_per_seed_lines
from curator.experiment.results import _training_summary, lr_halved_epoch
from curator.experiment.statistics import mean_std

RECORDS = Path(__file__).resolve().parents[2] / "docs/results/importance-sampling-v2/pedestrian-iid"
DRIVING = RECORDS.parent / "driving-shift/seed-0.partial"


def _results(records: list[dict], rows: dict[str, str]) -> dict:
    def metrics(name: str) -> dict:
        return {m: mean_std(r["metrics"][name][m] for r in records) for m in ("wADE", "wFDE")}

    return {"seeds": [r["seed"] for r in records], "row_order": list(rows),
            "rows": {label: {"training": _training_summary(name, records), "metrics": metrics(name)}
                     for label, name in rows.items()}}


def test_temperature_table_says_over_how_many_seeds_when_older_records_lack_the_temperature():
    records = [json.loads(p.read_text()) for p in sorted(RECORDS.glob("seed-*.json"))]
    if len(records) != 5:
        pytest.skip("the pedestrian / i.i.d. records are not all committed")
    with_t = [r for r in records if r["trainings"]["base"].get("mode_temperature") is not None]
    assert 0 < len(with_t) < len(records)  # seeds 0-3 predate the recording of T
    lines = temperature_lines(_results(records, {"Base (30%)": "base", "Random 40%": "random+10"}))
    base = next(line for line in lines if line.startswith("| Base (30%) |"))
    t = with_t[0]["trainings"]["base"]["mode_temperature"]
    assert f"| {t:.2f} (1 of 5 seeds) |" in base  # one value, not "x ± 0.00"
    wade = mean_std(r["metrics"]["base"]["wADE"] for r in records)
    assert f"{wade['mean']:.3f} ± {wade['std']:.3f}" in base  # the wADE beside it is over all five


def test_temperature_table_shows_the_spread_when_every_seed_has_it():
    records = [{"seed": s, "trainings": {"base": {"mode_temperature": t}},
                "metrics": {"base": {"wADE": 1.0 + s, "wFDE": 2.0}}} for s, t in enumerate([1.0, 2.0, 3.0])]
    lines = temperature_lines(_results(records, {"Base (30%)": "base"}))
    assert "| Base (30%) | 2.00 ± 1.00 | 2.000 ± 1.000 | 2.000 ± 0.000 |" in lines
    records[0]["trainings"]["base"]["mode_temperature"] = None
    lines = temperature_lines(_results(records, {"Base (30%)": "base"}))
    assert "| Base (30%) | 2.50 ± 0.71 (2 of 3 seeds) |" in lines[-2]


def test_group_metrics_partition_the_evaluations_agents_when_futures_are_partial(tmp_path):
    """A scored agent whose future is cut short is left out of the per-location / per-behaviour error,
    as it is out of the headline evaluation: the groups hold the headline's agents and error."""
    import numpy as np
    import torch

    from curator.evaluate import evaluate
    from curator.experiment.groups import group_metrics
    from curator.train import TrainConfig, train
    from storage.shards import write_corpus
    from tests.helpers import make_scenario

    scenarios = []
    for i in range(6):
        s = make_scenario(i)
        if i % 2:  # the scored agent 2 leaves 20 steps before the end of the future
            s.valid[2, 90:] = False
            s.positions[2, 90:] = 0.0
        scenarios.append(s)
    write_corpus(tmp_path / "data", scenarios, source="test", shard_size=6)
    torch.manual_seed(0)
    res = train(tmp_path / "data", tmp_path / "run", head="evidential", progress=False,
                config=TrainConfig(epochs=0, threads=1, novelty=False, calibrate_modes=False),
                model_overrides={"embed_dim": 16, "num_modes": 2})
    rep = evaluate(tmp_path / "data", [res.model_path], None, None, tmp_path / "eval", plots=False, progress=False)
    head = rep["rows"][0]
    groups = group_metrics({"m": res.model_path}, [str(tmp_path / "data")])["m"]
    for kind in ("location", "behaviour"):
        g = groups[kind]
        agents = sum(v["agents"] for v in g.values())
        assert agents == head["agents"] == 6 * 2 - 3  # focal + scored agent, minus the three cut short
        mean = sum(v["agents"] * v["minADE"] for v in g.values()) / agents
        assert mean == pytest.approx(head["minADE"], rel=1e-5)
    assert np.isfinite([v["minFDE"] for v in groups["behaviour"].values()]).all()


def test_the_per_seed_validation_table_says_when_each_rows_learning_rate_was_first_halved():
    def epoch(e, lr):
        return {"epoch": e, "lr": lr, "val_minFDE": 3.0 - 0.01 * e}

    assert lr_halved_epoch([epoch(0, 1e-3), epoch(1, 6e-4), epoch(2, 5e-4), epoch(3, 2.5e-4)]) == 2
    assert lr_halved_epoch([epoch(0, 1e-3), epoch(1, 1e-3)]) is None and lr_halved_epoch([]) is None
    if not (DRIVING / "random+50.json").is_file():
        pytest.skip("the driving run's partial seed 0 is not committed")
    rows = {n: json.loads((DRIVING / f"{n}.json").read_text())["history"]["history"]
            for n in ("random+50", "error+50")}
    # the record of a seed, as the report reads it: its histories and trainings
    record = {"seed": 0, "histories": rows, "trainings": {n: {} for n in rows},
              "metrics": {n: {"wADE": 1.0, "wFDE": 2.0} for n in rows}}
    lines = validation_per_seed_lines(_results([record], {"Random 65%": "random+50", "Error 65%": "error+50"}))
    for label, name in (("Random 65%", "random+50"), ("Error 65%", "error+50")):
        h = rows[name]
        first = next(e["epoch"] for e in h if e["lr"] <= h[0]["lr"] / 2)  # counted here again
        best = min(e["val_minFDE"] for e in h)
        assert f"| {label} | {best:.3f} ({first}) |" in lines
    assert any(line.startswith("In brackets: the first epoch at half") for line in lines)


def test_a_cosine_training_that_ran_its_whole_schedule_is_not_reported_as_capped():
    from curator.experiment.report_sections import _stops
    from curator.experiment.training import SCHEDULE_END, stop_reason

    def rows(n: int, since_gain: int) -> list[dict]:
        return [{"epoch": e, "best_epoch": e - min(e, since_gain), "epochs_since_gain": min(e, since_gain)}
                for e in range(n)]

    def task(schedule: str) -> dict:
        return {"config": {"data": ["x"], "epochs": 8, "patience": 3, "schedule": schedule}, "init": None}

    assert stop_reason(rows(8, 1), task("cosine")) == SCHEDULE_END  # all 8 epochs, the rate annealed to 0
    assert stop_reason(rows(8, 1), task("plateau")) == "epoch cap"  # the same epochs cut by the cap
    assert stop_reason(rows(6, 3), task("cosine")) == "early stopping"  # 3 epochs without a gain first
    stops = ["early stopping", "early stopping", "early stopping", SCHEDULE_END, SCHEDULE_END]
    tr = {"epochs_run": [97, 110, 120, 128, 128], "stopped_by": stops, "capped": 0, "schedule_end": 2}
    assert _stops(tr) == "97-128 (3 early-stopped; 2 ran the whole schedule)"
    assert _stops({"epochs_run": [50, 60], "stopped_by": ["early stopping"] * 2}) == "50-60 (early-stopped)"
    assert _stops({"epochs_run": [8, 8], "stopped_by": ["epoch cap"] * 2, "capped": 2}) == "8 (2 capped)"
