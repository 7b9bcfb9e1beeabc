"""model.augment.mirror_scenes: mirroring a batch's features equals building the features of the
mirrored scenarios (the world reflected across its x axis), computed independently from the raw
scenario by model.features.build_features."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model.augment import mirror_draw, mirror_scenes
from model.features import FeatureConfig, build_features, collate, to_world
from storage.synthetic import generate_scenarios
from tests.helpers import FLIP, TINY_CORPUS_CONFIG, mirrored_scenario, without_u_turns


@pytest.fixture(scope="module")
def scenes():
    # scenes 6, 7, 9, 10 of this seed have turning lanes (0-3, 5 and 8 have none)
    scenes = list(generate_scenarios(11, seed=3, config=TINY_CORPUS_CONFIG))
    return [without_u_turns(scenes[i]) for i in (6, 7, 9, 10)]


def test_mirrored_features_equal_the_features_of_the_mirrored_scenario(scenes):
    cfg = FeatureConfig()
    original = collate([build_features(s, cfg) for s in scenes])
    assert original.num_lanes > 0 and (original.lane_turn > 0).any()  # turns are swapped below
    mask = torch.tensor([True, False, True, True])
    got = mirror_scenes(original, mask)
    expected = collate([build_features(mirrored_scenario(s) if m else s, cfg) for s, m in zip(scenes, mask)])
    for name in ("x", "positions", "anchor", "y", "lane_positions", "lane_vectors", "origin"):
        torch.testing.assert_close(getattr(got, name), getattr(expected, name), atol=1e-4, rtol=0, msg=name)
    for name in ("lane_turn", "lane_type", "lane_is_intersection", "obs_valid", "y_valid", "agent_ptr"):
        assert torch.equal(getattr(got, name), getattr(expected, name)), name
    assert (got.lane_turn != original.lane_turn).sum() > 100  # left and right turns were swapped
    for name in ("theta", "rotation"):  # angles: equal on the circle
        a, e = getattr(got, name).double(), getattr(expected, name).double()
        torch.testing.assert_close(torch.stack([a.cos(), a.sin()]), torch.stack([e.cos(), e.sin()]),
                                   atol=1e-5, rtol=0, msg=name)
    # the unmirrored scene is untouched, and back in the world the mirror is the reflection
    assert torch.equal(got.y[original.batch == 1], original.y[original.batch == 1])
    world = to_world(got.y.numpy(), got)
    np.testing.assert_allclose(world, to_world(original.y.numpy(), original) * np.where(
        mask[original.batch].numpy()[:, None, None], FLIP, 1.0), atol=1e-4)


def test_mirroring_twice_is_the_identity_and_the_draw_is_seeded(scenes):
    b = collate([build_features(s) for s in scenes])
    twice = mirror_scenes(mirror_scenes(b, torch.ones(4, dtype=torch.bool)), torch.ones(4, dtype=torch.bool))
    for name in ("x", "y", "theta", "lane_vectors", "lane_turn", "rotation"):
        assert torch.equal(getattr(twice, name), getattr(b, name)), name
    draws = [mirror_draw(1000, 0.5, torch.Generator().manual_seed(7)) for _ in range(2)]
    assert torch.equal(draws[0], draws[1]) and 400 < int(draws[0].sum()) < 600
    gen = torch.Generator().manual_seed(7)
    assert mirror_draw(4, 0.0, gen) is None
    assert gen.get_state().equal(torch.Generator().manual_seed(7).get_state())  # nothing drawn
    with pytest.raises(ValueError, match="shape"):
        mirror_scenes(b, torch.ones(3, dtype=torch.bool))
