"""Training path of the temporal transformer's attention: ``Dropout(softmax(q k^T / sqrt(d) + mask)) v``
as one autograd node.

At Argoverse-2 horizons the temporal encoder attends over 51 tokens with head width 4-8, so the
``[A, H, S, S]`` score tensor is ~6-12x larger than q, k and v together, and the step's time goes into
elementwise passes over it. Left to autograd the forward makes seven of them (score, scale, causal
mask, softmax, mask draw, dropout scale, dropout select) and the backward five. Here the scale is
folded into q, the dropout's ``1 / keep`` into the (small) output, and the backward needs neither the
dropout mask nor the causal one: with ``pd = keep * p``,

    d logits = p * (keep * dpd - rowsum(p * keep * dpd)) = pd * dpd - p * rowsum(pd * dpd)

(``dpd = g v^T``), and masked logits have ``p = 0``. The dropout mask is drawn exactly as
``model.embedding.Dropout`` draws it for the same shape, so training draws the same masks from the
same generator as the unfused layers did. Checked against autograd through the unfused formulation
in float64 (``tests/model/test_dropout_attention.py``).
"""

from __future__ import annotations

import torch
from torch import Tensor

from model.embedding import Dropout


def dropout_attention(q: Tensor, k: Tensor, v: Tensor, causal: bool, drop: Dropout) -> Tensor:
    """``q [B, H, Sq, d]``, ``k, v [B, H, S, d]`` -> ``[B, H, Sq, d]``; ``drop`` (training, ``0 < p < 1``)
    draws the mask over the attention weights. ``causal`` masks key j > query i (``Sq == S``)."""
    keep, scale = drop.keep_mask(torch.Size((*q.shape[:-1], k.shape[-2])), q.device)
    return _DropoutAttention.apply(q, k, v, keep, scale, causal)


class _DropoutAttention(torch.autograd.Function):
    @staticmethod
    @torch.amp.custom_fwd(device_type="cuda", cast_inputs=torch.float32)
    def forward(ctx, q: Tensor, k: Tensor, v: Tensor, keep: Tensor, scale: float, causal: bool) -> Tensor:
        qs = q * (q.shape[-1] ** -0.5)
        s = torch.matmul(qs, k.transpose(-1, -2))
        if causal:
            Sq, S = s.shape[-2:]
            s.masked_fill_(torch.ones(Sq, S, dtype=torch.bool, device=s.device).triu_(1), float("-inf"))
        p = torch.softmax(s, dim=-1)
        del s
        pd = torch.where(keep, p, 0.0)
        ctx.save_for_backward(qs, k, v, p, pd)
        ctx.scale = scale
        return torch.matmul(pd, v).mul_(scale)

    @staticmethod
    @torch.amp.custom_bwd(device_type="cuda")
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: Tensor):
        qs, k, v, p, pd = ctx.saved_tensors
        g = grad * ctx.scale
        t = torch.matmul(g, v.transpose(-1, -2)).mul_(pd)  # pd * dpd
        ds = t.addcmul_(p, t.sum(dim=-1, keepdim=True), value=-1.0)
        inv = qs.shape[-1] ** -0.5
        dq = torch.matmul(ds, k).mul_(inv)
        dk = torch.matmul(ds.transpose(-1, -2), qs)
        dv = torch.matmul(pd.transpose(-1, -2), g)
        return dq, dk, dv, None, None, None
