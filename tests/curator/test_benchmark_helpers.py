"""The benchmarks' own logic on hand examples: the shift run's validation pair of sources, the three
levels at which signal_by_shift reads an AUROC, and which scenes (and configuration) the regime check
retrains with."""
from __future__ import annotations

import json

import pandas as pd
import pytest

from benchmarks.shift_novelty_pair import pair_ids
from benchmarks.signal_by_shift import levels
from benchmarks.v2_regime_check import parse_overrides, row_train_ids


def test_pair_is_the_seed_split_the_rest_of_its_locations_and_every_other_location():
    split = {"pool": ["a", "b", "c", "d", "e", "f"],
             "locations": {"a": "straight", "b": "straight", "c": "three_way", "d": "curve", "e": "four_way",
                           "f": "three_way"}}
    ids = pair_ids(split, ["a", "c"], ["straight", "three_way"])
    assert ids == {"train": ["a", "c"], "known": ["b", "f"], "new": ["d", "e"]}


def test_levels_read_all_agents_focal_agents_and_each_scenes_max():
    # known: two scenes; new: two scenes. Only the focal agents differ (high in new), the context
    # agents are identical, as in a shift of the focal behaviour.
    known = pd.DataFrame({"scenario_id": ["k1", "k1", "k2", "k2"], "scored": [True, True, True, False],
                          "focal": [True, False, True, False], "s": [0.1, 0.5, 0.2, 0.9]})
    new = pd.DataFrame({"scenario_id": ["n1", "n1", "n2", "n2"], "scored": [True, True, True, False],
                        "focal": [True, False, True, False], "s": [0.8, 0.5, 0.7, 0.9]})
    out = levels(known, new, "s")
    assert out["focal agents"] == 1.0  # 0.8, 0.7 above 0.1, 0.2
    # scene max over scored agents: known 0.5, 0.2; new 0.8, 0.7 -> every new scene above every known
    assert out["scenes (max over scored)"] == 1.0
    # all agents, 16 (new, known) pairs: known below each new value 0.8 / 0.5 / 0.7 / 0.9 = 3 / 2 / 3 / 3,
    # plus the two ties (0.5, 0.9) at a half each: 12 / 16
    assert out["all agents"] == pytest.approx(12 / 16)


def test_regime_check_retrains_a_row_on_its_seed_split_plus_its_selection(tmp_path):
    (tmp_path / "seed-0" / "selections").mkdir(parents=True)
    (tmp_path / "splits.json").write_text(json.dumps({"pool": ["d", "a", "b", "c", "e"]}))
    (tmp_path / "seed-0" / "split.json").write_text(json.dumps({"seed_split": ["b", "a"]}))
    (tmp_path / "seed-0" / "selections" / "random+50.json").write_text(json.dumps({"scenario_ids": ["e", "c"]}))
    assert row_train_ids(tmp_path, 0, "random+50") == ["a", "b", "c", "e"]
    assert row_train_ids(tmp_path, 0, "full-scratch") == ["a", "b", "c", "d", "e"]


def test_regime_check_overrides_are_json_values_and_bare_words_are_strings():
    assert parse_overrides(["schedule=cosine", "epochs=128", "lr=5e-4", 'model={"embed_dim": 16}']) == {
        "schedule": "cosine", "epochs": 128, "lr": 5e-4, "model": {"embed_dim": 16}}
    with pytest.raises(SystemExit, match="KEY=VALUE"):
        parse_overrides(["epochs"])
