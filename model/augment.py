"""Training-time augmentation of a :class:`~model.features.Batch`: mirror images of whole scenes.

HiVT's inputs are rotation- and translation-invariant, so rotating a scene teaches the model
nothing; a mirror image (the world reflected across a line) is a scene it has not seen, with the
same physics and opposite handedness. Reflecting the world across its x axis, ``(x, y) -> (x, -y)``,
reflects every frame the features use: with ``M = diag(1, -1)``, ``R(-theta) M = M R(theta)``, so
every scene- and agent-frame vector has its second coordinate negated, every angle is negated, and
left turns become right turns. So mirroring the features is exact: it equals building the features of
the mirrored scenario (tested so in ``tests/model/test_augment.py``), with no second feature pass.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor

from model.feature_geometry import TURN_LEFT, TURN_RIGHT
from model.features import Batch

# per-agent and per-lane 2-D vectors of the Batch, in the scene or the agent frame
_AGENT_VECTORS = ("x", "positions", "anchor", "y")
_LANE_VECTORS = ("lane_positions", "lane_vectors")


def _flip_y(v: Tensor, rows: Tensor) -> Tensor:
    sign = torch.where(rows, -1.0, 1.0).to(v.dtype)
    return torch.stack([v[..., 0], v[..., 1] * sign.view(-1, *([1] * (v.dim() - 2)))], dim=-1)


def mirror_scenes(b: Batch, scenes: Tensor) -> Batch:
    """``b`` with the scenes where ``scenes`` (bool ``[B]``) is True replaced by their mirror images
    (reflected across the world's x axis); the others unchanged. Returns a new Batch."""
    if scenes.shape != (b.num_scenes,):
        raise ValueError(f"scenes must be a bool mask of shape ({b.num_scenes},), got {tuple(scenes.shape)}")
    agents, lanes = scenes[b.batch], scenes[b.lane_batch]
    changes: dict[str, Tensor] = {name: _flip_y(getattr(b, name), agents) for name in _AGENT_VECTORS}
    changes.update({name: _flip_y(getattr(b, name), lanes) for name in _LANE_VECTORS})
    changes["theta"] = torch.where(agents, -b.theta, b.theta)
    turn = b.lane_turn
    swapped = torch.where(turn == TURN_LEFT, TURN_RIGHT, torch.where(turn == TURN_RIGHT, TURN_LEFT, turn))
    changes["lane_turn"] = torch.where(lanes, swapped, turn)
    # the world placement too, so that to_world gives the mirrored world coordinates
    changes["origin"] = _flip_y(b.origin, scenes)
    changes["rotation"] = torch.where(scenes, -b.rotation, b.rotation)
    return dataclasses.replace(b, **changes)


def mirror_draw(scenes: int, probability: float, generator: torch.Generator) -> Tensor | None:
    """Which of ``scenes`` scenes to mirror, each with ``probability`` (from ``generator``: seeded and
    resumable); None when ``probability`` is 0 (nothing drawn, so the generator's stream is unchanged)."""
    if probability <= 0.0:
        return None
    return torch.rand(scenes, generator=generator) < probability
