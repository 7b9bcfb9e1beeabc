"""The temporal transformer's fused dropout attention against autograd through the unfused formula."""

from __future__ import annotations

import pytest
import torch

from model.dropout_attention import _DropoutAttention, dropout_attention
from model.embedding import Dropout
from model.local_encoder import TemporalEncoderLayer


def _unfused(q, k, v, causal: bool, drop) -> torch.Tensor:
    """What the layer computed before the fused node: scale, causal mask, softmax, dropout, matmul."""
    Sq, S, d = q.shape[2], k.shape[2], q.shape[3]
    s = torch.matmul(q, k.transpose(-1, -2)) * (d**-0.5)
    if causal:
        s = s + torch.full((Sq, S), float("-inf"), dtype=s.dtype).triu_(1)
    return torch.matmul(drop(torch.softmax(s, dim=-1)), v)


def _qkv(B: int, H: int, Sq: int, S: int, d: int, dtype=torch.float64, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(B, H, Sq, d, generator=g, dtype=dtype, requires_grad=True)
    k = torch.randn(B, H, S, d, generator=g, dtype=dtype, requires_grad=True)
    v = torch.randn(B, H, S, d, generator=g, dtype=dtype, requires_grad=True)
    return q, k, v


@pytest.mark.parametrize("causal,Sq", [(True, 7), (False, 1), (False, 7)])
def test_gradients_match_a_numerical_check(causal: bool, Sq: int) -> None:
    q, k, v = _qkv(2, 3, Sq, 7, 4)
    keep = torch.rand(2, 3, Sq, 7, generator=torch.Generator().manual_seed(1)) > 0.3
    fn = lambda q, k, v: _DropoutAttention.apply(q, k, v, keep, 1 / 0.7, causal)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (q, k, v), eps=1e-6, atol=1e-8)


@pytest.mark.parametrize("causal,Sq", [(True, 51), (False, 1)])
def test_same_masks_outputs_and_gradients_as_the_unfused_layers(causal: bool, Sq: int) -> None:
    drop = Dropout(0.1).train()
    q, k, v = _qkv(5, 8, Sq, 51, 4)
    cot = torch.randn(5, 8, Sq, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    results = []
    for fn in (dropout_attention, _unfused):
        torch.manual_seed(11)  # both draw their dropout mask from the global generator, in the same way
        out = fn(q, k, v, causal, drop)
        grads = torch.autograd.grad(out, (q, k, v), cot)
        results.append((out, grads))
    (out_f, g_f), (out_u, g_u) = results
    torch.testing.assert_close(out_f, out_u, rtol=1e-12, atol=1e-12)
    for a, b in zip(g_f, g_u):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
    # dropout did act: some weights were dropped and the output differs from no dropout
    assert not torch.allclose(out_f, _unfused(q, k, v, causal, lambda p: p))


def test_the_layer_uses_it_in_training_and_keeps_its_float32_result() -> None:
    torch.manual_seed(0)
    layer = TemporalEncoderLayer(32, 8, 0.1).train()
    x = torch.randn(6, 51, 32)
    torch.manual_seed(5)
    fused = layer(x)
    h = layer.norm1(x).view(-1, 32)
    qkv = torch.nn.functional.linear(h, layer.in_proj.weight, layer.in_proj.bias).view(6, 51, 3, 8, 4)
    qkv = qkv.permute(2, 0, 3, 1, 4)
    torch.manual_seed(5)
    a = _unfused(qkv[0], qkv[1], qkv[2], True, layer.attn_drop)
    a = torch.nn.functional.linear(a.transpose(1, 2).reshape(-1, 32), layer.out_proj.weight, layer.out_proj.bias)
    y = x + layer.dropout1(a.view(6, 51, 32))
    ref = y + layer._ff(layer.norm2(y))
    torch.testing.assert_close(fused, ref, rtol=1e-5, atol=1e-5)
