"""HiVT (Zhou et al., CVPR 2022) wired together: local encoder -> global interactor -> decoder.

Plain PyTorch (no torch_geometric). The decoder (``model.decoder.MultiModalDecoder``) carries the
uncertainty head: ``"laplace"`` (HiVT), ``"evidential-reg"`` (NIG) or ``"evidential"`` (NIG +
Dirichlet). Training code lives elsewhere; this module only builds and runs the network.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from model.features import Batch
from model.global_interactor import GlobalInteractor
from model.local_encoder import DEFAULT_CHUNK_EDGES, LocalEncoder

if TYPE_CHECKING:
    from model.decoder import DecoderOutput


def constant_velocity_prior(batch: Batch, num_future: int) -> Tensor:
    """[A, T_fut, 2]: the last observed displacement, rotated into each agent's frame, repeated.

    Zero for agents without two valid observations at the end of their history.
    """
    import torch

    last = batch.x[:, -1]  # scene frame, displacement between the last two observed steps
    ok = (batch.obs_valid[:, -1] & batch.obs_valid[:, -2]).unsqueeze(-1) if batch.x.shape[1] > 1 else \
        torch.zeros_like(last[:, :1], dtype=torch.bool)
    c, s = torch.cos(batch.theta), torch.sin(batch.theta)
    v = torch.stack([c * last[:, 0] + s * last[:, 1], -s * last[:, 0] + c * last[:, 1]], -1)
    v = torch.where(ok, v, torch.zeros_like(v))
    steps = torch.arange(1, num_future + 1, dtype=v.dtype, device=v.device)
    return v.unsqueeze(1) * steps.view(1, -1, 1)


@dataclass
class ModelConfig:
    """Hyperparameters of :class:`HiVT` (defaults: HiVT-64 at Argoverse 2 horizons).

    ``chunk_edges`` only trades memory for speed; it does not change the function.
    """

    embed_dim: int = 64
    num_modes: int = 6
    num_heads: int = 8
    dropout: float = 0.1
    num_temporal_layers: int = 4
    num_global_layers: int = 3
    local_radius: float | None = 50.0
    num_observed: int = 50
    num_future: int = 60
    head: str = "evidential"
    chunk_edges: int = DEFAULT_CHUNK_EDGES
    # Predict residuals on a constant-velocity extrapolation in each agent's frame (not in HiVT):
    # an untrained model starts at constant velocity and learning only has to add the corrections,
    # which matters on a CPU budget of a few thousand steps. Rotation/translation invariant.
    cv_prior: bool = True
    # Read the decoder's per-step outputs as displacements and sum them over time (as QCNet does):
    # a mode is then a path of small steps rather than T independent points, so under-trained
    # modes are smooth instead of jagged. False (absolute points) is what checkpoints before it had.
    cumulative: bool = True
    # Evidential head only: mode probabilities softmax(logit / T) with T fitted on validation data
    # after training (temperature scaling, Guo et al. 2017; model.mode_calibration) instead of the
    # Dirichlet mean alpha / S, which the misleading-evidence KL flattens to ~1 / K so that they
    # are badly under-confident. None: alpha / S. U_cls = K / S is unchanged either way.
    mode_temperature: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        """Build from a dict; unknown keys are rejected so that typos surface."""
        names = {f.name for f in fields(cls)}
        # checkpoints written before these options existed had neither
        d = {"cv_prior": False, "cumulative": False, **d}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown ModelConfig keys: {sorted(unknown)}")
        return cls(**d)


class HiVT(nn.Module):
    """HiVT backbone + multi-modal decoder.

    Args:
        cfg: hyperparameters.
        decoder: optional module replacing ``MultiModalDecoder(cfg.head, D, T_fut, K)``; it must map
            ``(local_embed [A, D], global_embed [K, A, D])`` to a ``DecoderOutput``.
    """

    def __init__(self, cfg: ModelConfig | None = None, decoder: nn.Module | None = None) -> None:
        super().__init__()
        cfg = cfg or ModelConfig()
        self.cfg = cfg
        self.local_encoder = LocalEncoder(
            historical_steps=cfg.num_observed,
            embed_dim=cfg.embed_dim,
            num_heads=cfg.num_heads,
            dropout=cfg.dropout,
            num_temporal_layers=cfg.num_temporal_layers,
            local_radius=cfg.local_radius,
            chunk_edges=cfg.chunk_edges,
        )
        self.global_interactor = GlobalInteractor(
            embed_dim=cfg.embed_dim,
            num_modes=cfg.num_modes,
            num_heads=cfg.num_heads,
            num_layers=cfg.num_global_layers,
            dropout=cfg.dropout,
        )
        if decoder is None:
            from model.decoder import MultiModalDecoder

            decoder = MultiModalDecoder(cfg.head, cfg.embed_dim, cfg.num_future, cfg.num_modes,
                                        mode_temperature=cfg.mode_temperature)
        self.decoder = decoder

    def encode(self, batch: Batch) -> tuple[Tensor, Tensor]:
        """Latent features: local_embed ``[A, D]`` and global_embed ``[K, A, D]``."""
        if batch.num_observed != self.cfg.num_observed:
            raise ValueError(
                f"batch has {batch.num_observed} observed steps, model expects {self.cfg.num_observed}"
            )
        local_embed = self.local_encoder(batch)
        return local_embed, self.global_interactor(batch, local_embed)

    def forward(self, batch: Batch) -> DecoderOutput:
        """Predictions for every agent of the batch, in each agent's frame (see ``to_world``)."""
        local_embed, global_embed = self.encode(batch)
        return self.decode(batch, local_embed, global_embed)

    def decode(self, batch: Batch, local_embed: Tensor, global_embed: Tensor) -> DecoderOutput:
        """Decoder output for given latents (+ the constant-velocity prior when configured), in
        float32 under any autocast: the heads' softplus evidence and the cumulative offsets over
        60 steps need more than bf16's 8 bits."""
        with torch.autocast(local_embed.device.type, enabled=False):
            out = self.decoder(local_embed.float(), global_embed.float())
        if self.cfg.cumulative:
            out.loc = out.loc.cumsum(dim=-2)
        if self.cfg.cv_prior:
            out.loc = out.loc + constant_velocity_prior(batch, self.cfg.num_future).unsqueeze(1)
        return out

    def enable_mc_dropout(self, enabled: bool = True) -> HiVT:
        """Switch only the dropout layers to training mode (MC dropout at inference); the rest of
        the model keeps its mode. ``enabled=False`` puts them back to ``self.training``."""
        for m in self.modules():
            if isinstance(m, nn.Dropout):
                m.train(enabled or self.training)
        return self

    def num_parameters(self) -> dict[str, int]:
        """Parameter counts per part and in total."""
        parts = {
            "local_encoder": count_parameters(self.local_encoder),
            "global_interactor": count_parameters(self.global_interactor),
            "decoder": count_parameters(self.decoder),
        }
        parts["backbone"] = parts["local_encoder"] + parts["global_interactor"]
        parts["total"] = parts["backbone"] + parts["decoder"]
        return parts


def count_parameters(model: nn.Module, trainable_only: bool = False) -> int:
    """Number of (trainable) parameters of ``model``."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)
