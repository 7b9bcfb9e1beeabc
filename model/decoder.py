"""Multi-modal trajectory decoder with Laplace, NIG and NIG+Dirichlet heads.

The structure follows HiVT's ``MLPDecoder`` (ZikangZhou/HiVT, models/decoder.py; REFERENCE 2):

    out_k  = aggr([global_k, local])                 Linear(2D, D) - LN - ReLU
    loc_k  = loc(out_k)                               Linear(D, D) - LN - ReLU - Linear(D, T*2)
    logit_k = pi([local, global_k])                   Linear(2D, D) - LN - ReLU - Linear(D, D) - LN - ReLU - Linear(D, 1)

and the uncertainty branch depends on the head:

* ``"laplace"``        scale(out_k): Linear(D, D) - LN - ReLU - Linear(D, T*2), b = ELU + 1 + min_scale
                       (exactly HiVT); pi = softmax(logits).
* ``"evidential-reg"`` nig(out_k):   Linear(D, D) - LN - ReLU - Linear(D, T*2*3) producing, per
                       step and coordinate, nu = softplus + eps, alpha = softplus + 1 + eps,
                       beta = softplus + eps (REFERENCE 1.1); gamma = loc. The NIG branch *replaces*
                       the scale branch, so it only costs (T*2*2)*(D+1) extra parameters
                       (7,800 at D=64, T=30; 15,600 at D=64, T=60). pi = softmax(logits).
* ``"evidential"``     the same NIG branch plus a Dirichlet over the K modes (REFERENCE 1.2):
                       evidence e_k = softplus(logit_k) (clamped to ``max_evidence``),
                       alpha_k = e_k + 1, pi_k = alpha_k / S. The Dirichlet uses the same pi MLP, so
                       it costs no extra parameters.

Evidence activation choice: softplus (smooth, strictly positive gradient everywhere, unlike ReLU
which can die with zero evidence forever, and without exp's overflow). The upper clamp only guards
against overflow for absurd inputs; it is far above any evidence a trained model produces.

All outputs are in each agent's local frame, batch-first: ``[A, K, ...]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from model.embedding import init_weights  # noqa: E402  (one HiVT initialisation for the whole model)

HEADS = ("laplace", "evidential-reg", "evidential")


@dataclass
class DecoderOutput:
    """Decoder predictions, batch-first, in each agent's local frame.

    Attributes:
        loc: ``[A, K, T, 2]`` predicted positions (also the NIG ``gamma``).
        pi: ``[A, K]`` mode probabilities (rows sum to 1).
        mode_logits: ``[A, K]`` raw mode logits (pre-softmax, or pre-softplus evidence logits).
        scale: ``[A, K, T, 2]`` Laplace scale b (``"laplace"`` only).
        nu, alpha, beta: ``[A, K, T, 2]`` NIG parameters (evidential heads only).
        evidence: ``[A, K]`` Dirichlet evidence e_k >= 0 (``"evidential"`` only).
        dirichlet_alpha: ``[A, K]`` = evidence + 1 (``"evidential"`` only).
    """

    loc: Tensor
    pi: Tensor
    mode_logits: Tensor
    scale: Tensor | None = None
    nu: Tensor | None = None
    alpha: Tensor | None = None
    beta: Tensor | None = None
    evidence: Tensor | None = None
    dirichlet_alpha: Tensor | None = None

    @property
    def head(self) -> str:
        """Which head produced this output, inferred from the populated fields."""
        if self.dirichlet_alpha is not None or self.evidence is not None:
            return "evidential"
        if self.nu is not None:
            return "evidential-reg"
        if self.scale is not None:
            return "laplace"
        raise ValueError("DecoderOutput has neither scale, NIG nor Dirichlet parameters")

    @property
    def gamma(self) -> Tensor:
        """NIG location; identical to ``loc``."""
        return self.loc

    @property
    def num_modes(self) -> int:
        return self.loc.shape[1]


def _mlp2(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(in_dim, hidden),
        nn.LayerNorm(hidden),
        nn.ReLU(inplace=True),
        nn.Linear(hidden, out_dim),
    )


class MultiModalDecoder(nn.Module):
    """HiVT-style MLP decoder with a selectable uncertainty head.

    Args:
        head: one of ``HEADS``.
        embed_dim: D, the width of ``local_embed`` and ``global_embed`` (HiVT uses the same D).
        future_steps: T, the number of predicted future steps.
        num_modes: K.
        min_scale: lower bound added to the Laplace scale (HiVT: 1e-3).
        evidence_eps: epsilon added to nu, alpha - 1 and beta of the NIG head (keeps them strictly
            inside their domains, REFERENCE 1.1 pitfalls).
        max_evidence: upper clamp of the Dirichlet evidence (overflow guard only).
        mode_temperature: evidential head: pi = softmax(logits / T) instead of alpha / S (see
            ``ModelConfig.mode_temperature``); None keeps alpha / S.
    """

    def __init__(
        self,
        head: str,
        embed_dim: int,
        future_steps: int,
        num_modes: int,
        min_scale: float = 1e-3,
        evidence_eps: float = 1e-6,
        max_evidence: float = 1e6,
        mode_temperature: float | None = None,
    ) -> None:
        super().__init__()
        if head not in HEADS:
            raise ValueError(f"unknown head {head!r}; expected one of {HEADS}")
        self.head = head
        self.embed_dim = embed_dim
        self.future_steps = future_steps
        self.num_modes = num_modes
        self.min_scale = min_scale
        self.evidence_eps = evidence_eps
        self.max_evidence = max_evidence
        self.mode_temperature = mode_temperature

        D, T = embed_dim, future_steps
        self.aggr_embed = nn.Sequential(nn.Linear(2 * D, D), nn.LayerNorm(D), nn.ReLU(inplace=True))
        self.loc = _mlp2(D, D, T * 2)
        if head == "laplace":
            self.scale = _mlp2(D, D, T * 2)
        else:
            # nu, alpha, beta for every (step, coordinate)
            self.nig = _mlp2(D, D, T * 2 * 3)
        self.pi = nn.Sequential(
            nn.Linear(2 * D, D),
            nn.LayerNorm(D),
            nn.ReLU(inplace=True),
            nn.Linear(D, D),
            nn.LayerNorm(D),
            nn.ReLU(inplace=True),
            nn.Linear(D, 1),
        )
        self.apply(init_weights)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def forward(self, local_embed: Tensor, global_embed: Tensor) -> DecoderOutput:
        """
        Args:
            local_embed: ``[A, D]``.
            global_embed: ``[K, A, D]``.
        Returns:
            ``DecoderOutput`` with batch-first tensors ``[A, K, ...]``.
        """
        K, T = self.num_modes, self.future_steps
        if global_embed.dim() != 3 or global_embed.shape[0] != K:
            raise ValueError(f"global_embed must be [K={K}, A, D], got {tuple(global_embed.shape)}")
        A = local_embed.shape[0]
        local_k = local_embed.unsqueeze(0).expand(K, *local_embed.shape)  # [K, A, D]

        mode_logits = self.pi(torch.cat((local_k, global_embed), dim=-1)).squeeze(-1).t()  # [A, K]
        out = self.aggr_embed(torch.cat((global_embed, local_k), dim=-1))  # [K, A, D]
        loc = self.loc(out).view(K, A, T, 2).transpose(0, 1)  # [A, K, T, 2]

        if self.head == "laplace":
            scale = F.elu(self.scale(out), alpha=1.0) + 1.0 + self.min_scale
            scale = scale.view(K, A, T, 2).transpose(0, 1)
            return DecoderOutput(
                loc=loc, pi=torch.softmax(mode_logits, dim=-1),
                mode_logits=mode_logits, scale=scale,
            )

        eps = self.evidence_eps
        raw = F.softplus(self.nig(out).view(K, A, T, 2, 3)).transpose(0, 1)  # [A, K, T, 2, 3]
        nu = raw[..., 0] + eps
        alpha = raw[..., 1] + 1.0 + eps
        beta = raw[..., 2] + eps

        if self.head == "evidential-reg":
            return DecoderOutput(
                loc=loc, pi=torch.softmax(mode_logits, dim=-1),
                mode_logits=mode_logits, nu=nu, alpha=alpha, beta=beta,
            )

        evidence = F.softplus(mode_logits).clamp(max=self.max_evidence)  # [A, K], >= 0
        dir_alpha = evidence + 1.0
        if self.mode_temperature is None:
            pi = dir_alpha / dir_alpha.sum(dim=-1, keepdim=True)
        else:
            pi = torch.softmax(mode_logits / self.mode_temperature, dim=-1)
        return DecoderOutput(
            loc=loc, pi=pi, mode_logits=mode_logits, nu=nu, alpha=alpha,
            beta=beta, evidence=evidence, dirichlet_alpha=dir_alpha,
        )
