"""Features and batches, built once per feature configuration and shared by every row."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from model.features import Batch, FeatureConfig, build_features, collate
from storage.scenario import Scenario


@dataclass
class FeatureSet:
    batches: list[Batch]
    masks: list[torch.Tensor]  # evaluated agents per batch
    scene: np.ndarray  # [N] global scenario index of each evaluated agent
    agent_row: np.ndarray  # [N] row in its Scenario
    y: np.ndarray  # [N, T, 2] agent frame
    y_valid: np.ndarray  # [N, T]
    theta: np.ndarray  # [N] frame parameters (world transform)
    anchor: np.ndarray  # [N, 2]
    origin: np.ndarray  # [N, 2]
    rotation: np.ndarray  # [N]
    num_scenes: int
    batch_scene_offset: list[int] = field(default_factory=list)


def feature_set(scenarios: list[Scenario], fcfg: FeatureConfig, batch_size: int) -> FeatureSet:
    """Collated batches of ``batch_size`` scenes and the evaluated agents' targets and frames."""
    batches, masks = [], []
    cols: dict[str, list] = {
        k: [] for k in ("scene", "agent_row", "y", "y_valid", "theta", "anchor", "origin", "rotation")
    }
    offsets = []
    for start in range(0, len(scenarios), batch_size):
        chunk = scenarios[start : start + batch_size]
        b = collate([build_features(s, fcfg) for s in chunk])
        m = b.scored & b.y_valid.all(-1)
        batches.append(b)
        masks.append(m)
        offsets.append(start)
        bi = b.batch[m].numpy()
        cols["scene"].append(bi + start)
        cols["agent_row"].append(b.agent_index[m].numpy())
        cols["y"].append(b.y[m].numpy())
        cols["y_valid"].append(b.y_valid[m].numpy())
        cols["theta"].append(b.theta[m].numpy().astype(np.float64))
        cols["anchor"].append(b.anchor[m].numpy().astype(np.float64))
        cols["origin"].append(b.origin.numpy()[bi])
        cols["rotation"].append(b.rotation.numpy()[bi])
    cat = {k: np.concatenate(v) for k, v in cols.items()}
    return FeatureSet(
        batches=batches, masks=masks, num_scenes=len(scenarios), batch_scene_offset=offsets, **cat
    )


class FeatureCache:
    """The feature sets of one corpus, one per feature configuration, built on first use."""

    def __init__(self, scenarios: list[Scenario], batch_size: int):
        self.scenarios = scenarios
        self.batch_size = batch_size
        self._sets: dict[str, FeatureSet] = {}

    def get(self, fcfg: FeatureConfig) -> FeatureSet:
        key = json.dumps(asdict(fcfg), sort_keys=True)
        if key not in self._sets:
            self._sets[key] = feature_set(self.scenarios, fcfg, self.batch_size)
        return self._sets[key]


def _rotate(v: np.ndarray, ang: np.ndarray) -> np.ndarray:
    c, s = np.cos(ang), np.sin(ang)
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)


def to_world(loc: np.ndarray, fs: FeatureSet, idx: np.ndarray) -> np.ndarray:
    """Agent-frame ``[n, K, T, 2]`` of evaluated agents ``idx`` -> world (as ``features.to_world``)."""
    loc = np.asarray(loc, np.float64)
    scene = _rotate(loc, fs.theta[idx][:, None, None]) + fs.anchor[idx][:, None, None, :]
    return _rotate(scene, fs.rotation[idx][:, None, None]) + fs.origin[idx][:, None, None, :]
