"""Input embeddings of HiVT (ZikangZhou/HiVT, models/embedding.py; REFERENCE 2), a fused path, and
two helpers (``linear``, ``Dropout``) used across the backbone.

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
* the aggregation Linear's rows are centred, so the final LayerNorm only needs the norm; callers
  can take the centred vectors and inverse norms and fold scaling, gain and bias into what follows.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn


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


def _mkldnn_linear_works() -> bool:
    """oneDNN's fused linear is a private PyTorch op: use it only if it exists and is correct."""
    try:
        if not torch.backends.mkldnn.is_available():
            return False
        x, w, b = torch.randn(3, 5), torch.randn(4, 5), torch.randn(4)
        y = torch.ops.mkldnn._linear_pointwise(x, w, b, "relu", [], "")
        z = torch.ops.mkldnn._linear_pointwise.binary(x, y, w, b, "add")
        ref = F.relu(F.linear(x, w, b))
        return bool(
            torch.allclose(y, ref, atol=1e-5) and torch.allclose(z, F.linear(x, w, b) + ref, atol=1e-5)
        )
    except Exception:  # noqa: BLE001 - any failure means: fall back to F.linear
        return False


_MKLDNN_LINEAR = _mkldnn_linear_works()


def linear(
    x: Tensor, weight: Tensor, bias: Tensor | None, relu: bool = False, add: Tensor | None = None
) -> Tensor:
    """``F.linear(x, weight, bias) (+ add)``, optionally followed by ReLU (not with ``add``).

    Without autograd, on CPU, it runs oneDNN's fused linear kernel, which is markedly faster than
    the default GEMM path for the narrow shapes of this model (K = 6 .. 512, N = 64 .. 512) and
    applies bias, ReLU or the addition in the GEMM epilogue.
    """
    if (
        _MKLDNN_LINEAR
        and x.device.type == "cpu"
        and x.dtype == torch.float32
        and x.dim() == 2
        and not (torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad))
    ):
        if add is not None:
            return torch.ops.mkldnn._linear_pointwise.binary(x, add, weight, bias, "add")
        return torch.ops.mkldnn._linear_pointwise(x, weight, bias, "relu" if relu else "none", [], "")
    y = F.linear(x, weight, bias)
    if add is not None:
        return y + add
    return F.relu(y) if relu else y


class Dropout(nn.Dropout):
    """``nn.Dropout`` with a cheaper mask on CPU: 15 random bits per element, four elements per
    64-bit RNG draw (``bernoulli_`` draws a double per element and is 2-3x slower). The drop
    probability is rounded to a multiple of 2^-15 (0.1 -> 0.100006) and survivors are scaled by
    the exact inverse keep probability. MC dropout finds it as an ``nn.Dropout``."""

    def forward(self, x: Tensor) -> Tensor:
        p = self.p
        if not self.training or p == 0.0:
            return x
        if p >= 1.0:
            return x * 0.0
        keep, scale = self.keep_mask(x.shape, x.device)
        return torch.where(keep, x * scale, 0.0)

    def keep_mask(self, shape: torch.Size, device: torch.device) -> tuple[Tensor, float]:
        """The bool mask of survivors for a tensor of ``shape`` (for ``0 < p < 1``) and their scale."""
        n = shape.numel()
        thr = round(self.p * 32768)
        bits = torch.empty((n + 3) // 4, dtype=torch.int64, device=device).random_()
        r = bits.view(torch.int16)[:n].view(shape).bitwise_and_(0x7FFF)
        return r >= thr, 32768.0 / (32768 - thr)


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
    def fused_weights(self) -> FusedWeights:
        """Derived weights of the fused path (differentiable functions of the parameters; compute
        once per forward and pass to :meth:`fused`)."""
        D = self.out_channel
        gs, w1s, b1, w2s, b2 = [], [], [], [], 0
        for m in self.module_list:
            lin1, ln1, lin2 = m[0], m[1], m[3]
            A = torch.cat([lin1.weight, lin1.bias[:, None]], dim=1)  # [D, k+1]
            A = A - A.mean(dim=0, keepdim=True)  # centred rows: a - mean(a) = A u
            gs.append(A.t() @ A / D)  # var(a) = u^T G u
            w1s.append(A * ln1.weight[:, None])  # [D, k+1]
            b1.append(ln1.bias)
            w2s.append(lin2.weight)
            b2 = b2 + lin2.bias
        lin_a = self.aggr_embed[2]
        return FusedWeights(
            G=torch.block_diag(*gs),
            W1=torch.block_diag(*w1s),
            b1=torch.cat(b1),
            W2=torch.cat(w2s, dim=1),
            b2=b2,
            Wa=lin_a.weight - lin_a.weight.mean(dim=0, keepdim=True),
            ba=lin_a.bias - lin_a.bias.mean(),
        )

    def fused(
        self,
        inputs: Tensor,
        categorical: Tensor | None = None,
        output: str = "affine",
        weights: FusedWeights | None = None,
        augmented: bool = False,
    ) -> Tensor | tuple[Tensor, Tensor]:
        """Same function as :meth:`forward`, computed with fewer memory passes.

        Args:
            inputs: ``[E, sum(in_channels)]`` the continuous inputs concatenated along the last dim,
                or ``[E, sum(in_channels[i] + 1)]`` with a column of ones after each branch's
                input when ``augmented``.
            categorical: optional ``[E, D]`` summed categorical embeddings.
            output: ``"affine"``: the embedding (as :meth:`forward`); ``"normalised"``: the final
                LayerNorm's output without its gain and bias; ``"centred"``: a pair
                ``(y, rstd)`` with ``normalised = y * rstd[:, None]`` (saves a pass for callers
                that fold the scaling into what follows).
            weights: ``fused_weights()`` computed once by the caller (optional).
        Returns:
            ``[E, D]`` or ``([E, D], [E])``.
        """
        w = weights if weights is not None else self.fused_weights()
        E = inputs.shape[0]
        D = self.out_channel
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
        sizes = [c + 1 for c in self.in_channels]
        ln_a, ln_f = self.aggr_embed[0], self.aggr_embed[3]
        if output in ("centred", "normalised") and _train_path(u, sizes):
            from model.fused_embedding import FusedEdgeEmbedding  # noqa: PLC0415 - it imports this module

            y, rstd = FusedEdgeEmbedding.apply(
                u, categorical, w.G, w.W1, w.b1, w.W2, w.b2, ln_a.weight, ln_a.bias, w.Wa, w.ba,
                n, eps, ln_a.eps, ln_f.eps,
            )
            return (y, rstd) if output == "centred" else y * rstd[:, None]
        var = torch.mm(u, w.G).mul_(u)  # [E, sum(k+1)]
        if len(set(sizes)) == 1:
            k = sizes[0]
            inv = var.view(E, n, k).sum(dim=2, keepdim=True).add_(eps).rsqrt_()  # [E, n, 1]
            us = (u.view(E, n, k) * inv).view(E, n * k)
        else:
            invs = [
                ch.sum(dim=1, keepdim=True).add_(eps).rsqrt_().expand(-1, k)
                for ch, k in zip(torch.split(var, sizes, dim=1), sizes)
            ]
            us = u * torch.cat(invs, dim=1)
        h = linear(us, w.W1, w.b1, relu=True)  # [E, n*D]: the branches after LN + ReLU
        s = linear(h, w.W2, w.b2, add=categorical)  # summed second Linears (+ categorical)
        s = F.layer_norm(s, (D,), ln_a.weight, ln_a.bias, ln_a.eps).relu_()
        y = linear(s, w.Wa, w.ba)  # centred: the final LayerNorm's mean is 0 by construction
        if output == "affine":
            return F.layer_norm(y, (D,), ln_f.weight, ln_f.bias, ln_f.eps)
        rstd = torch.linalg.vector_norm(y, dim=1).square().div_(D).add_(ln_f.eps).rsqrt_()
        if output == "centred":
            return y, rstd
        if output == "normalised":
            if torch.is_grad_enabled() and y.requires_grad:
                return y * rstd[:, None]
            return y.mul_(rstd[:, None])
        raise ValueError(f"unknown output {output!r}")


def _train_path(u: Tensor, sizes: list[int]) -> bool:
    """Whether the hand-written backward applies: gradients wanted, the geometry input without
    one (it never has one in the backbone), equal branch sizes, and no CPU autocast (the node is
    float32 only; under CUDA autocast it casts its inputs, on a CPU the plain layers in bf16 are the
    faster choice: 1.38x against 1.14x per driving training step)."""
    return (torch.is_grad_enabled() and not u.requires_grad and len(set(sizes)) == 1
            and not (u.device.type == "cpu" and torch.is_autocast_enabled("cpu")))


@dataclass
class FusedWeights:
    """Derived weights of :meth:`MultipleInputEmbedding.fused` (F.linear layout ``[out, in]``).

    G: block-diagonal quadratic forms of the branch pre-LayerNorm variances.
    W1, b1: first stage (branch Linear + LayerNorm folded; input ``u / sigma``), ReLU follows.
    W2, b2: the branches' second Linears side by side, biases summed.
    Wa, ba: the aggregation Linear with its rows centred (so its output has zero mean).
    """

    G: Tensor
    W1: Tensor
    b1: Tensor
    W2: Tensor
    b2: Tensor
    Wa: Tensor
    ba: Tensor
