"""Report sections built from the committed protocol-v2 seed records (no training, no shared data)."""
import json
from pathlib import Path

import pytest

from curator.experiment.report_sections import temperature_lines
from curator.experiment.results import _training_summary
from curator.experiment.statistics import mean_std

RECORDS = Path(__file__).resolve().parents[2] / "docs/results/importance-sampling-v2/pedestrian-iid"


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
