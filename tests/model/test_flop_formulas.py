"""The FLOP formulas benchmarks/bench_forward_peak.py registers for ops FlopCounterMode does not count
(oneDNN's fused linear, CPU flash attention) against the hand count 2 x M x N x K."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch.utils.flop_counter import FlopCounterMode

from benchmarks.bench_forward_peak import _register_custom_formulas
from model.embedding import _MKLDNN_LINEAR, linear


def _counted(fn) -> int:
    fc = FlopCounterMode(display=False)
    with fc, torch.no_grad():
        fn()
    return fc.get_total_flops()


def test_fused_linear_and_cpu_attention_are_counted_like_a_gemm() -> None:
    _register_custom_formulas()
    x, w, b, add = torch.randn(37, 24), torch.randn(16, 24), torch.randn(16), torch.randn(37, 16)
    assert _counted(lambda: linear(x, w, b, relu=True)) == 2 * 37 * 24 * 16
    assert _counted(lambda: linear(x, w, b, add=add)) == 2 * 37 * 24 * 16
    if _MKLDNN_LINEAR:  # the op linear() takes on CPU without autograd, called directly
        assert _counted(lambda: torch.ops.mkldnn._linear_pointwise(x, w, b, "none", [], "")) == 2 * 37 * 24 * 16
    q, k, v = torch.randn(3, 2, 11, 8), torch.randn(3, 2, 13, 8), torch.randn(3, 2, 13, 8)
    assert _counted(lambda: F.scaled_dot_product_attention(q, k, v)) == 2 * 2 * 3 * 2 * 11 * 13 * 8
