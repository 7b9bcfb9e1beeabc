"""Training path of ``MultipleInputEmbedding.fused``: one autograd node with a hand-written backward.

The edge embedding runs once per agent-agent and agent-lane edge (~10^5-10^6 rows per batch), so its
backward is the largest part of a training step. Left to autograd, two of its GEMMs have an output
of width 6 (the gradients of the first stage, whose input is ``u / sigma`` with ``u = [v, 1]`` per
branch), which BLAS runs at a few GFLOP/s, and every elementwise step (ReLU, LayerNorm, the
closed-form branch LayerNorm) is a separate pass with its own saved tensor. Here:

* the weight gradient of the first stage is computed as ``us^T @ dp`` (tall-skinny operand first:
  ~9x faster than autograd's ``dp^T @ us``);
* the input-side gradient of the first stage never forms ``dp @ W1``: for a block-diagonal ``W1``
  (which ``fused_weights`` builds) branch b's pre-activation is ``p_b = inv_b * W1_b u_b + b1_b``, so
  ``d inv_b = sum_D dp_b * (p_b - b1_b) / inv_b`` - an elementwise product and a row sum;
* the forward uses oneDNN's fused GEMM epilogues (grad mode is off inside ``forward``), and the
  backward is the usual formulas for Linear, ReLU and LayerNorm in a few passes.

It computes the same function and gradients as autograd through ``MultipleInputEmbedding.fused``
(checked by ``torch.autograd.gradcheck`` in float64, tests/model/test_backbone.py).
"""

from __future__ import annotations

import torch
from torch import Tensor

from model.embedding import linear


class FusedEdgeEmbedding(torch.autograd.Function):
    """``(u, categorical, G, W1, b1, W2, b2, wA, bA, Wa, ba) -> (y, rstd)``, the ``"centred"``
    output of ``MultipleInputEmbedding.fused`` for ``n`` branches of ``k`` augmented inputs each.

    ``u [E, n*k]`` carries no gradient (edge geometry); ``categorical [E, D]`` may be None.
    """

    @staticmethod
    @torch.amp.custom_fwd(device_type="cuda", cast_inputs=torch.float32)
    def forward(ctx, u, categorical, G, W1, b1, W2, b2, wA, bA, Wa, ba, n: int, eps1: float, epsA: float,
                epsF: float) -> tuple[Tensor, Tensor]:
        E = u.shape[0]
        D = W2.shape[0]
        k = u.shape[1] // n
        var = torch.mm(u, G).mul_(u)
        inv = var.view(E, n, k).sum(dim=2, keepdim=True).add_(eps1).rsqrt_()  # [E, n, 1]
        us = (u.view(E, n, k) * inv).view(E, n * k)
        h = linear(us, W1, b1, relu=True)  # [E, n*D]
        s = linear(h, W2, b2, add=categorical)
        a, _, rstd_a = torch.native_layer_norm(s, (D,), wA, bA, epsA)
        t = a.relu_()
        y = linear(t, Wa, ba)
        rstd = torch.linalg.vector_norm(y, dim=1).square_().div_(D).add_(epsF).rsqrt_()
        ctx.n, ctx.has_cat = n, categorical is not None
        ctx.save_for_backward(u, inv, us, h, s, rstd_a, t, y, rstd, b1, W2, wA, Wa)
        return y, rstd

    @staticmethod
    @torch.amp.custom_bwd(device_type="cuda")
    def backward(ctx, gy: Tensor | None, grstd: Tensor | None):
        u, inv, us, h, s, rstd_a, t, y, rstd, b1, W2, wA, Wa = ctx.saved_tensors
        n = ctx.n
        E, D = y.shape
        g = gy if gy is not None else torch.zeros_like(y)
        if grstd is not None:  # rstd = (|y|^2 / D + eps)^-1/2  ->  d rstd / dy = -rstd^3 y / D
            g = torch.addcmul(g, y, (grstd * rstd.pow(3)).div_(-D)[:, None])
        dWa = g.t().mm(t)
        dba = g.sum(dim=0)
        da = g.mm(Wa).mul_(t > 0)
        # LayerNorm backward (xhat recomputed from s and its saved statistics)
        xhat = (s - s.mean(dim=1, keepdim=True)).mul_(rstd_a)
        dwA = (da * xhat).sum(dim=0)
        dbA = da.sum(dim=0)
        dxh = da.mul_(wA)
        m1 = dxh.mean(dim=1, keepdim=True)
        m2 = (dxh * xhat).mean(dim=1, keepdim=True)
        ds = dxh.sub_(m1).sub_(xhat.mul_(m2)).mul_(rstd_a)
        dW2 = ds.t().mm(h)
        db2 = ds.sum(dim=0)
        dp = ds.mm(W2).mul_(h > 0)  # [E, n*D]
        dW1 = us.t().mm(dp).t()
        db1 = dp.sum(dim=0)
        # d inv_b = sum_D dp_b * (p_b - b1_b) / inv_b  (W1 block-diagonal; dp = 0 where p <= 0, so p = h)
        dinv = (dp * (h - b1)).view(E, n, D).sum(dim=2, keepdim=True).div_(inv)  # [E, n, 1]
        k = u.shape[1] // n
        dvar = dinv.mul_(inv.pow(3)).mul_(-0.5).expand(E, n, k).reshape(E, n * k)
        dG = u.t().mm(dvar.mul_(u))
        dcat = ds if ctx.has_cat else None
        return None, dcat, dG, dW1, db1, dW2, db2, dwA, dbA, dWa, dba, None, None, None, None

