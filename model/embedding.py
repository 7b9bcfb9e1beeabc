"""Input embeddings of HiVT (ZikangZhou/HiVT, models/embedding.py; REFERENCE 2), plus a fused path.

``MultipleInputEmbedding`` embeds every agent-agent and agent-lane edge, which makes it the most
expensive module of the backbone (one call per edge, ~10^5 edges per Argoverse-2 scene).
:meth:`MultipleInputEmbedding.fused` computes exactly the same function with fewer passes over
memory:

* each branch starts with ``Linear(k -> D)`` on a k-dim input (k = 2 here) followed by LayerNorm.
  For ``a = W v + c`` the LayerNorm statistics are closed-form in ``v``:
  ``mean(a) = mean_rows(W) v + mean(c)`` and ``var(a) = u^T G u`` with ``u = [v, 1]``,
  ``G = A^T A / D``, ``A = [W - mean_rows(W), c - mean(c)]``. The normalised, affine-transformed
  branch is then ``(g * A) (u / sigma) + beta``: one tiny GEMM on ``u / sigma`` per edge instead of
  a Linear, a LayerNorm pass and an affine pass.
* all branches share one block-diagonal GEMM, and their second Linears (whose outputs are summed)
  become one GEMM with the concatenated weights (K = branches * D), the categorical embeddings
  entering as the GEMM's additive input.
* the final LayerNorm can return the un-scaled normalised vectors so that the caller folds its
  affine parameters into the attention that follows (see ``local_encoder.GatedEdgeAttention``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor


def init_weights(m: nn.Module) -> None:
    """HiVT initialisation: Xavier-uniform Linear weights, zero biases, LayerNorm 1/0,
    Embedding N(0, 0.02)."""
    if isinstance(m, nn.Linear):
        nn.init.xavier_uniform_(m.weight)
        if m.bias is not None:
            nn.init.zeros_(m.bias)
    elif isinstance(m, nn.LayerNorm):
        nn.init.ones_(m.weight)
        nn.init.zeros_(m.bias)
    elif isinstance(m, nn.Embedding):
        nn.init.normal_(m.weight, mean=0.0, std=0.02)


class SingleInputEmbedding(nn.Module):
    """``[..., in_channel] -> [..., out_channel]``: 3 x (Linear, LayerNorm), ReLU between."""

    def __init__(self, in_channel: int, out_channel: int) -> None:
        super().__init__()
        self.embed = nn.Sequential(
            nn.Linear(in_channel, out_channel),
            nn.LayerNorm(out_channel),
            nn.ReLU(inplace=True),
            nn.Linear(out_channel, out_channel),
            nn.LayerNorm(out_channel),
            nn.ReLU(inplace=True),
            nn.Linear(out_channel, out_channel),
            nn.LayerNorm(out_channel),
        )
        self.apply(init_weights)

    def forward(self, x: Tensor) -> Tensor:
        return self.embed(x)


class MultipleInputEmbedding(nn.Module):
    """Several continuous inputs (plus optional categorical embeddings) -> one ``out_channel`` vector.

    Each continuous input goes through Linear-LayerNorm-ReLU-Linear; the results and the
    categorical embeddings are summed and passed through LayerNorm-ReLU-Linear-LayerNorm.
    """

    def __init__(self, in_channels: Sequence[int], out_channel: int) -> None:
        super().__init__()
        self.in_channels = list(in_channels)
        self.out_channel = out_channel
        self.module_list = nn.ModuleList(
            [
                nn.Sequential(
                    nn.Linear(c, out_channel),
                    nn.LayerNorm(out_channel),
                    nn.ReLU(inplace=True),
                    nn.Linear(out_channel, out_channel),
                )
                for c in in_channels
            ]
        )
        self.aggr_embed = nn.Sequential(
            nn.LayerNorm(out_channel),
            nn.ReLU(inplace=True),
            nn.Linear(out_channel, out_channel),
            nn.LayerNorm(out_channel),
        )
        self.apply(init_weights)

    def forward(
        self, continuous_inputs: Sequence[Tensor], categorical_inputs: Sequence[Tensor] | None = None
    ) -> Tensor:
        """Reference path (HiVT's formulation). Inputs ``[..., in_channels[i]]``."""
        out = sum(m(x) for m, x in zip(self.module_list, continuous_inputs))
        if categorical_inputs:
            out = out + sum(categorical_inputs)
        return self.aggr_embed(out)

    # -- fused path ---------------------------------------------------------------------------
    def fused_weights(self) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """Derived weights of the fused path (differentiable functions of the parameters).

        Returns:
            G: [sum(k_i + 1), sum(k_i + 1)] block-diagonal quadratic forms of the branch variances.
            W1: [sum(k_i + 1), n * D] block-diagonal first-stage weights (LN gain folded in).
            b1: [n * D] first-stage bias (the LN biases).
            W2: [n * D, D] stacked second-Linear weights (transposed).
            b2: [D] summed second-Linear biases.
        """
        D = self.out_channel
        gs, w1s, b1, w2s, b2 = [], [], [], [], 0
        for m in self.module_list:
            lin1, ln1, lin2 = m[0], m[1], m[3]
            A = torch.cat([lin1.weight, lin1.bias[:, None]], dim=1)  # [D, k+1]
            A = A - A.mean(dim=0, keepdim=True)  # centred rows: a - mean(a) = A u
            gs.append(A.t() @ A / D)  # var(a) = u^T G u
            w1s.append((A * ln1.weight[:, None]).t())  # [k+1, D]
            b1.append(ln1.bias)
            w2s.append(lin2.weight.t())
            b2 = b2 + lin2.bias
        G, W1 = torch.block_diag(*gs), torch.block_diag(*w1s)
        return G, W1, torch.cat(b1), torch.cat(w2s, dim=0), b2

    def fused(
        self,
        inputs: Tensor,
        categorical: Tensor | None = None,
        affine: bool = True,
        weights: tuple[Tensor, Tensor, Tensor, Tensor, Tensor] | None = None,
        augmented: bool = False,
    ) -> Tensor:
        """Same function as :meth:`forward`, computed with fewer memory passes.

        Args:
            inputs: ``[E, sum(in_channels)]`` the continuous inputs concatenated along the last dim.
            categorical: optional ``[E, D]`` summed categorical embeddings.
            affine: False returns the final LayerNorm's normalised output without its gain/bias
                (``aggr_embed[3]``), for callers that fold them into what follows.
            weights: ``fused_weights()`` computed once by the caller (optional).
            augmented: ``inputs`` already has a column of ones after each branch's input, i.e. is
                ``[E, sum(in_channels[i] + 1)]`` (saves a concatenation).
        Returns:
            ``[E, D]``.
        """
        G, W1, b1, W2, b2 = weights if weights is not None else self.fused_weights()
        E = inputs.shape[0]
        n = len(self.in_channels)
        eps = self.module_list[0][1].eps
        if augmented:
            u = inputs
        else:
            parts, o = [], 0
            for c in self.in_channels:
                parts.append(inputs[:, o : o + c])
                parts.append(inputs.new_ones(E, 1))
                o += c
            u = torch.cat(parts, dim=1)  # [E, sum(k+1)]
        var = (u @ G) * u  # [E, sum(k+1)]
        if n == 1:
            var = var.sum(dim=1, keepdim=True)
            inv = torch.rsqrt(var + eps)
            us = u * inv
        else:
            sizes = [c + 1 for c in self.in_channels]
            if len(set(sizes)) == 1:
                s = sizes[0]
                inv = torch.rsqrt(var.view(E, n, s).sum(dim=2, keepdim=True) + eps)  # [E, n, 1]
                us = (u.view(E, n, s) * inv).view(E, n * s)
            else:
                chunks = torch.split(var, sizes, dim=1)
                invs = [torch.rsqrt(ch.sum(dim=1, keepdim=True) + eps).expand(-1, s) for ch, s in zip(chunks, sizes)]
                us = u * torch.cat(invs, dim=1)
        h = torch.addmm(b1, us, W1).relu_()  # [E, n*D]
        if categorical is None:
            s = torch.addmm(b2, h, W2)
        else:
            s = torch.addmm(categorical, h, W2).add_(b2)
        ln_a, lin_a, ln_f = self.aggr_embed[0], self.aggr_embed[2], self.aggr_embed[3]
        s = F.layer_norm(s, (self.out_channel,), ln_a.weight, ln_a.bias, ln_a.eps).relu_()
        s = F.linear(s, lin_a.weight, lin_a.bias)
        if affine:
            return F.layer_norm(s, (self.out_channel,), ln_f.weight, ln_f.bias, ln_f.eps)
        return F.layer_norm(s, (self.out_channel,), None, None, ln_f.eps)
