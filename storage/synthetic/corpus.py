"""The corpus as a function: scene ``index`` of ``seed`` is built from its own random stream
``default_rng([seed, index])``, so shards can be generated in parallel and any scene on its own."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from storage.scenario import Scenario
from storage.synthetic.assembly import assemble_scenario
from storage.synthetic.config import BEHAVIOURS, SyntheticConfig
from storage.synthetic.draft import SceneDraft, SceneRejected
from storage.synthetic.labelling import LabelledTracks
from storage.synthetic.scene import build_scene

MAX_ATTEMPTS = 8  # per scene, first for the drawn behaviour, then for the lane-keeping fallback
_DEFAULT_CONFIG = SyntheticConfig()


def generate_scenario(index: int, seed: int, config: SyntheticConfig | None = None) -> Scenario:
    """Scene ``index`` of the corpus with ``seed``: a deterministic function of (seed, index, config)."""
    return _generate(index, seed, config or _DEFAULT_CONFIG)


def generate_scenarios(n: int, seed: int, config: SyntheticConfig | None = None,
                       start: int = 0) -> Iterator[Scenario]:
    """Scenes ``start`` .. ``start + n - 1``; any slice equals the same slice of a longer run."""
    cfg = config or _DEFAULT_CONFIG
    for i in range(int(start), int(start) + int(n)):
        yield _generate(i, seed, cfg)


def _generate(index: int, seed: int, cfg: SyntheticConfig) -> Scenario:
    if int(seed) < 0 or int(index) < 0:
        raise ValueError(f"seed ({seed}) and index ({index}) must be >= 0")
    rng = np.random.default_rng([int(seed), int(index)])
    kinds = [k for k, _ in cfg.map_weights]
    weights = np.array([w for _, w in cfg.map_weights])
    kind = kinds[int(rng.choice(len(kinds), p=weights))]
    behaviour = BEHAVIOURS[int(rng.choice(len(BEHAVIOURS), p=cfg.focal_behaviour_probabilities(kind)))]
    built = _build_with_retries(cfg, rng, behaviour, kind, strict=True)
    if built is None:
        # rare (a few per 10 000 with the defaults; more with extreme configs): fall back to a plain
        # lane-keeping scene of the same map kind, accepted as it comes out
        built = _build_with_retries(cfg, rng, "lane_keeping", kind, strict=False)
        if built is None:
            raise RuntimeError(f"synthetic generator could not build a scene (seed={seed}, index={index}); "
                               "the config leaves no room (check speed_limit, lanes_per_direction, ...)")
    draft, tracks = built
    return assemble_scenario(draft, tracks, cfg, seed, index, rng)


def _build_with_retries(cfg: SyntheticConfig, rng: np.random.Generator, behaviour: str, kind: str,
                        strict: bool) -> tuple[SceneDraft, LabelledTracks] | None:
    for _ in range(MAX_ATTEMPTS):
        try:
            return build_scene(cfg, rng, behaviour, kind, strict)
        except SceneRejected:
            pass
    return None
